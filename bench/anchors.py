"""Anchor quality of rule R5* on expert demonstrations, one JSON object on stdout.

    .venv/bin/python bench/anchors.py [--tasks PutBackBlock,...] [--seeds 5] [--tolerance 10]
    .venv/bin/python bench/anchors.py --demos demos.h5          # recorded demos (``dynamem collect``) instead

Runs each task's scripted expert (no cameras: the detector reads proprio and the previously executed action only)
and compares the detector with the stage boundaries the task's stage predicates give (the step at which each stage
completed, ``EpisodeScore.completion_steps``). Per task and overall:

- ``boundary_hit_rate``: fraction of stage boundaries with a memory write within +-``tolerance`` frames
  (thesis, RoboMemArena keyframes: 97% within +-10);
- ``boundary_hit_rate_events``: the same for detector event frames (a write trails its event by 5-8 frames);
- ``gripper_only_hit_rate``: boundaries hit by gripper-flip events alone (thesis: a pure gripper rule misses
  37.8%), to show what the motion and wrist channels add;
- ``boundary_hit_rate_excl_final``: without each episode's last boundary (a demo ends the moment its last stage
  completes, often mid-motion, before the event that would mark it);
- ``anchors_per_stage``: memory writes per stage (thesis: ~6 per subtask).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def _near(points: np.ndarray, targets: np.ndarray, tol: int) -> np.ndarray:
    if targets.size == 0:
        return np.zeros(0, dtype=bool)
    if points.size == 0:
        return np.zeros(targets.size, dtype=bool)
    return np.min(np.abs(targets[:, None] - points[None, :]), axis=1) <= tol


def score_episode(states, gripper, boundaries, tol, config=None) -> dict:
    """Writes include those still pending when the recording stops: a demo ends the moment its last stage
    completes, so the anchor for the final boundary (event + 5, on the grid) would land just past the end."""
    from dynamem.memory.anchors import AnchorDetector

    det = AnchorDetector(config)
    s, g = np.asarray(states).tolist(), np.asarray(gripper).tolist()
    writes = [t for t, (r, gc) in enumerate(zip(s, g)) if det.step(r[0], r[1], r[2], r[3], r[4], r[5], gc)]
    writes = np.asarray(writes + list(det.pending_writes), dtype=np.int64)
    ev = np.asarray(det.events, dtype=np.int64).reshape(-1, 2)
    b = np.asarray(boundaries, dtype=np.int64)
    return {"boundaries": int(b.size), "writes": int(writes.size),
            "hit": int(_near(writes, b, tol).sum()), "hit_events": int(_near(ev[:, 0], b, tol).sum()),
            "hit_gripper": int(_near(ev[ev[:, 1] == 0, 0], b, tol).sum()),
            "hit_excl_final": int(_near(writes, b[:-1], tol).sum()), "boundaries_excl_final": max(0, int(b.size) - 1)}


def _summ(rows: list[dict]) -> dict:
    nb = sum(r["boundaries"] for r in rows)
    if not rows or nb == 0:
        return {"episodes": len(rows), "boundaries": nb}
    return {"episodes": len(rows), "boundaries": nb,
            "boundary_hit_rate": round(sum(r["hit"] for r in rows) / nb, 4),
            "boundary_hit_rate_events": round(sum(r["hit_events"] for r in rows) / nb, 4),
            "gripper_only_hit_rate": round(sum(r["hit_gripper"] for r in rows) / nb, 4),
            "boundary_hit_rate_excl_final": round(sum(r["hit_excl_final"] for r in rows)
                                                  / max(1, sum(r["boundaries_excl_final"] for r in rows)), 4),
            "anchors_per_stage": round(sum(r["writes"] for r in rows) / nb, 2),
            "steps_per_episode": round(float(np.mean([r.get("steps", 0) for r in rows])), 1)}


def from_demos(path: str, tol: int, config=None) -> dict:
    from dynamem.memory.cache import read_episodes

    rows = []
    for ep in read_episodes(path):
        if ep.stage_steps is None:
            continue
        r = score_episode(ep.states, ep.gripper, ep.stage_steps, tol, config)
        r["steps"] = len(ep)
        rows.append(r)
    return {"source": path, **_summ(rows)}


def from_experts(tasks: list[str], seeds: int, tol: int, config=None) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from dynamem.sim_eval.collect import run_expert_episode
    from dynamem.sim_eval.tasks import make_task, task_names

    names = tasks or task_names()
    per_task, all_rows = {}, []
    for name in names:
        env = make_task(name, cameras=())
        rows, failed = [], 0
        t0 = time.perf_counter()
        for seed in range(seeds):
            ep = run_expert_episode(env, env.make_expert(memoryless=False), seed=seed, record=True)
            if not ep.score.success:
                failed += 1
                continue
            states = np.stack(ep.obs["observation/state"]).astype(np.float32)
            prev = np.stack(ep.obs["observation/prev_action"]).astype(np.float32)
            r = score_episode(states, prev[:, -1], np.asarray(ep.score.completion_steps), tol, config)
            r["steps"] = ep.steps
            rows.append(r)
        env.close()
        per_task[name] = {**_summ(rows), "expert_failures": failed,
                          "seconds": round(time.perf_counter() - t0, 1)}
        all_rows += rows
    return {"tasks": per_task, "overall": _summ(all_rows)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="R5* anchors vs stage boundaries of expert demos")
    ap.add_argument("--tasks", default="", help="comma-separated task names (default: every registered task)")
    ap.add_argument("--seeds", type=int, default=5, help="expert episodes per task (seeds 0..N-1)")
    ap.add_argument("--tolerance", type=int, default=10, help="frames either side of a boundary")
    ap.add_argument("--demos", default="", help="score a recorded demo file instead of running experts")
    ap.add_argument("--anchors", default="", help='AnchorConfig overrides as JSON, e.g. \'{"motion_threshold": 0.004}\'')
    args = ap.parse_args(argv)
    from dynamem.memory.anchors import AnchorConfig

    cfg = AnchorConfig(**json.loads(args.anchors)) if args.anchors else AnchorConfig()
    out = {"tolerance": args.tolerance, "anchor_config": cfg.to_dict()}
    if args.demos:
        out.update(from_demos(args.demos, args.tolerance, cfg))
    else:
        out.update(from_experts([t for t in args.tasks.split(",") if t], args.seeds, args.tolerance, cfg))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
