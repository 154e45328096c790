"""Fixtures for the memory tests: small synthetic recorded episodes and a small shared encoder."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from dynamem.memory.encoders import BuiltinCausalEncoder
from dynamem.memory.synthetic import synthetic_episode, write_episode_file
from dynamem.memory.window import SlidingWindowEncoder

SIZE = 64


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

