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

    def setup_episode(self, ctx):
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


class MemoryLike(Counting):
    """A local policy that describes per-step memory keys and records what each query brought."""

    def __init__(self, chunk_len=10, fail_at=()):
        super().__init__(chunk_len)
        self.got = []
        self.fail_at = set(fail_at)

    def describe(self):
        return {"backbone": "memlike", "memory": {"step_keys": ["observation/image", "observation/state"]}}

    def act(self, obs, ctx=None):
        if ctx.step in self.fail_at:
            self.fail_at.discard(ctx.step)
            raise TimeoutError("no reply")
        self.got.append((ctx.step, [(o.step, sorted(o.obs), int(o.obs["observation/state"][0]))
                                    for o in ctx.observed], int(obs["observation/state"][0])))
        return super().act(obs, ctx)


def _obs(t):
    return {"observation/image": np.zeros((4, 4, 3), np.uint8), "observation/state": np.full(8, t, np.float32),
            "observation/wrist_image": np.zeros((4, 4, 3), np.uint8), "prompt": "go"}


def test_broker_hands_every_executed_step_to_the_next_query():
    inner = MemoryLike(chunk_len=10)
    b = ActionChunkBroker(inner, replan=5)
    b.begin(task="t", seed=1)
    for t in range(12):
        b.step(_obs(t))
    assert inner.calls == 3 and b.t == 12
    steps = [g[0] for g in inner.got]
    assert steps == [0, 5, 10]
    assert inner.got[0][1] == []
    keys = ["observation/image", "observation/state"]            # only the step keys, not the wrist image
    assert inner.got[1][1] == [(s, keys, s) for s in (1, 2, 3, 4)]
    assert inner.got[2][1] == [(s, keys, s) for s in (6, 7, 8, 9)]
    assert [g[2] for g in inner.got] == [0, 5, 10]                # the queried observation is the step's own


def test_a_failed_query_keeps_the_observed_steps_for_the_retry():
    inner = MemoryLike(chunk_len=10, fail_at={5})
    b = ActionChunkBroker(inner, replan=5)
    for t in range(5):
        b.step(_obs(t))
    with pytest.raises(TimeoutError):
        b.step(_obs(5))
    assert b.t == 5
    b.step(_obs(5))                                               # the caller retries the same step
    assert inner.got[-1][0] == 5 and [o[0] for o in inner.got[-1][1]] == [1, 2, 3, 4]


def test_broker_streams_nothing_to_a_policy_without_memory():
    seen = []

    class Plain(Counting):
        def act(self, obs, ctx=None):
            seen.append((ctx.step, tuple(ctx.observed)))
            return super().act(obs, ctx)

    b = ActionChunkBroker(Plain(), replan=5)
    for t in range(7):
        b.step(_obs(t))
    assert seen == [(0, ()), (5, ())] and b.step_keys == ()


def test_local_episodes_set_up_and_release_a_context():
    class Tracking(Counting):
        def __init__(self):
            super().__init__()
            self.released, self.ctxs = [], []

        def setup_episode(self, ctx):
            super().setup_episode(ctx)
            self.ctxs.append(ctx)

        def release(self, ctx):
            self.released.append(ctx.episode_id)

    inner = Tracking()
    b = ActionChunkBroker(inner, replan=5)
    eid = b.begin("ep-1", task="T", seed=3)
    assert eid == "ep-1" and inner.ctxs[-1].task == "T" and inner.ctxs[-1].seed == 3
    b.step(_obs(0))
    assert b.end() == {} and inner.released == ["ep-1"]
    b.reset()
    assert inner.resets == 2 and b.t == 0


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


def test_async_broker_asks_lead_steps_early_and_keeps_every_step_in_order():
    """replan 5, lead 2: chunk k >= 1 is asked for at step 5k - 2 and used from 5k, from row 2 on; each request's
    observed list holds the steps executed before it was sent, so the steps reach the policy once, in order."""
    inner = MemoryLike(chunk_len=10)
    b = ActionChunkBroker(inner, replan=5, lead=2)
    b.begin()
    got = [tuple(b.step(_obs(t))) for t in range(17)]
    b.end()                                                       # settles the request in flight
    assert [g[0] for g in inner.got] == [0, 3, 8, 13]
    assert [[o[0] for o in g[1]] for g in inner.got] == [[], [1, 2], [4, 5, 6, 7], [9, 10, 11, 12]]
    assert [g[2] for g in inner.got] == [0, 3, 8, 13]             # each request carries its own step's obs
    seen = sorted([s for g in inner.got for s in [o[0] for o in g[1]] + [g[0]]])
    assert seen == list(range(14))
    want = [(1, r) for r in range(5)] + [(2, r) for r in range(2, 7)] + [(3, r) for r in range(2, 7)]
    assert got[:15] == want and got[15:] == [(4, 2), (4, 3)]
    assert b.steps == 17 and b.queries == 4


def test_async_broker_a_failed_prefetch_raises_when_due_and_the_retry_resends_its_steps():
    inner = MemoryLike(chunk_len=10, fail_at={8})
    b = ActionChunkBroker(inner, replan=5, lead=2)
    for t in range(10):
        b.step(_obs(t))
    with pytest.raises(TimeoutError):
        b.step(_obs(10))                                          # the chunk asked for at step 8 was due
    assert b.t == 10
    b.step(_obs(10))                                              # synchronous retry of the same step
    assert inner.got[-1][0] == 10 and [o[0] for o in inner.got[-1][1]] == [4, 5, 6, 7, 8, 9]


def test_async_broker_refuses_bad_leads_and_short_chunks():
    with pytest.raises(ValueError, match="lead"):
        ActionChunkBroker(Counting(), replan=5, lead=5)
    with pytest.raises(ValueError, match="lead"):
        ActionChunkBroker(Counting(), replan=1, lead=1)
    b = ActionChunkBroker(Counting(chunk_len=6), replan=5, lead=2)
    with pytest.raises(ValueError, match="replan \\+ lead"):
        b.step({})
