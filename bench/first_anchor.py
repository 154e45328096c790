"""When does R5* first write, and is the initial scene still there? One JSON object per episode on stdout.

    .venv/bin/python bench/first_anchor.py [--task PutBackBlock] [--seeds 0-4] [--object block_pos]

Runs the task's scripted expert (64 px agent view) and reports, per seed: the first anchor step, the anchors per
episode, the step at which the tracked object (a ``privileged_obs`` key) first moved more than 5 mm from its start,
and how many anchors were written before that. If several anchors precede the first move, the scene a policy must
remember (PutBackBlock: the block on its starting mat) is already in an anchors-only bank, and an initial-state
write at step 0 adds little to it (docs/memory.md, "Initial state").
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PutBackBlock")
    ap.add_argument("--seeds", default="0-4", help="a range a-b (inclusive)")
    ap.add_argument("--object", default="block_pos", help="privileged_obs key of the object to track")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from dynamem.memory.anchors import anchors_for_episode
    from dynamem.sim_eval.tasks import make_task

    lo, hi = (int(x) for x in args.seeds.split("-"))
    env = make_task(args.task, image_size=64, cameras=("agentview",))
    try:
        for seed in range(lo, hi + 1):
            obs, _ = env.reset(seed=seed)
            expert = env.make_expert(memoryless=False)
            expert.reset()
            states, grip, pos = [], [], []
            prev = np.zeros(7, np.float32)
            for _ in range(env.horizon):                     # bounded by the task's horizon
                states.append(np.asarray(obs["observation/state"], np.float32))
                grip.append(float(prev[-1]))                 # the previously executed gripper command
                pos.append(np.asarray(env.task.privileged_obs()[args.object], np.float64))
                prev = np.clip(np.asarray(expert.act(obs), np.float32), -1, 1)
                obs, _, term, trunc, _ = env.step(prev)
                if term or trunc:
                    break
            anchor, _ = anchors_for_episode(np.stack(states), np.asarray(grip))
            p = np.stack(pos)
            moved = np.flatnonzero(np.linalg.norm(p - p[0], axis=1) > 0.005)
            first = np.flatnonzero(anchor)
            print(json.dumps({"task": args.task, "seed": seed, "steps": len(states),
                              "first_anchor": int(first[0]) if first.size else None, "anchors": int(anchor.sum()),
                              "object_first_moved": int(moved[0]) if moved.size else None,
                              "anchors_before_move": int(anchor[: moved[0]].sum()) if moved.size else None,
                              "success": bool(env.score().success)}), flush=True)
    finally:
        env.close()


if __name__ == "__main__":
    main()
