"""Widen a memvla checkpoint's scene input to a task whose scene keys grew (more objects on the table).

    .venv/bin/python scripts/memvla_widen_scene.py IN.safetensors OUT.safetensors KEY=SIZE [KEY=SIZE ...]

e.g. ``privileged/cube_pos=33 privileged/cube_red=11 privileged/cube_valid=11 privileged/cube_yaw=11`` for BinFill
after its spare counts went from 1..2 to 1..5 (2026-12-23: up to 11 cubes on the table instead of 8).

What it is for: a DAgger round 0 (``dynamem study --dagger-round0``) only has to visit plausible states for the
expert to label, so a model trained on the narrower layout can serve as round 0 once its input accepts the wider
observations. Each widened key keeps its old values in place and appends the new entries after them (in the
scene vector's layout, :mod:`dynamem.memvla.scene`: values, then for position keys the same points relative to the
end effector, then the presence flag); every weight that reads a new entry is zero and its normalisation is
(mean 0, std 1), so the widened model acts exactly as the old one on the entries it knew and ignores the rest.
It is not a way to ship a model for the wider task: the final arms are trained on the wider observations.
"""

from __future__ import annotations

import json
import sys

import numpy as np
from dynamem.memvla.scene import is_relative, scene_dim
from safetensors.numpy import load_file, save_file


def column_map(old_layout, new_sizes: dict[str, int]) -> tuple[list[tuple[str, int]], np.ndarray]:
    """(new layout, for every new column the old column it copies or -1 for a new, zero-weighted entry)."""
    new_layout, src = [], []
    col = 0
    for key, size in old_layout:
        size = int(size)
        new = int(new_sizes.get(key, size))
        if new < size:
            raise ValueError(f"{key}: {size} -> {new}: this script only widens")
        if is_relative(key, size) and new % 3:
            raise ValueError(f"{key} holds points (x, y, z): its new size must be a multiple of 3, got {new}")
        blocks = 2 if is_relative(key, size) else 1
        for _ in range(blocks):
            src += list(range(col, col + size)) + [-1] * (new - size)
            col += size
        src.append(col)  # the presence flag
        col += 1
        new_layout.append((key, new))
    unknown = set(new_sizes) - {k for k, _ in old_layout}
    if unknown:
        raise ValueError(f"not scene keys of this checkpoint: {sorted(unknown)}")
    return new_layout, np.asarray(src)


def widen(tensors: dict[str, np.ndarray], meta: dict[str, str], new_sizes: dict[str, int]):
    cfg = json.loads(meta["config"])
    old_layout = [tuple(p) for p in cfg["scene_keys"]]
    new_layout, src = column_map(old_layout, new_sizes)
    old_dim, new_dim = scene_dim(old_layout), scene_dim(new_layout)
    if tensors["scene_mean"].shape != (old_dim,):
        raise ValueError(f"scene_mean has shape {tensors['scene_mean'].shape}; the config's layout gives {old_dim}")
    keep = src >= 0

    def cols(a: np.ndarray, fill: float) -> np.ndarray:
        out = np.full((*a.shape[:-1], new_dim), fill, a.dtype)
        out[..., keep] = a[..., src[keep]]
        return out

    out = dict(tensors)
    out["scene_mean"] = cols(tensors["scene_mean"], 0.0)
    out["scene_std"] = cols(tensors["scene_std"], 1.0)
    out["scene_in.weight"] = cols(tensors["scene_in.weight"], 0.0)
    if "head_now.0.weight" in tensors:  # its input is [scene, state, (previous action)]
        w = tensors["head_now.0.weight"]
        out["head_now.0.weight"] = np.concatenate([cols(w[:, :old_dim], 0.0), w[:, old_dim:]], axis=1)
    cfg["scene_keys"] = [list(p) for p in new_layout]
    meta = dict(meta, config=json.dumps(cfg), widened_scene=json.dumps(new_sizes))
    return out, meta


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    src, dst, *pairs = argv
    sizes = {}
    for p in pairs:
        key, _, val = p.partition("=")
        if not val.isdigit():
            print(f"expected KEY=SIZE, got {p!r}", file=sys.stderr)
            return 2
        sizes[key] = int(val)
    from safetensors import safe_open

    with safe_open(src, "np") as f:
        meta = f.metadata() or {}
    if "config" not in meta:
        print(f"{src}: no memvla config in its metadata", file=sys.stderr)
        return 2
    tensors, meta = widen(load_file(src), meta, sizes)
    save_file(tensors, dst, metadata=meta)
    print(f"{dst}: scene input {scene_dim([tuple(p) for p in json.loads(meta['config'])['scene_keys']])} wide")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
