"""``dynamem memory inspect CACHE.h5 --episode i -o out.png``: the anchor timeline over the proprio signals, and
the frames stored at each write."""

from __future__ import annotations

import numpy as np

from .anchors import CHANNELS
from .cache import EpisodeCache

__all__ = ["draw_frame_strip", "draw_writes", "plot_anchor_strip", "plot_episode"]

_COLORS = {"gripper": "tab:red", "motion": "tab:blue", "wrist": "tab:green"}


def _rot_speed(aa: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(aa, axis=1)
    safe = np.where(th > 1e-12, th, 1.0)
    q = np.concatenate([np.cos(th / 2)[:, None], (np.sin(th / 2) / safe)[:, None] * aa], axis=1)
    d = np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1)
    return np.concatenate([[0.0], 2 * np.arccos(d)])


def draw_writes(ax, write_steps, num_steps: int, stage_steps=None, events=(), fail_step: int | None = None,
                label: bool = True) -> None:
    """The anchor lane: a black line at each memory write, triangles at the detector's events (per channel),
    dashed orange stage boundaries, a red line at a fail step. ``memory inspect`` and report.html draw it."""
    for e, ch in events:
        ax.plot([e], [2 - ch], "v", color=_COLORS[CHANNELS[ch]])
    for w in write_steps:
        ax.axvline(w, color="k", lw=1.5)
    if stage_steps is not None:
        for s in np.asarray(stage_steps).ravel():
            if s >= 0:
                ax.axvline(s, color="orange", ls="--", lw=1)
    if fail_step is not None and fail_step >= 0:
        ax.axvline(fail_step, color="tab:red", lw=2)
    ax.set_yticks([0, 1, 2], ["wrist", "motion", "gripper"] if len(events) else ["", "", ""])
    ax.set_ylim(-0.5, 2.5)
    ax.set_xlim(0, max(1, num_steps - 1))
    if label:
        ax.set_xlabel("step  (triangles: events; black: memory writes; dashed orange: stage boundaries)")


def draw_frame_strip(fig, spec, write_steps, stored_frames, max_frames: int = 12) -> int:
    """The frames stored at the memory writes, evenly sampled down to ``max_frames``, side by side in one image
    (one axes: cheap enough to draw per rollout) in the subplot spec ``spec``, each titled with its step.
    Returns how many were drawn."""
    n_img = min(max_frames, len(write_steps))
    if not n_img:
        return 0
    idx = np.linspace(0, len(write_steps) - 1, n_img).round().astype(int)
    frames = [np.asarray(stored_frames[i])[..., :3] for i in idx]
    h, w = frames[0].shape[:2]
    gap = max(2, w // 12)
    strip = np.full((h, n_img * (w + gap) - gap, 3), 255, np.uint8)
    ax = fig.add_subplot(spec)
    for j, (i, f) in enumerate(zip(idx, frames)):
        strip[:, j * (w + gap): j * (w + gap) + w] = f[:h, :w]
        ax.text(j * (w + gap) + w / 2, -1, f"t={int(write_steps[i])}", ha="center", va="bottom", fontsize=7)
    ax.imshow(strip)
    ax.axis("off")
    return n_img


def _plt():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ImportError("inspect needs matplotlib: pip install 'dynamem[sim]'") from exc
    return plt


def plot_anchor_strip(out, write_steps, stored_frames, num_steps: int, stage_steps=None,
                      fail_step: int | None = None, title: str = "", masked: bool = False,
                      max_frames: int = 8, dpi: int = 80) -> None:
    """What the memory held in one rollout: the anchor lane over ``num_steps`` and the frames stored at the
    writes. ``masked``: the policy saw an all-zero memory (the zeroed arm); the bank is drawn greyed and
    labelled so. Used by report.html."""
    plt = _plt()
    n_img = min(max_frames, len(write_steps))
    fig = plt.figure(figsize=(6.4, 2.3 if n_img else 0.9))
    # fixed margins rather than tight_layout: the report draws one per rollout, and this is a third faster
    gs = fig.add_gridspec(2 if n_img else 1, 1, height_ratios=[0.5, 1.5] if n_img else [1], left=0.02,
                          right=0.98, top=0.86 if n_img else 0.62, bottom=0.02 if n_img else 0.3, hspace=0.45)
    ax = fig.add_subplot(gs[0])
    draw_writes(ax, write_steps, num_steps, stage_steps, fail_step=fail_step, label=False)
    ax.set_yticks([])
    ax.tick_params(labelsize=7)
    if n_img:
        frames = np.asarray(stored_frames)
        if masked:
            frames = (0.35 * frames + 0.65 * 200).astype(np.uint8)
        draw_frame_strip(fig, gs[1], write_steps, frames, max_frames)
    head = title or f"{len(write_steps)} memory writes"
    fig.suptitle(head + ("  —  MASKED: the policy saw zeroed memory" if masked else ""), fontsize=8,
                 color="tab:red" if masked else "black")
    fig.savefig(out, dpi=dpi)
    plt.close(fig)


def plot_episode(cache: EpisodeCache, out: str, max_frames: int = 12, title: str = "") -> None:
    """``dynamem memory inspect``: the proprio signals, the anchor lane and the stored frames of one cached
    episode."""
    plt = _plt()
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
    if cache.stage_steps is not None:
        for s in np.asarray(cache.stage_steps).ravel():
            if s >= 0:
                for a in axes[:3]:
                    a.axvline(s, color="orange", ls="--", lw=1)
    draw_writes(axes[3], cache.write_steps, T, cache.stage_steps, events=cache.events)
    for a in axes:
        a.set_xlim(0, max(1, T - 1))
    if n_img:
        draw_frame_strip(fig, gs[4], cache.write_steps, cache.stored_frames, max_frames)
    fig.suptitle(title or f"{cache.name}: {len(cache.write_steps)} writes, {len(cache.events)} events, {T} steps")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
