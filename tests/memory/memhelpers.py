"""Fixtures and helpers for the memory tests. Not a conftest.py: other packages' tests do ``from conftest import
...`` and must find tests/conftest.py; test modules here import the fixtures they use from this module."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from dynamem.memory.encoders import BuiltinCausalEncoder
from dynamem.memory.synthetic import synthetic_episode, write_episode_file
from dynamem.memory.window import SlidingWindowEncoder

SIZE = 64


def random_frames(n, size=64, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    """`dynamem serve BACKBONE ARGS...` in a subprocess on a free loopback port."""

    def __init__(self, backbone: str, *args: str):
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.namespace = f"m{uuid.uuid4().hex[:8]}"
        self.name = backbone
        cmd = [sys.executable, "-m", "dynamem.cli", "serve", backbone, "--listen", self.endpoint,
               "--namespace", self.namespace, "--name", self.name, *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "OMP_NUM_THREADS": "1"})

    def client(self, timeout_s: float = 30.0):
        from dynamem.client import PolicyClient
        from dynamem.protocol.transport import ZenohOptions

        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.proc.stdout.read()}")
            try:
                c = PolicyClient(self.name, namespace=self.namespace, timeout_s=20.0, discover_timeout_s=2.0,
                                 zenoh=ZenohOptions(mode="client", connect=(self.endpoint,)))
                c.connect()
                return c
            except Exception as exc:  # noqa: BLE001 - not up yet
                last = exc
                time.sleep(0.3)
        raise TimeoutError(f"server not reachable on {self.endpoint}: {last}")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)



@pytest.fixture(scope="session")
def small_encoder() -> SlidingWindowEncoder:
    return SlidingWindowEncoder(BuiltinCausalEncoder(width=16, seed=0))


@pytest.fixture(scope="session")
def episodes():
    """Two recorded synthetic episodes (episode, actions), 180 steps of 64x64 frames each."""
    return [synthetic_episode(size=SIZE, seed=i, name=f"demo_{i}") for i in range(2)]


@pytest.fixture(scope="session")
def episode_file(tmp_path_factory, episodes):
    p = tmp_path_factory.mktemp("eps") / "episodes.h5"
    write_episode_file(str(p), episodes)
    return str(p)

