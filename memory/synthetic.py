"""Synthetic recorded episodes with known events, in the robomimic layout ``dynamem collect`` writes.

For tests and benchmarks that must not need a simulator: a scripted eef trajectory (reach, stop, close gripper,
carry with a wrist turn, stop, open, retreat) at a Panda-like orientation whose axis-angle sits at the pi wrap
(the representation flips sign from step to step; the rotation does not), rendered as simple frames in which the
gripper state, the position and the stage are visible. ``designed_events`` says where the R5* events are.
"""

from __future__ import annotations

import math

import numpy as np

from .cache import RecordedEpisode

__all__ = ["designed_events", "synthetic_episode", "write_episode_file"]


def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def _axis_angle(q):
    w, x, y, z = q
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return (0.0, 0.0, 0.0)
    th = 2.0 * math.atan2(n, w)
    return (th * x / n, th * y / n, th * z / n)


def _segments(scale: int):
    """(kind, length) pieces; kinds: still, move(direction), turn(move + wrist)."""
    s = scale
    return [("still", 10 * s), ("move", 30 * s, (1, 0, 0)), ("still", 15 * s), ("grip", 0, +1.0),
            ("still", 15 * s), ("turn", 30 * s, (0, 1, 0)), ("still", 20 * s), ("grip", 0, -1.0),
            ("still", 10 * s), ("move", 30 * s, (-1, -1, 0)), ("still", 20 * s)]


def designed_events(scale: int = 1) -> dict[str, list[int]]:
    """Frames at which the designed episode's events happen (the truth the detector is checked against)."""
    t, ev = 0, {"gripper": [], "motion": [], "wrist": [], "stage": []}
    for seg in _segments(scale):
        kind, n = seg[0], seg[1]
        if kind == "grip":
            ev["gripper"].append(t + 1)           # the command executed at t shows in prev_action at t + 1
            ev["stage"].append(t)
            continue
        if kind in ("move", "turn"):              # an action after obs t moves the eef seen at obs t + 1
            ev["motion"] += [t + 1, t + n + 1]
            if kind == "turn":
                ev["wrist"].append(t + 1)
        t += n
    return ev


def synthetic_episode(size: int = 64, seed: int = 0, scale: int = 1, name: str = "demo_0",
                      speed: float = 0.012, turn_rate: float = 0.06) -> tuple[RecordedEpisode, np.ndarray]:
    """-> (episode, actions (T, 7)); frames (T, size, size, 3); ``seed`` perturbs the start and the noise."""
    rng = np.random.default_rng(seed)
    pos = np.array([0.0, 0.0, 0.9]) + rng.normal(0, 0.02, 3)
    phi, grip = 0.0, -1.0
    states, prev, frames, actions = [], [], [], []
    last_action = np.zeros(7, np.float32)
    base = rng.integers(40, 80)
    t = 0
    plan = []
    for seg in _segments(scale):
        if seg[0] == "grip":
            plan.append(("grip", seg[2]))
        else:
            plan += [(seg[0], seg[2] if len(seg) > 2 else None)] * seg[1]
    stage = 0
    for step in plan:
        if step[0] == "grip":
            grip = step[1]
            stage += 1
            continue
        # observation at t
        q = _qmul((math.cos((math.pi + 0.002 * math.sin(3.0 * t)) / 2), math.sin((math.pi + 0.002 *
                                                                                  math.sin(3.0 * t)) / 2), 0, 0),
                  (math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2)))
        aa = _axis_angle(q)
        gq = 0.04 if grip < 0 else 0.01
        states.append(np.array([*pos, *aa, gq, -gq], np.float32))
        prev.append(last_action.copy())
        frames.append(_render(size, pos, phi, grip, stage, base, rng))
        # action executed after obs t
        kind, d = step
        a = np.zeros(7, np.float32)
        a[6] = grip
        if kind in ("move", "turn"):
            v = np.asarray(d, float)
            v = v / np.linalg.norm(v)
            pos = pos + speed * v
            a[:3] = np.clip(v * speed / 0.05, -1, 1)
        if kind == "turn":
            phi += turn_rate
            a[5] = turn_rate / 0.5
        actions.append(a)
        last_action = a
        t += 1
    ds = designed_events(scale)
    return RecordedEpisode(name, np.stack(frames), np.stack(states), np.stack(prev),
                           np.asarray(ds["stage"], dtype=np.int64)), np.stack(actions)


def _render(size, pos, phi, grip, stage, base, rng) -> np.ndarray:
    img = np.full((size, size, 3), base, np.uint8)
    img[: size // 8, :, 0] = 60 + 60 * stage                     # a stage band
    cx = int(size / 2 + pos[0] * size * 1.5)
    cy = int(size / 2 + pos[1] * size * 1.5)
    r = max(2, size // 10)
    x0, x1 = max(0, cx - r), min(size, cx + r)
    y0, y1 = max(0, cy - r), min(size, cy + r)
    img[y0:y1, x0:x1] = (220, 200 if grip > 0 else 40, int(127 + 120 * math.sin(phi)))
    noise = rng.integers(0, 6, img.shape, dtype=np.uint8)
    return img + noise


def write_episode_file(path: str, episodes: list[tuple[RecordedEpisode, np.ndarray]]) -> None:
    """Write ``(episode, actions)`` pairs as ``data/demo_<i>/obs/<key>`` + ``actions`` (robomimic layout)."""
    import h5py

    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i, (ep, actions) in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("obs/observation/image", data=ep.frames)
            g.create_dataset("obs/observation/state", data=ep.states)
            g.create_dataset("obs/observation/prev_action", data=ep.prev_actions)
            g.create_dataset("actions", data=actions)
            g.attrs["num_samples"] = len(ep)
            if ep.stage_steps is not None:
                g.attrs["stage_steps"] = np.asarray(ep.stage_steps, dtype=np.int64)
            g.attrs["complete"] = True
