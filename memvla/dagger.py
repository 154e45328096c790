"""DAgger for memvla: roll a trained checkpoint out, label every state it visits with the scripted expert.

    python -m dynamem.memvla.dagger --checkpoint runs/mem/model.safetensors --task PressButtonN \\
        --episodes 15 --seed-start 2000 --beta 0.5 -o dagger/PressButtonN.h5

Why: behaviour cloning from expert demos alone leaves the policy off the states it reaches itself (a first action a
little off, and every later state is one no demo showed): measured here, a memvla trained on 40 demos per task
failed PressButtonN even on its own training seeds. The scripted expert acts from the observation dict alone, so it
can label any state, including the policy's (DAgger, Ross et al. 2011).

Each episode: the DynaMem middleware and the policy run in process (the same ``MemVLAPolicy`` the server hosts;
every control step reaches the memory, a chunk is re-planned every ``replan`` steps as in ``dynamem eval``); at each
step the executed action is the expert's with probability ``beta`` and the policy's otherwise, and the recorded
action (the training label) is always the expert's. The file has the ``dynamem collect`` layout, so
``dynamem memory cache`` and ``dynamem train --demos`` take it as is; failed episodes are kept (their states are
the point), ``success`` says which they were.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from dynamem.atomic import atomic_path

__all__ = ["dagger_episode", "run_dagger"]


def dagger_episode(env, expert, policy, seed: int, beta: float, rng: np.random.Generator, replan: int = 5,
                   max_steps: int = 0):
    """-> ``sim_eval.collect.ExpertEpisode`` with the policy-visited states and the expert's labels."""
    from dynamem.protocol import EpisodeContext
    from dynamem.sim_eval.collect import ExpertEpisode

    obs, info = env.reset(seed=seed)
    expert.reset()
    ctx = EpisodeContext(f"dagger-{seed}")
    policy.setup_episode(ctx)
    ep = ExpertEpisode(seed=int(seed), score=env.score(), steps=0, instruction=info["instruction"],
                       stage_names=tuple(info["stage_names"]))
    chunk, k = None, replan
    try:
        for t in range(min(max_steps, env.horizon) if max_steps else env.horizon):
            ep.add_obs(obs, env.sim_state())
            label = np.clip(np.asarray(expert.act(obs), np.float32), -1, 1)
            ctx.step = t
            out = policy.act(obs, ctx).actions       # every step reaches the memory
            if k >= replan:
                chunk, k = out, 0
            a = label if rng.random() < beta else np.clip(chunk[k], -1, 1)
            k += 1
            obs, reward, terminated, truncated, info = env.step(a)
            ep.steps += 1
            ep.add_step(label, reward, info)
            if terminated or truncated:
                break
    finally:
        policy.release(ctx)
    ep.score = env.score()
    return ep


def run_dagger(checkpoint: str, task: str, episodes: int, out: str, seed_start: int = 2000, beta: float = 0.5,
               image_size: int = 128, replan: int = 5, seed: int = 0, log=print, max_steps: int = 0,
               task_kwargs: dict | None = None) -> dict:
    import h5py
    import torch
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.server.adapters.memvla import MemVLAPolicy
    from dynamem.sim_eval.collect import _write_demo, expert_info
    from dynamem.sim_eval.tasks import get_task_class, make_task

    torch.set_num_threads(1)
    task_kwargs = dict(task_kwargs or {})      # the task's options (e.g. BinFill's spares), as `dynamem collect`'s
    env = make_task(task, image_size=image_size, cameras=("agentview",), privileged=True, **task_kwargs)
    policy = DynaMem(MemVLAPolicy(checkpoint), MemoryConfig())
    expert = get_task_class(task).make_expert()
    rng = np.random.default_rng(seed)
    out_p = Path(out)
    t0 = time.perf_counter()
    wins = steps = 0
    with atomic_path(out_p) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": task, "type": "dynamem-sim",
                                             "env_kwargs": {"image_size": image_size, "cameras": ["agentview"],
                                                            **task_kwargs}})
        data.attrs["task"] = task
        data.attrs["dagger"] = json.dumps({"checkpoint": str(checkpoint), "beta": beta, "replan": replan})
        data.attrs["expert"] = json.dumps(expert_info(task))      # the labeller
        for i in range(episodes):
            ep = dagger_episode(env, expert, policy, seed_start + i, beta, rng, replan, max_steps)
            g = data.create_group(f"demo_{i}")
            _write_demo(g, ep)
            g.attrs["complete"] = True
            wins += int(ep.score.success)
            steps += ep.steps
            log(f"{task} seed {seed_start + i}: {ep.steps} steps, success {bool(ep.score.success)}")
        data.attrs["total"] = steps
    env.close()
    return {"out": str(out_p), "task": task, "episodes": episodes, "steps": steps, "successes": wins,
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dynamem.memvla.dagger", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=15)
    p.add_argument("--seed-start", type=int, default=2000)
    p.add_argument("--beta", type=float, default=0.5, help="P(the executed action is the expert's) per step")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--replan", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="seed of the per-step expert/policy coin")
    p.add_argument("--max-steps", type=int, default=0, help="stop every episode after N steps (0: the task's horizon)")
    p.add_argument("--task-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="a task option (JSON value), as `dynamem collect --task-arg` (e.g. spares=2 for BinFill)")
    p.add_argument("-o", "--out", required=True)
    a = p.parse_args(argv)
    from dynamem.sim_eval.cli import parse_task_kwargs

    try:
        print(json.dumps(run_dagger(a.checkpoint, a.task, a.episodes, a.out, a.seed_start, a.beta, a.image_size,
                                    a.replan, a.seed, log=lambda msg: print(msg, flush=True),
                                    max_steps=a.max_steps, task_kwargs=dict(parse_task_kwargs(a.task_arg)))))
    except (ValueError, FileNotFoundError) as exc:
        print(f"dagger: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
