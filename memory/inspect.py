"""``dynamem memory inspect CACHE.h5 --episode i -o out.png``: the anchor timeline over the proprio signals, and
the frames stored at each write."""

from __future__ import annotations

import numpy as np

from .anchors import CHANNELS
from .cache import EpisodeCache

__all__ = ["plot_episode"]

_COLORS = {"gripper": "tab:red", "motion": "tab:blue", "wrist": "tab:green"}


def _rot_speed(aa: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(aa, axis=1)
    safe = np.where(th > 1e-12, th, 1.0)
    q = np.concatenate([np.cos(th / 2)[:, None], (np.sin(th / 2) / safe)[:, None] * aa], axis=1)
    d = np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1)
    return np.concatenate([[0.0], 2 * np.arccos(d)])


def plot_episode(cache: EpisodeCache, out: str, max_frames: int = 12, title: str = "") -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ImportError("inspect needs matplotlib: pip install 'dynamem[sim]'") from exc
    p = cache.proprio
    T = len(p)
    t = np.arange(T)
    speed = np.concatenate([[0.0], np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1)])
    rot = _rot_speed(p[:, 3:6].astype(np.float64))
    n_img = min(max_frames, len(cache.write_steps))
    fig = plt.figure(figsize=(13, 8.5 if n_img else 6.5))
    gs = fig.add_gridspec(4 + (1 if n_img else 0), 1, height_ratios=[1, 1, 1, 0.5] + ([1.4] if n_img else []))
    axes = [fig.add_subplot(gs[i]) for i in range(4)]
    axes[0].plot(t, p[:, 0], label="x")
    axes[0].plot(t, p[:, 1], label="y")
    axes[0].plot(t, p[:, 2], label="z")
    axes[0].set_ylabel("eef pos (m)")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[1].plot(t, speed * 1e3, color=_COLORS["motion"], label="|dp| (mm/step)")
    ax1b = axes[1].twinx()
    ax1b.plot(t, rot, color=_COLORS["wrist"], label="rotation (rad/step)")
    axes[1].set_ylabel("mm/step")
    ax1b.set_ylabel("rad/step")
    axes[2].plot(t, cache.gripper, color=_COLORS["gripper"], label="gripper command")
    if p.shape[1] >= 8:
        axes[2].plot(t, (p[:, 6] - p[:, 7]) * 10, color="gray", label="gripper opening x10")
    axes[2].set_ylabel("gripper")
    axes[2].legend(loc="upper right", fontsize=7)
    for e, ch in cache.events:
        for a in axes[:3]:
            a.axvline(e, color=_COLORS[CHANNELS[ch]], alpha=0.35, lw=1)
    ax = axes[3]
    for e, ch in cache.events:
        ax.plot([e], [2 - ch], "v", color=_COLORS[CHANNELS[ch]])
    for w in cache.write_steps:
        ax.axvline(w, color="k", lw=1.5)
    if cache.stage_steps is not None:
        for s in np.asarray(cache.stage_steps).ravel():
            if s >= 0:
                for a in axes:
                    a.axvline(s, color="orange", ls="--", lw=1)
    ax.set_yticks([0, 1, 2], ["wrist", "motion", "gripper"])
    ax.set_ylim(-0.5, 2.5)
    ax.set_xlabel("step  (triangles: events; black: memory writes; dashed orange: stage boundaries)")
    for a in axes:
        a.set_xlim(0, max(1, T - 1))
    if n_img:
        sub = gs[4].subgridspec(1, n_img)
        idx = np.linspace(0, len(cache.write_steps) - 1, n_img).round().astype(int)
        for j, i in enumerate(idx):
            a = fig.add_subplot(sub[j])
            a.imshow(cache.stored_frames[i])
            a.set_title(f"t={int(cache.write_steps[i])}", fontsize=7)
            a.axis("off")
    fig.suptitle(title or f"{cache.name}: {len(cache.write_steps)} writes, {len(cache.events)} events, {T} steps")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
