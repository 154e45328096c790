"""The projector is zero at initialisation: a torch backbone with memory attached acts bit for bit like the same
backbone without it; trained (non-zero) weights do change the actions, and masked slots never matter."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dynamem.memory.banks import AppendOnlyBank
from dynamem.memory.config import MemoryConfig
from dynamem.memory.middleware import DynaMem
from dynamem.memory.projector import MemoryProjector
from dynamem.protocol import EpisodeContext
from membackbones import TorchTokensBackbone


def run(policy, ep, ctx=None, options=None):
    ctx = ctx or EpisodeContext("e")
    policy.setup_episode(ctx)
    out = []
    for t in range(len(ep)):
        ctx.step = t
        ctx.request_options = options or {}
        out.append(policy.act(ep.obs(t), ctx))
    return out


def test_zero_init_tokens_are_exactly_zero():
    p = MemoryProjector(16 * 8 * 8, 32, n_banks=3)
    lat = torch.randn(5, 16, 8, 8)
    tok = p(lat, torch.tensor([True, True, False, True, False]), torch.arange(5.0), torch.tensor([0, 1, 2, 0, 1]))
    assert tok.shape == (5, 32) and torch.count_nonzero(tok) == 0


def test_backbone_with_zero_init_projector_is_bit_identical(episodes, small_encoder):
    ep, _ = episodes[0]
    plain = TorchTokensBackbone()
    wrapped = DynaMem(TorchTokensBackbone(), MemoryConfig(), encoder=small_encoder)
    a = run(plain, ep)
    b = run(wrapped, ep)
    assert sum(c.info["memory"]["anchor"] for c in b) >= 5
    assert b[-1].info["memory"]["slots_used"] >= 5
    assert all(x.actions.tobytes() == y.actions.tobytes() for x, y in zip(a, b))
    assert "memory/tokens" in wrapped.inner.seen[-1] and "memory/tokens" not in plain.seen[-1]


def test_trained_projector_changes_actions_and_zeroing_removes_it(episodes, small_encoder, tmp_path):
    ep, _ = episodes[0]
    rng = np.random.default_rng(0)
    in_dim = 16 * 8 * 8
    path = tmp_path / "proj.npz"
    np.savez(path, weight=rng.standard_normal((32, in_dim)).astype(np.float32) / 20,
             bias=np.zeros(32, np.float32))
    plain = run(TorchTokensBackbone(), ep)
    trained = run(DynaMem(TorchTokensBackbone(), MemoryConfig(projector_path=str(path)), encoder=small_encoder), ep)
    first = next(t for t, c in enumerate(trained) if c.info["memory"]["slots_used"])
    assert all(plain[t].actions.tobytes() == trained[t].actions.tobytes() for t in range(first))
    assert not np.array_equal(plain[-1].actions, trained[-1].actions)
    zeroed = run(DynaMem(TorchTokensBackbone(), MemoryConfig(projector_path=str(path)), encoder=small_encoder), ep,
                 options={"zero_memory": True})
    assert all(x.actions.tobytes() == y.actions.tobytes() for x, y in zip(plain, zeroed))
    assert all(c.info["memory"]["zeroed"] for c in zeroed)


def test_masked_slots_never_matter():
    p = MemoryProjector(64, 8, rope=True)
    with torch.no_grad():
        p.linear.weight.normal_()
        p.linear.bias.normal_()
    bank = AppendOnlyBank((16, 2, 2), capacity=4)
    bank.write(np.ones((16, 2, 2), np.float32), 4)
    tok = p.project(bank.read())
    assert np.count_nonzero(tok[1:]) == 0 and np.count_nonzero(tok[0]) > 0


def test_projector_weights_round_trip_and_shape_errors(tmp_path):
    p = MemoryProjector(64, 8, n_banks=2)
    with torch.no_grad():
        p.linear.weight.normal_()
        p.bank_embed.normal_()
    p.save_npz(str(tmp_path / "w.npz"))
    q = MemoryProjector(64, 8, n_banks=2).load_npz(str(tmp_path / "w.npz"))
    assert torch.equal(p.linear.weight, q.linear.weight) and torch.equal(p.bank_embed, q.bank_embed)
    with pytest.raises(ValueError, match="weight\\(8, 32\\)"):
        MemoryProjector(32, 8, n_banks=2).load_npz(str(tmp_path / "w.npz"))
