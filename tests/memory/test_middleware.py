"""DynaMem middleware: what it attaches per spec, when the encoder runs, zeroing, debug state, lifecycle, order."""

from __future__ import annotations

import json

import numpy as np
import pytest
from dynamem.memory.banks import MultiBankConfig
from dynamem.memory.config import MemoryConfig
from dynamem.memory.middleware import DynaMem
from dynamem.memory.window import SlidingWindowEncoder
from dynamem.protocol import BadRequest, EpisodeContext, PolicySpec
from membackbones import RecordingBackbone


class CountingEncoder:
    """Wraps the shared SlidingWindowEncoder and records the steps at which it ran."""

    def __init__(self, sw: SlidingWindowEncoder):
        self.sw, self.calls = sw, 0
        self.window, self.fingerprint = sw.window, sw.fingerprint

    def latent_at(self, frames):
        self.calls += 1
        return self.sw.latent_at(frames)


def drive(policy, ep, ctx, options=None, steps=None):
    out = []
    for t in range(len(ep) if steps is None else steps):
        ctx.step = t
        ctx.request_options = dict(options or {})
        out.append(policy.act(ep.obs(t), ctx))
    return out


def make(memory, small_encoder, **cfg):
    inner = RecordingBackbone(memory)
    mw = DynaMem(inner, MemoryConfig(**cfg), encoder=small_encoder)
    mw._encoder = CountingEncoder(small_encoder)
    return inner, mw


def test_latents_mode_attaches_latents_and_mask(episodes, small_encoder):
    ep, _ = episodes[0]
    inner, mw = make("latents", small_encoder)
    ctx = EpisodeContext("a")
    mw.setup_episode(ctx)
    out = drive(mw, ep, ctx)
    last = inner.seen[-1]
    assert last["memory/latents"].shape == (32, 16, 8, 8) and last["memory/latents"].dtype == np.float32
    assert last["memory/mask"].dtype == bool and last["memory/mask"].sum() == out[-1].info["memory"]["slots_used"]
    assert out[-1].info["inner"] == "kept"          # the inner chunk's info survives
    assert "memory/tokens" not in last


def test_encoder_runs_only_at_anchors(episodes, small_encoder):
    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("a")
    mw.setup_episode(ctx)
    calls = []
    for t in range(len(ep)):
        ctx.step = t
        before = mw._encoder.calls
        info = mw.act(ep.obs(t), ctx).info["memory"]
        calls.append(mw._encoder.calls - before)
        assert calls[-1] == int(info["anchor"])
    assert 5 <= sum(calls) == info["writes"] < len(ep) // 10


def test_memory_unaware_backbone_gets_nothing_but_the_bank_is_kept(episodes, small_encoder):
    ep, _ = episodes[0]
    inner, mw = make(None, small_encoder)
    ctx = EpisodeContext("a")
    mw.setup_episode(ctx)
    out = drive(mw, ep, ctx, options={"debug_memory": True})
    assert len(inner.seen) == len(ep) and all(set(seen) == set(ep.obs(0)) for seen in inner.seen)  # obs as sent
    mem = out[-1].info["memory"]
    assert mem["slots_used"] == min(mem["writes"], 32) and mem["writes"] >= 5   # the bank filled all the same
    assert out[-1].info["memory_state"]["mask"].sum() == out[-1].info["memory"]["slots_used"]


def test_info_is_json_scalars_and_debug_state_only_on_request(episodes, small_encoder):
    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("a")
    mw.setup_episode(ctx)
    out = drive(mw, ep, ctx, steps=30)
    info = out[-1].info["memory"]
    json.dumps(info)
    assert set(info) >= {"slots_used", "anchor", "last_anchor_step", "memory_ms", "zeroed"}
    assert info["last_anchor_step"] == 16 and info["step"] == 29
    assert "memory_state" not in out[-1].info
    ctx.step = 30
    ctx.request_options = {"debug_memory": True}
    st = mw.act(ep.obs(30), ctx).info["memory_state"]
    bank = ctx.state["dynamem"].bank.state()
    assert set(st) == set(bank) | {"step"} and all(st[k].tobytes() == bank[k].tobytes() for k in bank)


@pytest.mark.parametrize("server_wide", [False, True])
def test_zeroing_masks_everything_and_changes_nothing_else(episodes, small_encoder, server_wide):
    ep, _ = episodes[0]
    inner_z, mw_z = make("latents", small_encoder, zero_memory=server_wide)
    inner_n, mw_n = make("latents", small_encoder)
    cz, cn = EpisodeContext("z"), EpisodeContext("n")
    mw_z.setup_episode(cz)
    mw_n.setup_episode(cn)
    opts = {} if server_wide else {"zero_memory": True}
    oz = drive(mw_z, ep, cz, options=opts)
    on = drive(mw_n, ep, cn)
    for a, b, sa, sb in zip(oz, on, inner_z.seen, inner_n.seen):
        assert a.info["memory"]["zeroed"] and not b.info["memory"]["zeroed"]
        assert not sa["memory/mask"].any() and not sa["memory/latents"].any()
        assert {k: v for k, v in a.info["memory"].items() if k not in ("zeroed", "memory_ms")} == \
               {k: v for k, v in b.info["memory"].items() if k not in ("zeroed", "memory_ms")}
        for k in ("observation/image", "observation/state", "observation/prev_action"):
            assert sa[k] is sb[k] or np.array_equal(sa[k], sb[k])
    za, na = cz.state["dynamem"].bank.state(), cn.state["dynamem"].bank.state()
    assert all(za[k].tobytes() == na[k].tobytes() for k in za)     # the bank kept running


