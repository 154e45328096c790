"""The compact current-scene vector memvla may read for control precision.

Source: the task's ``privileged/*`` observation keys. Every sim_eval task documents its ``privileged_obs`` as what a
camera could see *now* (object and button positions, drawer openings, cap depressions) and leaves out the hidden
variables its memory test is about: the mat a block came from (PutBackBlock: identical mats, no index), presses so
far (PressButtonN: only the current depression of each cap), cubes already in the opaque bin (BinFill: the cubes
on the table packed to the front, so a missing cube leaves no gap), the drawer that was open (ReopenDrawer: only
the current openings). The control arm (same network, memory zeroed in training) is the leak check: it must stay
near the memoryless-expert ceiling.

Layout: a fixed tuple of ``(key, size)`` pairs (the union over the training tasks, sorted by key); the vector is,
per pair, the key's values flattened to ``size`` float32, then for position keys (names ending in ``_pos``, size a
multiple of 3) the same points relative to the end effector (``pos - observation/state[:3]``: where the object is
from the gripper, the quantity a waypoint controller acts on), then one presence flag (1.0 when the observation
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


def is_relative(key: str, size: int) -> bool:
    """Whether a scene key holds points (x, y, z): a ``*_pos`` key of a multiple of 3 values, which the scene
    vector gives twice (as observed, and relative to the end effector), then one presence flag, like every key.
    Tools that rewrite a trained model's scene columns (scripts/memvla_widen_scene.py) follow this rule rather
    than restating it."""
    return key.endswith("_pos") and size % 3 == 0


def _width(key: str, size: int) -> int:
    return size * (2 if is_relative(key, size) else 1) + 1


def scene_dim(layout) -> int:
    return sum(_width(k, size) for k, size in layout)


def scene_vector(obs: Mapping, layout) -> np.ndarray:
    """One observation -> (scene_dim,) float32. Raises ``ValueError`` for a key of the wrong size."""
    parts = []
    eef = np.asarray(obs["observation/state"], np.float32)[:3] if "observation/state" in obs else None
    for key, size in layout:
        v = obs.get(key)
        if v is None:
            parts.append(np.zeros(_width(key, size), np.float32))
            continue
        a = np.asarray(v, np.float32).reshape(-1)
        if a.size != size:
            raise ValueError(f"{key!r} has {a.size} values; this memvla model was trained with {size}")
        parts.append(a)
        if is_relative(key, size):
            if eef is None:
                raise ValueError("the scene vector needs observation/state (relative positions)")
            parts.append((a.reshape(-1, 3) - eef[None]).reshape(-1))
        parts.append(np.ones(1, np.float32))
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def scene_matrix(arrays: Mapping[str, np.ndarray], layout, T: int, states: np.ndarray | None = None) -> np.ndarray:
    """Per-episode arrays ``{key: (T, ...)}`` and ``observation/state`` (T, Ds) -> (T, scene_dim) float32; row t
    equals :func:`scene_vector` of step t's observation."""
    parts = []
    eef = None if states is None else np.asarray(states, np.float32)[:, :3]
    for key, size in layout:
        v = arrays.get(key)
        if v is None:
            parts.append(np.zeros((T, _width(key, size)), np.float32))
            continue
        a = np.asarray(v, np.float32).reshape(T, -1)
        if a.shape[1] != size:
            raise ValueError(f"{key!r} has {a.shape[1]} values per step; the layout says {size}")
        parts.append(a)
        if is_relative(key, size):
            if eef is None:
                raise ValueError("scene_matrix needs the states (relative positions)")
            parts.append((a.reshape(T, -1, 3) - eef[:, None, :]).reshape(T, -1))
        parts.append(np.ones((T, 1), np.float32))
    return np.concatenate(parts, axis=1) if parts else np.zeros((T, 0), np.float32)
