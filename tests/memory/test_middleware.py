"""DynaMem middleware: what it attaches per spec, when the encoder runs, zeroing, debug state, lifecycle, order."""

from __future__ import annotations

import json

import numpy as np
import pytest
from dynamem.memory.banks import MultiBankConfig
from dynamem.memory.config import MemoryConfig
from dynamem.memory.middleware import DynaMem
from dynamem.memory.window import SlidingWindowEncoder
from dynamem.protocol import BadRequest, EpisodeContext
from membackbones import RecordingBackbone
from memhelpers import episodes, small_encoder  # noqa: F401 (fixtures)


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
    mw.reset(ctx)
    out = drive(mw, ep, ctx)
    last = inner.seen[-1]
    assert last["memory/latents"].shape == (32, 16, 8, 8) and last["memory/latents"].dtype == np.float32
    assert last["memory/mask"].dtype == bool and last["memory/mask"].sum() == out[-1].info["memory"]["slots_used"]
    assert out[-1].info["inner"] == "kept"          # the inner chunk's info survives
    assert "memory/tokens" not in last


def test_encoder_runs_only_at_anchors(episodes, small_encoder):
    ep, _ = episodes[0]
    inner, mw = make("latents", small_encoder)
    ctx = EpisodeContext("a")
    mw.reset(ctx)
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
    mw.reset(ctx)
    out = drive(mw, ep, ctx, options={"debug_memory": True})
    assert len(inner.seen) == len(ep) and all(set(seen) == set(ep.obs(0)) for seen in inner.seen)  # obs as sent
    mem = out[-1].info["memory"]
    assert mem["slots_used"] == min(mem["writes"], 32) and mem["writes"] >= 5   # the bank filled all the same
    assert out[-1].info["memory_state"]["mask"].sum() == out[-1].info["memory"]["slots_used"]


def test_info_is_json_scalars_and_debug_state_only_on_request(episodes, small_encoder):
    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("a")
    mw.reset(ctx)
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
    mw_z.reset(cz)
    mw_n.reset(cn)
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
    mw.reset(ctx)
    drive(mw, ep, ctx)
    o = inner.seen[-1]
    assert o["memory/latents"].shape[0] == 8 and set(o) >= {"memory/times", "memory/bank_ids"}
    n = int(o["memory/mask"].sum())
    assert (np.diff(o["memory/times"][:n]) >= 0).all()


def test_lifecycle_state_in_ctx(episodes, small_encoder):
    ep, _ = episodes[0]
    inner, mw = make("latents", small_encoder)
    ctx = EpisodeContext("life")
    mw.reset(ctx)
    assert "dynamem" in ctx.state and inner.resets == ["life"]
    drive(mw, ep, ctx, steps=20)
    mw.release(ctx)
    assert "dynamem" not in ctx.state and inner.releases == ["life"]
    mw.reset(ctx)                                    # a new episode starts empty
    assert ctx.state["dynamem"].t == -1 and ctx.state["dynamem"].bank is None


def test_steps_in_order_and_retries_do_not_advance(episodes, small_encoder):
    ep, _ = episodes[0]
    _, mw = make("latents", small_encoder)
    ctx = EpisodeContext("o")
    mw.reset(ctx)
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
        (mw_b if c in cb else mw_s).reset(c)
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
    mw.reset(ctx)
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