def test_multibank_latents_carry_times_and_bank_ids(episodes, small_encoder):
    ep, _ = episodes[0]
    inner, mw = make("latents", small_encoder, bank=MultiBankConfig(n_banks=2, n_slots=4))
    ctx = EpisodeContext("m")
    mw.setup_episode(ctx)
    drive(mw, ep, ctx)
    o = inner.seen[-1]
    assert o["memory/latents"].shape[0] == 8 and set(o) >= {"memory/times", "memory/bank_ids"}
    n = int(o["memory/mask"].sum())
    assert (np.diff(o["memory/times"][:n]) >= 0).all()


def test_lifecycle_state_in_ctx(episodes, small_encoder):
    ep, _ = episodes[0]
    inner, mw = make("latents", small_encoder)
    ctx = EpisodeContext("life")
    mw.setup_episode(ctx)
    assert "dynamem" in ctx.state and inner.resets == ["life"]
    drive(mw, ep, ctx, steps=20)
    mw.release(ctx)
    assert "dynamem" not in ctx.state and inner.releases == ["life"]
    mw.setup_episode(ctx)                                    # a new episode starts empty
    assert ctx.state["dynamem"].t == -1 and ctx.state["dynamem"].bank is None


def test_steps_in_order_and_retries_do_not_advance(episodes, small_encoder):
    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("o")
    mw.setup_episode(ctx)
    drive(mw, ep, ctx, steps=17)
    ctx.step = 16                                    # a retry of the step just served (anchor step)
    again = mw.act(ep.obs(16), ctx).info["memory"]
    assert again["step"] == 16 and again["anchor"] and ctx.state["dynamem"].writes == 1
    ctx.step = 18                                    # a gap
    with pytest.raises(BadRequest, match="next is 17"):
        mw.act(ep.obs(18), ctx)


def test_act_batch_matches_act(episodes, small_encoder):
    (ep0, _), (ep1, _) = episodes
    _, mw_b = make("latents", small_encoder)
    _, mw_s = make("latents", small_encoder)
    cb = [EpisodeContext("b0"), EpisodeContext("b1")]
    cs = [EpisodeContext("s0"), EpisodeContext("s1")]
    for c in cb + cs:
        (mw_b if c in cb else mw_s).setup_episode(c)
    for t in range(60):
        for c in cb + cs:
            c.step = t
            c.request_options = {"debug_memory": True}
        got = mw_b.act_batch([ep0.obs(t), ep1.obs(t)], cb)
        want = [mw_s.act(ep0.obs(t), cs[0]), mw_s.act(ep1.obs(t), cs[1])]
        for g, w in zip(got, want):
            assert all(g.info["memory_state"][k].tobytes() == w.info["memory_state"][k].tobytes()
                       for k in w.info["memory_state"])


def test_bad_observations_say_what_to_fix(episodes, small_encoder):
    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("bad")
    mw.setup_episode(ctx)
    o = ep.obs(0)
    with pytest.raises(BadRequest, match="observation/prev_action"):
        mw.act({k: v for k, v in o.items() if k != "observation/prev_action"}, ctx)
    with pytest.raises(BadRequest, match="multiples of 8"):
        mw.act({**o, "observation/image": np.zeros((60, 64, 3), np.uint8)}, ctx)
    with pytest.raises(ValueError, match="memory_token_dim"):
        DynaMem(RecordingBackbone("tokens"))


def test_spec_and_describe(small_encoder):
    mw = DynaMem(RecordingBackbone("latents"), MemoryConfig(), encoder=small_encoder)
    assert {"observation/image", "observation/state", "observation/prev_action"} <= set(mw.spec.observation)
    d = mw.describe()
    json.dumps(d)
    assert d["memory"]["bank"]["type"] == "dynamem" and d["memory"]["encoder_fingerprint"].startswith("builtin")


def test_a_served_observation_never_changes_afterwards(episodes, small_encoder):
    """Whatever keeps an observation (a recorder, an async batcher) sees the memory as it was served: later writes
    never reach arrays already handed to the backbone."""
    ep, _ = episodes[0]
    for memory in ("latents", "tokens"):
        inner = RecordingBackbone(memory)
        if memory == "tokens":
            inner._spec = PolicySpec(chunk_len=2, memory="tokens", memory_token_dim=8)
        mw = DynaMem(inner, MemoryConfig(projector_path=""), encoder=small_encoder)
        ctx = EpisodeContext(f"alias-{memory}")
        mw.setup_episode(ctx)
        kept = []
        for t in range(len(ep)):
            ctx.step = t
            mw.act(ep.obs(t), ctx)
            obs = inner.seen[-1]
            kept.append({k: (v, v.copy()) for k, v in obs.items() if k.startswith("memory/")})
        writes = ctx.state["dynamem"].writes
        assert writes >= 4
        changed = [(t, k) for t, d in enumerate(kept) for k, (served, snap) in d.items()
                   if served.tobytes() != snap.tobytes()]
        assert not changed, f"{memory}: {len(changed)} served arrays changed later, e.g. {changed[:3]}"
        assert all(not v.flags.writeable for d in kept for k, (v, _) in d.items() if k != "memory/times")


