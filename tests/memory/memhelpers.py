"""Fixtures and helpers for the memory tests. Not a conftest.py: other packages' tests do ``from conftest import
...`` and must find tests/conftest.py; test modules here import the fixtures they use from this module."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from dynamem.client.launch import ServerProcess
from dynamem.memory.encoders import BuiltinCausalEncoder
from dynamem.memory.synthetic import synthetic_episode, write_episode_file
from dynamem.memory.window import SlidingWindowEncoder

SIZE = 64


def random_frames(n, size=64, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)


class Served:
    """`dynamem serve BACKBONE ARGS...` in a subprocess on a free loopback port (dynamem.client.launch), ready
    (token visible, meta answering) when the constructor returns."""

    def __init__(self, backbone: str, *args: str):
        self._sp = ServerProcess(backbone, *args, namespace=f"m{uuid.uuid4().hex[:8]}",
                                 env={"OMP_NUM_THREADS": "1"}).start()
        self.endpoint, self.namespace, self.name = self._sp.endpoint, self._sp.namespace, self._sp.name
        self.proc = self._sp.proc

    def client(self, timeout_s: float = 20.0):
        from dynamem.client import PolicyClient
        from dynamem.protocol.transport import ZenohOptions

        c = PolicyClient(self.name, namespace=self.namespace, timeout_s=timeout_s, discover_timeout_s=10.0,
                         zenoh=ZenohOptions(mode="client", connect=(self.endpoint,)))
        c.connect()
        return c

    def stop(self):
        self._sp.stop()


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

