"""The tokens path is exactly inert untrained, on a prefix-append backbone (memory tokens appended to a
softmax-attention prefix): an untrained projector's gate is closed, so every slot is masked and the actions are bit
for bit those of the backbone without memory. Zero tokens alone are not inert (they would shift the attention);
trained weights (gate open) change the actions, zeroing removes them, masked slots never matter."""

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

IN_DIM = 16 * 8 * 8      # a (16, 8, 8) latent of a 64x64 frame


def run(policy, ep, ctx=None, options=None):
    ctx = ctx or EpisodeContext("e")
    policy.setup_episode(ctx)
    out = []
    for t in range(len(ep)):
        ctx.step = t
        ctx.request_options = options or {}
        out.append(policy.act(ep.obs(t), ctx))
    return out


def test_untrained_projector_has_a_closed_gate_and_emits_zero_tokens():
    p = MemoryProjector(IN_DIM, 32, n_banks=3)
    assert not p.open and float(p.gate.detach()) == 0.0
    assert torch.count_nonzero(p.linear.weight) > 0          # the projection itself is trainable from step one
    lat = torch.randn(5, 16, 8, 8)
    tok = p(lat, torch.tensor([True, True, False, True, False]), torch.arange(5.0), torch.tensor([0, 1, 2, 0, 1]))
    assert tok.shape == (5, 32) and torch.count_nonzero(tok) == 0
    tok.sum().backward()
    assert p.gate.grad is not None                           # the gate gets a gradient through the closed state


def test_prefix_append_backbone_with_untrained_projector_is_bit_identical(episodes, small_encoder):
    ep, _ = episodes[0]
    plain = TorchTokensBackbone()
    wrapped = DynaMem(TorchTokensBackbone(), MemoryConfig(), encoder=small_encoder)
    a = run(plain, ep)
    b = run(wrapped, ep)
    assert sum(c.info["memory"]["anchor"] for c in b) >= 5
    assert b[-1].info["memory"]["slots_used"] >= 5
    assert all(x.actions.tobytes() == y.actions.tobytes() for x, y in zip(a, b))
    seen = wrapped.inner.seen[-1]
    assert "memory/tokens" in seen and "memory/tokens" not in plain.seen[-1]
    assert not seen["memory/mask"].any() and not seen["memory/tokens"].any()


def test_zero_tokens_unmasked_are_not_inert(episodes, small_encoder, tmp_path):
    """Why the gate masks: an open gate over an all-zero projection gives exactly-zero tokens with the bank's mask,
    and the prefix-append backbone's actions move (appended zeros take softmax weight)."""
    ep, _ = episodes[0]
    path = tmp_path / "zero_open.npz"
    np.savez(path, weight=np.zeros((32, IN_DIM), np.float32), bias=np.zeros(32, np.float32),
             gate=np.float32(1.0))
    plain = run(TorchTokensBackbone(), ep)
    mw = DynaMem(TorchTokensBackbone(), MemoryConfig(projector_path=str(path)), encoder=small_encoder)
    zeros = run(mw, ep)
    last = mw.inner.seen[-1]
    assert last["memory/mask"].sum() >= 5 and not last["memory/tokens"].any()
    change = max(float(np.abs(x.actions - y.actions).max()) for x, y in zip(plain, zeros))
    print(f"max action change, zero tokens unmasked: {change:.3f}")
    assert change > 1e-3, change


def test_trained_projector_changes_actions_and_zeroing_removes_it(episodes, small_encoder, tmp_path):
    ep, _ = episodes[0]
    rng = np.random.default_rng(0)
    path = tmp_path / "proj.npz"                              # no 'gate' array: trained weights, gate open
    np.savez(path, weight=rng.standard_normal((32, IN_DIM)).astype(np.float32) / 20,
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
    p = MemoryProjector(64, 8)
    with torch.no_grad():
        p.linear.bias.normal_()
        p.gate.fill_(1.0)
    bank = AppendOnlyBank((16, 2, 2), capacity=4)
    bank.write(np.ones((16, 2, 2), np.float32), 4)
    tok = p.project(bank.read())
    assert np.count_nonzero(tok[1:]) == 0 and np.count_nonzero(tok[0]) > 0


def test_rope_is_off_by_default_and_stays_an_option():
    assert MemoryConfig().rope is False and MemoryProjector(64, 8).rope is False
    lat, mask = torch.ones(2, 64), torch.tensor([True, True])
    for rope in (False, True):
        p = MemoryProjector(64, 8, rope=rope)
        with torch.no_grad():
            p.gate.fill_(1.0)
        a, b = p(lat, mask, torch.tensor([0.0, 40.0])), p(lat, mask, torch.tensor([0.0, 0.0]))
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) is (not rope)   # position only with RoPE


def test_projector_weights_round_trip_and_shape_errors(tmp_path):
    p = MemoryProjector(64, 8, n_banks=2)
    with torch.no_grad():
        p.bank_embed.normal_()
        p.gate.fill_(0.25)
    p.save_npz(str(tmp_path / "w.npz"))
    q = MemoryProjector(64, 8, n_banks=2, seed=1).load_npz(str(tmp_path / "w.npz"))
    assert torch.equal(p.linear.weight, q.linear.weight) and torch.equal(p.bank_embed, q.bank_embed)
    assert float(q.gate.detach()) == 0.25 and q.open
    closed = tmp_path / "closed.npz"
    MemoryProjector(64, 8, n_banks=2).save_npz(str(closed))
    assert not MemoryProjector(64, 8, n_banks=2).load_npz(str(closed)).open
    with pytest.raises(ValueError, match="weight\\(8, 32\\)"):
        MemoryProjector(32, 8, n_banks=2).load_npz(str(tmp_path / "w.npz"))
    np.savez(tmp_path / "g.npz", weight=np.zeros((8, 64), np.float32), bias=np.zeros(8, np.float32),
             gate=np.ones(3, np.float32))
    with pytest.raises(ValueError, match="one scalar"):
        MemoryProjector(64, 8).load_npz(str(tmp_path / "g.npz"))