def _streamed(mw, ep, ctx, replan=5, chunk_len=10):
    """What a chunk broker sends: a query every min(replan, H) steps, the steps in between as ctx.observed."""
    from dynamem.protocol.policy import ObservedStep

    keys = mw.step_keys
    period = min(replan, chunk_len)
    replies = []
    pending = []
    for t in range(len(ep)):
        if t % period:
            pending.append(ObservedStep(t, {k: ep.obs(t)[k] for k in keys}))
            continue
        ctx.step, ctx.observed, ctx.request_options = t, tuple(pending), {"debug_memory": True}
        replies.append((t, mw.act(ep.obs(t), ctx).info))
        pending = []
    return replies


def test_observed_steps_reach_the_memory_as_every_step_does(episodes, small_encoder):
    """Streamed (a query every 5th step, the others observed) equals stepping every control step, byte for byte,
    and the anchors of the observed steps are reported."""
    from dynamem.memory.cache import build_episode_cache, diff_states

    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("stream")
    mw.setup_episode(ctx)
    cache = build_episode_cache(ep, mw.config, small_encoder)
    replies = _streamed(mw, ep, ctx)
    fired = []
    for t, info in replies:
        assert info["memory"]["step"] == t
        assert not diff_states(info["memory_state"], cache.state_at(t)), t
        fired += info["memory"]["anchor_steps"]
    last = replies[-1][0]
    assert fired == [int(s) for s in np.nonzero(cache.anchor[: last + 1])[0]] and len(fired) >= 4
    assert any(s % 5 for s in fired)                 # anchors on observed steps, which a query-only feed misses


def test_streamed_retries_do_not_advance_and_gaps_are_refused(episodes, small_encoder):
    from dynamem.protocol.policy import ObservedStep

    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("retry")
    mw.setup_episode(ctx)
    obs = lambda t: ep.obs(t)
    ctx.step = 0
    mw.act(obs(0), ctx)
    ctx.step, ctx.observed = 5, tuple(ObservedStep(s, obs(s)) for s in range(1, 5))
    first = mw.act(obs(5), ctx).info["memory"]
    assert first["step"] == 5 and first["observed"] == 4
    again = mw.act(obs(5), ctx).info["memory"]      # the same request again (the reply was lost)
    assert again["step"] == 5 and again["observed"] == 0 and ctx.state["dynamem"].t == 5
    ctx.step, ctx.observed = 12, tuple(ObservedStep(s, obs(s)) for s in range(8, 12))
    with pytest.raises(BadRequest, match="next is 6"):
        mw.act(obs(12), ctx)                           # steps 6, 7 never arrived
    ctx.step, ctx.observed = 9, tuple(ObservedStep(s, obs(s)) for s in (6, 8))
    with pytest.raises(BadRequest, match="consecutive"):
        mw.act(obs(9), ctx)
    bad = {**obs(7), "observation/image": np.zeros((8, 8, 3), np.uint8)}
    ctx.step, ctx.observed = 8, (ObservedStep(6, obs(6)), ObservedStep(7, bad))
    with pytest.raises(BadRequest, match="frame size changed"):
        mw.act(obs(8), ctx)
    assert ctx.state["dynamem"].t == 5                 # nothing was consumed from a refused request
    ctx.step, ctx.observed = 4, ()
    with pytest.raises(BadRequest, match="in order"):
        mw.act(obs(4), ctx)                            # a step older than the memory


def test_a_local_dynamem_behind_the_broker_sees_every_step(episodes, small_encoder):
    """No server: ActionChunkBroker(DynaMem(chunked backbone), replan=5) builds the bank of every control step."""
    from dynamem.client import ActionChunkBroker
    from dynamem.memory.cache import build_episode_cache, diff_states
    from dynamem.server.adapters.builtin import NoopPolicy

    ep, _ = episodes[1]
    mw = DynaMem(NoopPolicy(chunk_len=10), MemoryConfig(), encoder=small_encoder)
    broker = ActionChunkBroker(mw, replan=5)
    broker.begin("local", task="t")
    for t in range(len(ep)):
        broker.step(ep.obs(t))
    assert broker.queries == (len(ep) + 4) // 5
    sess = mw.session(broker._ctx)
    assert sess.t == (broker.queries - 1) * 5       # the steps after the last query wait for the next one
    cache = build_episode_cache(ep, mw.config, small_encoder)
    assert not diff_states(sess.bank.state(), cache.state_at(sess.t))
    assert sess.writes == int(cache.anchor[: sess.t + 1].sum()) >= 4
