"""Roll a memvla checkpoint out in process and log what its grasp does, step by step.

    MUJOCO_GL=egl .venv/bin/python scripts/probe_grasp.py CHECKPOINT [--task PickPlace] [--seeds 33] [--out DIR]
                                                          [--max-steps N]

For each seed it runs the checkpoint under DynaMem (the server's middleware, in process; chunks replayed with
replan 5 as ``ActionChunkBroker`` does) and writes ``DIR/seedN.jsonl``: per step the end-effector position, the
gripper's yaw and joint 7 (the Panda's limit is +-2.8973 rad), the block's position and yaw, the executed action
and the scripted expert's label for the same observation. It prints one JSON line per seed: success, steps, the
closest the gripper came to the block in x-y while at grasp height (within 2 cm above its centre), whether the gripper ever closed, and the largest |joint 7|.
docs/memvla.md, "PickPlace's grasp failures were the expert's wrist", quotes it on seed 33 (the flow study's
regression checkpoint, old-expert demos): the wrist pinned at the limit, 2-3 cm short in y, never closing.
Tasks with a block (PickPlace, PutBackBlock) only.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

Q7_LIMIT = 2.8973
GRASP_HEIGHT = 0.02     # m: the gripper within this height above the block's centre counts as at grasp height


def gripper_yaw(expert, obs) -> float:
    """The yaw (rad) of the gripper about the world z axis, measured from the top-down grasp orientation."""
    from dynamem.sim_eval.experts import DOWN_ROTATION

    _, rot, _ = expert.eef(obs)
    rz = rot @ DOWN_ROTATION.T
    return float(np.arctan2(rz[1, 0], rz[0, 0]))


def probe(checkpoint: str, task: str, seed: int, out: Path, replan: int = 5, max_steps: int = 0) -> dict:
    """One seed's rollout (``max_steps`` > 0 stops it early; 0 runs to the task's horizon) -> its summary."""
    import torch
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.protocol import EpisodeContext
    from dynamem.server.adapters.memvla import MemVLAPolicy
    from dynamem.sim_eval.tasks import get_task_class, make_task

    torch.set_num_threads(1)
    env = make_task(task, image_size=128, cameras=("agentview",), privileged=True)
    policy = DynaMem(MemVLAPolicy(checkpoint), MemoryConfig())
    expert = get_task_class(task).make_expert()
    obs, _ = env.reset(seed=seed)
    if "privileged/block_pos" not in obs:
        env.close()
        raise SystemExit(f"{task} has no block to probe (privileged/block_pos): PickPlace or PutBackBlock")
    expert.reset()
    ctx = EpisodeContext(f"probe-{seed}")
    policy.setup_episode(ctx)
    chunk, k = None, replan
    closest, closed, q7_max = np.inf, False, 0.0
    rows = []
    try:
        for t in range(min(env.horizon, max_steps) if max_steps > 0 else env.horizon):
            label = np.clip(np.asarray(expert.act(obs), np.float32), -1, 1)
            ctx.step = t
            served = policy.act(obs, ctx).actions     # every step reaches DynaMem, as the client streams it
            if k >= replan:
                chunk, k = served, 0
            action = np.clip(np.asarray(chunk[k], np.float32), -1, 1)
            k += 1
            eef = np.asarray(obs["observation/state"][:3], float)
            block = np.asarray(obs["privileged/block_pos"], float)
            q7 = float(obs["observation/joint_pos"][6])
            if eef[2] - block[2] < GRASP_HEIGHT:
                closest = min(closest, float(np.linalg.norm(eef[:2] - block[:2])))
            closed = closed or bool(action[6] > 0)
            q7_max = max(q7_max, abs(q7))
            rows.append({"t": t, "eef": np.round(eef, 4).tolist(), "gripper_yaw_deg": round(np.degrees(
                gripper_yaw(expert, obs)), 1), "q7": round(q7, 3), "block": np.round(block, 4).tolist(),
                "block_yaw_deg": round(np.degrees(float(obs["privileged/block_yaw"][0])), 1),
                "action": np.round(action, 3).tolist(), "expert": np.round(label, 3).tolist()})
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        success = bool(env.score().success)
    finally:
        policy.release(ctx)
        env.close()
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"seed{seed}.jsonl"
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)
    return {"seed": seed, "success": success, "steps": len(rows),
            "closest_xy_at_grasp_height_m": None if closest == np.inf else round(closest, 4),
            "gripper_closed": closed, "max_abs_q7": round(q7_max, 3),
            "q7_at_limit": q7_max > Q7_LIMIT - 0.05, "log": str(path)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a memvla model.safetensors (dynamem train) or its dynamem export copy")
    ap.add_argument("--task", default="PickPlace")
    ap.add_argument("--seeds", default="33", help="comma-separated seeds (default 33)")
    ap.add_argument("--replan", type=int, default=5)
    ap.add_argument("--out", default="runs/probe", help="where seedN.jsonl goes (default runs/probe)")
    ap.add_argument("--max-steps", type=int, default=0, help="stop each rollout after N steps (0: the horizon)")
    a = ap.parse_args()
    if a.max_steps < 0:
        raise SystemExit(f"--max-steps must be >= 0, got {a.max_steps}")
    if not Path(a.checkpoint).is_file():
        raise SystemExit(f"{a.checkpoint}: no such checkpoint")
    for s in (int(x) for x in a.seeds.split(",")):
        print(json.dumps(probe(a.checkpoint, a.task, s, Path(a.out), a.replan, a.max_steps)), flush=True)


if __name__ == "__main__":
    main()
