"""The in-process ``pi05`` adapter around LeRobot's real ``PI05Policy`` / ``PI05Pytorch`` (lerobot 0.4.4).

The policy's PaliGemma-with-expert and the PaliGemma tokenizer are labelled stand-ins (tests/adapters/pi05_stub.py
says why: LeRobot's transformers fork is not on PyPI, the tokenizer comes from the hub); everything else that runs
is LeRobot's: ``embed_prefix``, ``sample_actions``, ``denoise_step``, the masks, the pre/post-processors.

- thesis parity: with the memory path untrained (DynaMem's projector gate closed, so every slot masked) the served
  actions are bit for bit those of the unwrapped LeRobot policy under the same noise;
- an open gate (trained projector) changes the actions once the bank holds a slot, and not before;
- the memory tokens sit after the language block with pad mask 1 / attention mask 0, their positions follow the
  prefix pad mask, the suffix's positions start after them;
- bad input is a typed ``bad_request``; a missing LeRobot a one-line error naming what to install.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("lerobot", reason="LeRobot 0.4.4: pip install --no-deps -r scripts/lerobot-nodeps.txt")

import pi05_stub as stub
import torch
from dynamem.memory.config import MemoryConfig
from dynamem.memory.encoders import BuiltinCausalEncoder
from dynamem.memory.middleware import DynaMem
from dynamem.memory.synthetic import synthetic_episode
from dynamem.memory.window import SlidingWindowEncoder
from dynamem.protocol import BadRequest, EpisodeContext
from dynamem.server.adapters.pi05 import PI05Adapter, request_noise

torch.set_num_threads(1)
IN_DIM = 16 * 8 * 8  # the small encoder's (16, 8, 8) latent of a 64x64 frame
STEPS = 22           # the synthetic episode's first anchor fires at step 16


@pytest.fixture(scope="module")
def parts():
    mp = pytest.MonkeyPatch()
    cfg = stub.make_config()
    pre, post = stub.make_processors(cfg, mp)
    yield cfg, pre, post
    mp.undo()


def adapter(parts, seed=0, **kw) -> PI05Adapter:
    cfg, pre, post = parts
    return PI05Adapter(stub.make_policy(cfg, seed=seed), pre, post, **kw)


def obs_for(i: int, h: int = 40, w: int = 56) -> dict:
    rng = np.random.default_rng(i)
    return {"observation/image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "observation/state": rng.uniform(-1, 1, 8).astype(np.float32), "prompt": f"put bowl {i} on the plate"}


def reference(parts, policy, obs: dict, episode_id: str, step: int, seed: int = 0) -> np.ndarray:
    """The unwrapped LeRobot call: our observation laid out as LeRobot's batch by hand, the checkpoint's
    pre-processor, ``predict_action_chunk`` under the request's noise, the post-processor."""
    cfg, pre, post = parts
    batch = {"task": [obs["prompt"]],
             "observation.state": torch.from_numpy(obs["observation/state"]).unsqueeze(0)}
    for ours, key in zip(("observation/image", "observation/wrist_image"), stub.CAMERAS, strict=True):
        if ours in obs:
            batch[key] = torch.from_numpy(obs[ours]).permute(2, 0, 1).float().div(255.0).unsqueeze(0)
    noise = request_noise(seed, episode_id, step, (1, cfg.chunk_size, cfg.max_action_dim))
    with torch.inference_mode():
        out = post(policy.predict_action_chunk(pre(batch), noise=noise))
    return out.numpy()[0]


def ctx_at(eid: str, step: int) -> EpisodeContext:
    c = EpisodeContext(eid)
    c.step = step
    return c


def memory(n: int = 4, valid=(True, False, True, False), seed: int = 7) -> dict:
    rng = np.random.default_rng(seed)
    return {"memory/tokens": rng.standard_normal((n, stub.WIDTH)).astype(np.float32),
            "memory/mask": np.array(valid, np.bool_)}


def test_spec_and_unwrapped_parity_without_memory(parts):
    a = adapter(parts)
    s = a.spec
    assert (s.chunk_len, s.action_dim, s.memory, s.memory_token_dim) == (6, 7, "tokens", stub.WIDTH)
    assert s.observation["observation/wrist_image"].required is False
    ref = stub.make_policy(parts[0])                                # same weights, not wrapped
    for i in range(3):
        o = obs_for(i)
        got = a.act(o, ctx_at("ep", i)).actions
        want = reference(parts, ref, o, "ep", i)
        assert got.shape == (6, 7) and got.dtype == np.float32
        assert got.tobytes() == want.tobytes()
    # the noise is the request's: another step, another chunk
    assert not np.array_equal(a.act(obs_for(0), ctx_at("ep", 1)).actions, a.act(obs_for(0), ctx_at("ep", 0)).actions)


