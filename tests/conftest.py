"""Shared fixtures: real `dynamem serve` processes on 127.0.0.1 (helpers in serverprocs.py)."""

from __future__ import annotations

import os

import pytest

from serverprocs import ServerProc, free_port, make_client, start_server, wait_discoverable  # noqa: F401 (re-exported)

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def server_factory():
    started = []

    def factory(*args, **kw):
        sp = start_server(*args, **kw)
        started.append(sp)
        return sp

    yield factory
    for sp in started:
        sp.stop()


@pytest.fixture(scope="module")
def builtin_server():
    sp = start_server("builtin", "--arg", "allow_sleep=true", "--ttl", "600", "--workers", "4")
    yield sp
    sp.stop()
