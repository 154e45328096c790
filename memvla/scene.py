"""The compact current-scene vector memvla may read for control precision.

Source: the task's ``privileged/*`` observation keys. Every sim_eval task documents its ``privileged_obs`` as what a
camera could see *now* (object and button positions, drawer openings, cap depressions) and leaves out the hidden
variables its memory test is about: the mat a block came from (PutBackBlock: identical mats, no index), presses so
far (PressButtonN: only the current depression of each cap), cubes already in the opaque bin (BinFill: the cubes
on the table packed to the front, so a missing cube leaves no gap), the drawer that was open (ReopenDrawer: only
the current openings). The control arm (same network, memory zeroed in training) is the leak check: it must stay
near the memoryless-expert ceiling.

Layout: a fixed tuple of ``(key, size)`` pairs (the union over the training tasks, sorted by key); the vector is,
per pair, the key's values flattened to ``size`` float32 followed by one presence flag (1.0 when the observation
has the key, 0.0 and zeros when it does not). The one function both the training path and the served path call is
:func:`scene_vector` (per step) / :func:`scene_matrix` (per episode, the same arithmetic: a float32 cast and a
concatenation).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["SCENE_OBS_KEY", "SCENE_PREFIX", "scene_dim", "scene_layout", "scene_matrix", "scene_vector"]

SCENE_PREFIX = "privileged/"
SCENE_OBS_KEY = "memvla/scene"   # a scene vector already built (the training path's observations)


def scene_layout(shapes: Mapping[str, tuple[int, ...]]) -> tuple[tuple[str, int], ...]:
    """``{key: per-step shape}`` (keys with the ``privileged/`` prefix) -> the layout (sorted by key)."""
    out = []
    for k in sorted(shapes):
        if not k.startswith(SCENE_PREFIX):
            raise ValueError(f"scene keys start with {SCENE_PREFIX!r}; got {k!r}")
        out.append((k, int(np.prod(shapes[k], dtype=np.int64))))
    return tuple(out)


def scene_dim(layout) -> int:
    return sum(size + 1 for _, size in layout)


def scene_vector(obs: Mapping, layout) -> np.ndarray:
    """One observation -> (scene_dim,) float32. Raises ``ValueError`` for a key of the wrong size."""
    parts = []
    for key, size in layout:
        v = obs.get(key)
        if v is None:
            parts.append(np.zeros(size + 1, np.float32))
            continue
        a = np.asarray(v, np.float32).reshape(-1)
        if a.size != size:
            raise ValueError(f"{key!r} has {a.size} values; this memvla model was trained with {size}")
        parts.append(a)
        parts.append(np.ones(1, np.float32))
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def scene_matrix(arrays: Mapping[str, np.ndarray], layout, T: int) -> np.ndarray:
    """Per-episode arrays ``{key: (T, ...)}`` -> (T, scene_dim) float32; row t equals :func:`scene_vector` of
    step t's observation."""
    parts = []
    for key, size in layout:
        v = arrays.get(key)
        if v is None:
            parts.append(np.zeros((T, size + 1), np.float32))
            continue
        a = np.asarray(v, np.float32).reshape(T, -1)
        if a.shape[1] != size:
            raise ValueError(f"{key!r} has {a.shape[1]} values per step; the layout says {size}")
        parts.append(a)
        parts.append(np.ones((T, 1), np.float32))
    return np.concatenate(parts, axis=1) if parts else np.zeros((T, 0), np.float32)
