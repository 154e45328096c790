"""The scripted expert with and without its HOME_YAW wrist offset: successes, steps and joint 7 at its limit.

    MUJOCO_GL=egl .venv/bin/python scripts/expert_wrist.py PickPlace [--seeds 50] [--memoryless]

For each variant (``yaw_offset`` 0, the experts before 45d11f2, and ``HOME_YAW``) it runs the task's expert on
seeds 0..N-1 without cameras and prints one JSON line: successes, mean and longest episode, and the seeds on
which joint 7 came within 0.05 rad of its limit (the Panda's is +-2.8973 rad). docs/memvla.md, "PickPlace's grasp
failures were the expert's wrist", quotes it.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

Q7_LIMIT = 2.8973


def run(task: str, seeds: int, memoryless: bool, offset: float) -> dict:
    from dynamem.sim_eval.tasks import get_task_class, make_task

    env = make_task(task, cameras=(), privileged=True)
    wins, steps, pinned = 0, [], []
    t0 = time.perf_counter()
    try:
        for s in range(seeds):
            ex = get_task_class(task).make_expert(memoryless=memoryless)
            ex.yaw_offset = offset
            obs, _ = env.reset(seed=s)
            ex.reset()
            q7 = abs(float(obs["observation/joint_pos"][6]))
            for t in range(env.horizon):
                obs, _, terminated, truncated, _ = env.step(ex.act(obs))
                q7 = max(q7, abs(float(obs["observation/joint_pos"][6])))
                if terminated or truncated:
                    break
            wins += int(env.score().success)
            steps.append(t + 1)
            if q7 > Q7_LIMIT - 0.05:
                pinned.append(s)
    finally:
        env.close()
    return {"task": task, "memoryless": memoryless, "yaw_offset": round(offset, 6), "successes": wins,
            "seeds": seeds, "mean_steps": round(float(np.mean(steps)), 1), "longest": int(max(steps)),
            "joint7_at_limit": pinned, "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    from dynamem.sim_eval.experts import HOME_YAW

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("task")
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--memoryless", action="store_true")
    a = ap.parse_args()
    for offset in (0.0, HOME_YAW):
        print(json.dumps(run(a.task, a.seeds, a.memoryless, offset)), flush=True)


if __name__ == "__main__":
    main()
