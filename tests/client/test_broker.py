import numpy as np
import pytest
from dynamem.client import ActionChunkBroker
from dynamem.protocol import ActionChunk, BasePolicy, PolicySpec


class Counting(BasePolicy):
    """A local policy whose chunk rows say which query and which row they are."""

    def __init__(self, chunk_len=10):
        self._spec = PolicySpec({}, action_dim=2, chunk_len=chunk_len)
        self.calls = 0
        self.resets = 0

    @property
    def spec(self):
        return self._spec

    def act(self, obs, ctx=None):
        self.calls += 1
        rows = np.arange(self._spec.chunk_len, dtype=np.float32)
        return ActionChunk(np.stack([np.full_like(rows, self.calls), rows], axis=1))

    def reset(self, ctx=None):
        self.resets += 1


def test_broker_executes_first_replan_actions_then_requeries():
    inner = Counting()
    b = ActionChunkBroker(inner, replan=5)
    got = [b.step({}) for _ in range(12)]
    assert inner.calls == 3
    assert [tuple(a) for a in got[:6]] == [(1, 0), (1, 1), (1, 2), (1, 3), (1, 4), (2, 0)]
    assert b.spec.chunk_len == 1


def test_broker_respects_short_chunks_and_reset():
    inner = Counting(chunk_len=1)
    b = ActionChunkBroker(inner, replan=5)
    for _ in range(4):
        b.step({})
    assert inner.calls == 4  # chunk of 1: every step queries
    b.reset()
    assert inner.resets == 1
    assert b.infer({})["actions"].shape == (2,)
    with pytest.raises(ValueError):
        ActionChunkBroker(inner, replan=0)


def test_openpi_face_over_zenoh(builtin_server, client_factory):
    """An openpi-style loop: infer() without begin, reset() between episodes (end + begin)."""
    c = client_factory(builtin_server)
    obs = {"observation/state": np.ones(8, np.float32)}
    out = c.infer(obs)
    assert out["actions"].shape == (10, 7) and "total_ms" in out["server_timing"]
    first = c.episode_id
    c.reset()
    assert c.episode_id != first
    broker = ActionChunkBroker(c, replan=5)
    broker.begin(task="t", seed=3)
    for _ in range(6):
        assert broker.infer(obs)["actions"].shape == (7,)
    assert broker.queries == 2
    assert broker.end()["steps"] == 2
    assert c.get_server_metadata()["policy"] == builtin_server.name