def test_masked_memory_rows_are_absent_and_unmasked_rows_change_the_actions(parts):
    a = adapter(parts)
    o, c = obs_for(3), ctx_at("ep", 5)
    plain = a.act(o, c).actions
    closed = a.act({**o, **memory(valid=(False,) * 4)}, c)       # any values, all masked: the closed gate
    assert closed.actions.tobytes() == plain.tobytes() and closed.info["pi05"]["memory_tokens"] == 0
    opened = a.act({**o, **memory()}, c)
    assert opened.info["pi05"]["memory_tokens"] == 2
    assert np.abs(opened.actions - plain).max() > 1e-4
    # masked rows' contents never matter; the unmasked rows do
    other = memory(seed=8)
    other["memory/tokens"][[0, 2]] = memory()["memory/tokens"][[0, 2]]
    assert a.act({**o, **other}, c).actions.tobytes() == opened.actions.tobytes()
    assert a.act({**o, **memory(seed=9)}, c).actions.tobytes() != opened.actions.tobytes()
    # memory=0: the same policy served memory-unaware ignores memory keys
    b = adapter(parts, memory=False)
    assert b.spec.memory is None and b.act({**o, **memory()}, c).actions.tobytes() == plain.tobytes()


def test_memory_tokens_follow_the_language_block_in_the_bidirectional_prefix(parts):
    a = adapter(parts)
    net = a.model.paligemma_with_expert
    o, k = obs_for(4), 2
    for mem in ({}, memory()):
        net.calls.clear()
        a.act({**o, **mem}, ctx_at("ep", 0))
        pre_call, *suffix_calls = net.calls
        assert pre_call["part"] == "prefix" and len(suffix_calls) == parts[0].num_inference_steps
        if not mem:
            base_mask, base_pos, base_suffix = pre_call["mask"], pre_call["positions"], suffix_calls[0]["positions"]
    n_img = 2 * (32 // 8) ** 2                                       # two cameras at 32x32, 8x8 patches
    n_lang = parts[0].tokenizer_max_length
    n_prefix = n_img + n_lang
    mask, pos = pre_call["mask"][0, 0], pre_call["positions"][0]
    assert mask.shape == (n_prefix + k, n_prefix + k)
    attend = mask == 0                                               # LeRobot's additive mask: 0 = attends
    valid_lang = int(attend[0, n_img:n_prefix].sum())                # the real (unpadded) language tokens
    valid = n_img + valid_lang
    assert 10 < valid_lang < n_lang
    # the prefix without memory is untouched by the injection
    assert torch.equal(pre_call["mask"][..., :n_prefix, :n_prefix], base_mask)
    assert torch.equal(pos[:n_prefix], base_pos[0])
    # memory: pad mask 1, attention mask 0 = every valid prefix token and each memory token see each other
    rows = torch.cat([torch.arange(valid), torch.arange(n_prefix, n_prefix + k)])
    assert attend[rows][:, rows].all()
    assert not attend[rows][:, n_prefix - (n_lang - valid_lang):n_prefix].any()   # language padding stays out
    # positions follow the pad mask: right after the last real language token; the suffix after them
    assert pos[n_prefix:].tolist() == list(range(valid, valid + k))
    s_pos = suffix_calls[0]["positions"][0]
    assert s_pos.tolist() == list(range(valid + k, valid + k + parts[0].chunk_size))
    assert (base_suffix[0] + k).tolist() == s_pos.tolist()
    # the suffix (action) tokens see the whole valid prefix, memory included
    s_attend = suffix_calls[0]["mask"][0, 0] == 0
    assert s_attend[:, rows].all() and s_attend.shape == (parts[0].chunk_size, n_prefix + k + parts[0].chunk_size)


def test_batch_groups_by_memory_rows(parts):
    a = adapter(parts)
    obs = [obs_for(10), {**obs_for(11), **memory()}, obs_for(12)]
    ctxs = [ctx_at(f"e{i}", 3) for i in range(3)]
    batch = a.act_batch(obs, ctxs)
    for o, c, got in zip(obs, ctxs, batch, strict=True):
        np.testing.assert_allclose(got.actions, a.act(o, c).actions, rtol=1e-5, atol=1e-5)
    assert [b.info["pi05"]["memory_tokens"] for b in batch] == [0, 2, 0]


def test_bad_input_is_a_typed_error(parts):
    a = adapter(parts)
    o, c = obs_for(0), ctx_at("ep", 0)
    cases = {
        "prompt": {k: v for k, v in o.items() if k != "prompt"},
        "observation/state": {**o, "observation/state": np.zeros(9, np.float32)},
        "observation/image": {**o, "observation/image": np.zeros((8, 8, 4), np.uint8)},
        "memory/tokens": {**o, "memory/tokens": np.zeros((3, stub.WIDTH + 1), np.float32),
                          "memory/mask": np.ones(3, np.bool_)},
        "memory/mask": {**o, **memory(), "memory/mask": np.ones(3, np.bool_)},
    }
    for key, bad in cases.items():
        with pytest.raises(BadRequest, match=key.replace("/", ".")):
            a.act(bad, c)
    with pytest.raises(ValueError, match="cameras"):
        adapter(parts, cameras=["observation.images.nope"])


def _episode_run(parts, *, projector_path: str, eid: str, inproc_factory):
    """One synthetic episode served by an in-process PolicyServer: DynaMem (small encoder) over the adapter."""
    from dynamem.client import PolicyClient

    ep, _ = synthetic_episode(size=64, seed=0)
    mw = DynaMem(adapter(parts), MemoryConfig(projector_path=projector_path),
                 encoder=SlidingWindowEncoder(BuiltinCausalEncoder(width=16, seed=0)))
    _, transport = inproc_factory(mw, policy_name="pi05")
    obs, out = [], []
    with PolicyClient("pi05", namespace="inproc", transport=transport, timeout_s=30.0,
                      discover_timeout_s=5.0) as c:
        assert c.meta.spec.memory == "tokens"
        c.begin(eid, task="t")
        for t in range(STEPS):
            o = {**ep.obs(t), "prompt": "find the hidden cube"}  # the anchor detector also reads prev_action
            obs.append(o)
            out.append(c.act(o))
        with pytest.raises(BadRequest, match="observation/state"):
            c.act({**obs[0], "observation/state": np.zeros(3, np.float32)})
        c.end()
    return obs, out


def test_served_untrained_memory_is_bit_identical_and_an_open_gate_moves_it(parts, inproc_factory, tmp_path):
    ref = stub.make_policy(parts[0])
    obs, closed = _episode_run(parts, projector_path="", eid="closed", inproc_factory=inproc_factory)
    assert closed[-1].info["memory"]["slots_used"] >= 1                 # the bank was written ...
    for t, (o, r) in enumerate(zip(obs, closed, strict=True)):          # ... and the actions are the unwrapped ones
        assert r.actions.tobytes() == reference(parts, ref, o, "closed", t).tobytes(), t
    rng = np.random.default_rng(0)
    proj = str(tmp_path / "proj.npz")                                   # trained projector: gate open at 1
    np.savez(proj, weight=(rng.standard_normal((stub.WIDTH, IN_DIM)) / IN_DIM ** 0.5).astype(np.float32),
             bias=np.zeros(stub.WIDTH, np.float32))
    _, opened = _episode_run(parts, projector_path=proj, eid="open", inproc_factory=inproc_factory)
    first = next(t for t, r in enumerate(opened) if r.info["memory"]["slots_used"])
    for t in range(first):                                              # an empty bank: nothing appended
        assert opened[t].actions.tobytes() == reference(parts, ref, obs[t], "open", t).tobytes(), t
    moved = [float(np.abs(opened[t].actions - reference(parts, ref, obs[t], "open", t)).max())
             for t in range(first, STEPS)]
    assert first < STEPS - 2 and min(moved) > 1e-4


def test_the_registry_names_pi05_without_importing_lerobot(monkeypatch, tmp_path):
    code = ("import sys; from dynamem.server import adapters as a; assert 'pi05' in a.available_backbones(); "
            "import dynamem.server.daemon; assert 'lerobot' not in sys.modules and 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    from dynamem.server.adapters import make_backbone, pi05

    with pytest.raises(ValueError, match="checkpoint"):
        make_backbone("pi05")
    with pytest.raises(ValueError, match="model.safetensors"):
        make_backbone("pi05", checkpoint=str(__import__("pathlib").Path(__file__).parent))
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="fix/lerobot_openpi"):      # refused before the 3B model is built
        make_backbone("pi05", checkpoint=str(tmp_path))
    real = pi05.importlib.util.find_spec
    monkeypatch.setattr(pi05.importlib.util, "find_spec", lambda n, *a: None if n == "lerobot" else real(n, *a))
    with pytest.raises(ValueError, match="lerobot-nodeps.txt"):
        make_backbone("pi05", checkpoint="lerobot/pi05_libero")
