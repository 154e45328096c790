"""Per-task memvla models behind one server (``--arg checkpoint=a,b``: routed by prompt) and float16 exports
(``dynamem export``): the routed server gives bit for bit the actions of the model that owns each prompt, a mixed
batch is split and put back in order, an unknown prompt is a BadRequest naming the prompts served, checkpoints
with different wire layouts are refused, and a float16 file loads to the rounded float32 network with its
normalisation buffers untouched."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")


def _net(prompts, seed, **kw):
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    torch.manual_seed(seed)
    net = MemVLANet(MemVLAConfig(prompts=tuple(prompts), dim=32, heads=2, max_slots=8, trunk_blocks=1, **kw))
    with torch.no_grad():
        for b in net.buffers():  # normalisation statistics that are not 0/1, to see that they survive an export
            b.add_(torch.rand_like(b) * 0.1)
    return net.eval()


def _save(tmp_path, name, net, dtype="float32"):
    from dynamem.memvla.checkpoint import save_checkpoint

    path = tmp_path / f"{name}.safetensors"
    save_checkpoint(path, net, {"arm": "memory"}, dtype=dtype)
    return str(path)


def _obs(prompt, seed):
    g = np.random.default_rng(seed)
    return {"observation/image": g.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "observation/state": g.standard_normal(8).astype(np.float32),
            "observation/prev_action": g.standard_normal(7).astype(np.float32), "prompt": prompt,
            "memory/latents": g.standard_normal((8, 16, 8, 8)).astype(np.float32),
            "memory/mask": np.arange(8) < 3, "memory/times": np.arange(8, dtype=np.float32) * 4}


def test_a_routed_server_acts_as_the_model_that_owns_each_prompt(tmp_path):
    from dynamem.protocol import BadRequest
    from dynamem.server.adapters.memvla import MemVLAPolicy

    a = _save(tmp_path, "a", _net(["open the drawer", "press the button"], 1))
    b = _save(tmp_path, "b", _net(["press the button", "fill the bin"], 2))
    routed = MemVLAPolicy(f"{a}, {b}")
    only_a, only_b = MemVLAPolicy(a), MemVLAPolicy(b)
    assert routed.describe()["routes"] == {"fill the bin": b, "open the drawer": a, "press the button": a}
    batch = [_obs("fill the bin", 0), _obs("open the drawer", 1), _obs("press the button", 2),
             _obs("fill the bin", 3)]
    got = routed.act_batch(batch, [None] * 4)
    want_a = only_a.act_batch([batch[1], batch[2]], [None] * 2)
    want_b = only_b.act_batch([batch[0], batch[3]], [None] * 2)
    for g, w in zip(got, [want_b[0], want_a[0], want_a[1], want_b[1]]):
        assert np.array_equal(g.actions, w.actions)
    # the first checkpoint that knows a prompt owns it: b's own "press the button" differs from a's
    assert not np.array_equal(only_b.act(batch[2]).actions, got[2].actions)
    with pytest.raises(BadRequest, match="fill the bin"):
        routed.act(_obs("stack the cubes", 4))


def test_checkpoints_with_different_wire_layouts_are_refused(tmp_path):
    from dynamem.server.adapters.memvla import MemVLAPolicy

    a = _save(tmp_path, "a", _net(["open the drawer"], 1))
    c = _save(tmp_path, "c", _net(["fill the bin"], 2, chunk_len=5))
    with pytest.raises(ValueError, match="chunk_len"):
        MemVLAPolicy(f"{a},{c}")


def test_a_float16_export_loads_as_the_rounded_network(tmp_path):
    from dynamem.memvla.checkpoint import load_checkpoint, read_metadata

    net = _net(["open the drawer"], 3)
    src = _save(tmp_path, "src", net)
    out = tmp_path / "half.safetensors"
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "export", src, "-o", str(out)],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert "float16" in r.stdout and "largest parameter change" in r.stdout
    half = load_checkpoint(out)
    params = dict(half.named_parameters())
    for k, v in net.named_parameters():
        assert params[k].dtype == torch.float32
        assert torch.equal(params[k], v.detach().half().float()), k
    for (k, v), (k2, v2) in zip(net.named_buffers(), half.named_buffers()):
        assert k == k2 and torch.equal(v, v2), k
    md = read_metadata(out)
    assert md["dtype"] == "float16" and md["arm"] == "memory" and "sha256=" in md["exported_from"]
    assert out.stat().st_size < 0.6 * (tmp_path / "src.safetensors").stat().st_size
    bad = subprocess.run([sys.executable, "-m", "dynamem.cli", "export", src, "-o", src],
                         capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 2 and "must differ" in bad.stderr
