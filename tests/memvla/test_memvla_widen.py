"""scripts/memvla_widen_scene.py: a checkpoint widened to more scene entries loads, acts exactly as the original
on the entries it knew and ignores the new ones (how the five-spare BinFill study got its DAgger round 0 from a two-spare model)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[2]
WIDER = {"privileged/cube_pos": 33, "privileged/cube_red": 11, "privileged/cube_valid": 11, "privileged/cube_yaw": 11}
NARROW = {"privileged/cube_pos": 24, "privileged/cube_red": 8, "privileged/cube_valid": 8, "privileged/cube_yaw": 8}


def _two_spare_model(path: Path) -> Path:
    """A checkpoint with the two-spare BinFill layout (8-row cube arrays), as the study's round 0 was: the shipped
    five-task model's network with those arrays narrowed, fresh weights and non-trivial scene statistics (the
    two-spare models left checkpoints/memvla/ on 2026-12-25)."""
    from dataclasses import replace

    from dynamem.memvla.checkpoint import read_config, save_checkpoint
    from dynamem.memvla.model import MemVLANet

    cfg = read_config(ROOT / "checkpoints" / "memvla" / "five_task.memory.safetensors")
    cfg = replace(cfg, scene_keys=tuple((k, NARROW.get(k, n)) for k, n in cfg.scene_keys))
    torch.manual_seed(0)
    net = MemVLANet(cfg)
    with torch.no_grad():
        net.scene_mean.copy_(torch.randn(cfg.scene_dim))
        net.scene_std.copy_(torch.rand(cfg.scene_dim) + 0.5)
    save_checkpoint(path, net)
    return path


def _script():
    spec = importlib.util.spec_from_file_location("memvla_widen_scene", ROOT / "scripts" / "memvla_widen_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_widened_checkpoint_acts_as_the_original_on_known_entries(tmp_path):
    from dynamem.memvla.checkpoint import load_checkpoint

    script = _script()
    narrow = _two_spare_model(tmp_path / "two_spare.safetensors")
    out = tmp_path / "wide.safetensors"
    assert script.main([str(narrow), str(out), *(f"{k}={v}" for k, v in WIDER.items())]) == 0
    old, new = load_checkpoint(narrow), load_checkpoint(out)
    assert dict(new.cfg.scene_keys)["privileged/cube_pos"] == 33 and new.cfg.scene_dim == old.cfg.scene_dim + 2 * 9 + 3 * 3
    _, src = script.column_map(old.cfg.scene_keys, WIDER)
    g = torch.Generator().manual_seed(0)
    x_old = torch.randn(4, old.cfg.scene_dim, generator=g) * 3
    x_new = torch.randn(4, new.cfg.scene_dim, generator=g) * 3  # the new entries hold anything
    keep = torch.from_numpy(src >= 0)
    x_new[:, keep] = x_old[:, torch.from_numpy(src[src >= 0])]
    with torch.no_grad():
        a = old.scene_in((x_old - old.scene_mean) / old.scene_std)
        b = new.scene_in((x_new - new.scene_mean) / new.scene_std)
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
        rest = torch.randn(4, old.head_now[0].in_features - old.cfg.scene_dim, generator=g)
        ha = old.head_now[0](torch.cat([(x_old - old.scene_mean) / old.scene_std, rest], -1))
        hb = new.head_now[0](torch.cat([(x_new - new.scene_mean) / new.scene_std, rest], -1))
        torch.testing.assert_close(ha, hb, rtol=0, atol=1e-5)
    # every other tensor is untouched
    from safetensors.numpy import load_file

    t_old, t_new = load_file(narrow), load_file(out)
    widened = {"scene_mean", "scene_std", "scene_in.weight", "head_now.0.weight"}
    assert all(np.array_equal(t_old[k], t_new[k]) for k in t_old if k not in widened)


def test_widen_refuses_narrowing_and_unknown_keys(tmp_path):
    script = _script()
    cfg_layout = [("privileged/cube_pos", 24), ("privileged/cube_red", 8)]
    with pytest.raises(ValueError, match="only widens"):
        script.column_map(cfg_layout, {"privileged/cube_pos": 21})
    with pytest.raises(ValueError, match="multiple of 3"):
        script.column_map(cfg_layout, {"privileged/cube_pos": 25})
    with pytest.raises(ValueError, match="not scene keys"):
        script.column_map(cfg_layout, {"privileged/drawer_q": 3})
    src = _two_spare_model(tmp_path / "two_spare.safetensors")
    assert script.main([str(src), str(tmp_path / "x.safetensors"), "privileged/cube_pos=abc"]) == 2
