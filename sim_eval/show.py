"""``dynamem sim show TASK -o DIR``: one expert episode as an MP4 and a PNG contact sheet.

The MP4 shows the agent view and the wrist view side by side at 20 fps. The contact sheet has the first
frame, the frame at which each stage completed (titled with the stage name and step) and the last frame,
so a person can check a task and its stages at a glance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def show_task(task: str, out_dir: str | Path, seed: int = 0, image_size: int = 256,
              task_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    try:
        import imageio.v2 as imageio
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover
        raise ImportError("dynamem sim show needs imageio and matplotlib: pip install 'dynamem[sim]'") from exc
    from .collect import run_expert_episode
    from .tasks import make_task

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # for people, not policies: keep multisampling on (policies get the cheaper default)
    env = make_task(task, image_size=image_size, antialias=True, **(task_kwargs or {}))
    ep = run_expert_episode(env, env.make_expert(), seed=seed, record=True)
    env.close()
    agent = np.stack(ep.obs["observation/image"])
    wrist = np.stack(ep.obs["observation/wrist_image"])
    frames = np.concatenate([agent, wrist], axis=2)  # (T, H, 2W, 3)

    mp4 = out / f"{task}_seed{seed}.mp4"
    imageio.mimwrite(mp4, list(frames), fps=20, macro_block_size=16)

    # obs[t] is seen before action t; stage k completed after action completion_steps[k] -> frame t + 1
    picks: list[tuple[int, str]] = [(0, "start")]
    for name, t in zip(ep.stage_names, ep.score.completion_steps):
        picks.append((min(t + 1, len(frames) - 1), f"{name} (t={t})"))
    end_label = "success" if ep.score.success else ("FAIL" if ep.score.failed else "timeout")
    picks.append((len(frames) - 1, f"end: {end_label} (t={ep.steps})"))
    cols = min(len(picks), 4)
    rows = (len(picks) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.4 * rows + 0.6), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (t, label) in zip(axes.flat, picks):
        ax.imshow(frames[t])
        ax.set_title(label, fontsize=8)
    fig.suptitle(f"{task} seed {seed}: {ep.instruction}", fontsize=9)
    fig.tight_layout()
    png = out / f"{task}_seed{seed}.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return {"task": task, "seed": seed, "mp4": str(mp4), "png": str(png), "steps": ep.steps,
            "success": ep.score.success, "stage_steps": list(ep.score.completion_steps)}
