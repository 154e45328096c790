"""Suite-wide set-up. Server fixtures (real `dynamem serve` processes, in-process servers) come from the
serverprocs plugin; see tests/serverprocs.py."""

from __future__ import annotations

import os

import pytest

pytest.register_assert_rewrite("serverprocs")

from serverprocs import free_port, make_client, start_server

pytest_plugins = ["serverprocs"]

# Read by tests/sim_eval/_eval_helpers.py, which loads this file by path.
__all__ = ["free_port", "make_client", "start_server"]

os.environ.setdefault("MUJOCO_GL", "egl")
