"""Closed loop, in process: what a belief memvla checkpoint's stage head says at each control step against the stages
the task has really completed, on a few seeds of one task.

    python scripts/memvla_stage_probe.py CHECKPOINT --task PressButtonN --seeds 0 10 [--image-size 128] [--trace]

Each episode runs as ``dynamem eval`` runs it (the DynaMem middleware around the served ``MemVLAPolicy``, every control
step reaching the memory, a chunk re-planned every ``--replan`` steps), with the policy's own actions. At each step
with a valid memory slot the stage head's argmax (the belief the trunk acts on) is compared with the stages completed
before the step (the task's stage flags, the label the head is trained on). Prints one JSON line per episode:
success, steps, the fraction of steps where the head is right, behind (fewer stages than done) and ahead, and the
longest run of steps behind; ``--trace`` also prints ``step:done/belief`` for every second step (``*``: a task's
``privileged/button_q`` cap pressed, on PressButtonN; ``@x,y``: where the task has a ``privileged/button_pos``, the
gripper's offset from that button in cm, shown while the gripper is within 1 cm of the button's top).

Found with it (docs/memvla.md, "What limits it"): the PressButtonN + BinFill memory arm's stage head falls one count
behind for about 8 steps after each release, until the next bank write, and the policy goes back for one press too
many."""
import argparse
import json

import numpy as np
import torch
from dynamem.memory.config import MemoryConfig
from dynamem.memory.middleware import DynaMem
from dynamem.memvla.model import prepare_batch
from dynamem.protocol import EpisodeContext
from dynamem.server.adapters.memvla import MemVLAPolicy
from dynamem.sim_eval.tasks import make_task


class ProbedPolicy(MemVLAPolicy):
    """The served policy, which also keeps the stage head's decision on the observation it was asked to act on."""

    beliefs: list

    def _act_net(self, net, obs):
        out = super()._act_net(net, obs)
        b = prepare_batch(obs, net.cfg, use_memory=True)
        with torch.inference_mode():
            _, sl, valid = net.decision(b.prompt, b.latents, b.mask, b.times, None, b.scene, b.state, b.prev_action)
        self.beliefs.append(int(sl.argmax(-1)[0]) if bool(valid[0]) else None)
        return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--task", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", required=True)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--replan", type=int, default=5)
    ap.add_argument("--trace", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    inner = ProbedPolicy(a.checkpoint)
    if inner.net.cfg.inject != "belief":
        raise SystemExit(f"{a.checkpoint}: inject={inner.net.cfg.inject!r}; the probe reads a belief model's stage head")
    policy = DynaMem(inner, MemoryConfig())
    env = make_task(a.task, image_size=a.image_size, cameras=("agentview",), privileged=True)
    for seed in a.seeds:
        obs, info = env.reset(seed=seed)
        ctx = EpisodeContext(f"probe-{seed}")
        policy.setup_episode(ctx)
        inner.beliefs = []
        chunk, k, rows, trace = None, a.replan, [], []
        try:
            for t in range(env.horizon):
                ctx.step = t
                out = policy.act(obs, ctx).actions
                if k >= a.replan:
                    chunk, k = out, 0
                done = int(info.get("stage", 0))          # stages completed before this step (reset: none)
                belief = inner.beliefs[-1]
                if belief is not None:
                    rows.append((done, belief))
                if a.trace and t % 2 == 0:
                    pressed = "*" if float(np.asarray(obs.get("privileged/button_q", [0.0]))[0]) < -0.003 else ""
                    where = ""
                    if "privileged/button_pos" in obs:
                        off = np.asarray(obs["observation/state"][:3]) - np.asarray(obs["privileged/button_pos"])
                        if off[2] < 0.01:          # low enough to press: where it pushes
                            where = f"@{100 * off[0]:.1f},{100 * off[1]:.1f}"
                    trace.append(f"{t}:{done}/{belief}{pressed}{where}")
                obs, _, term, trunc, info = env.step(np.clip(chunk[k], -1, 1))
                k += 1
                if term or trunc:
                    break
        finally:
            policy.release(ctx)
        d = np.array(rows, dtype=np.int64).reshape(-1, 2)
        behind = d[:, 1] < d[:, 0]
        run = best = 0
        for x in behind:
            run = run + 1 if x else 0
            best = max(best, run)
        print(json.dumps({"task": a.task, "seed": seed, "success": bool(info.get("success")), "steps": t + 1,
                          "rows": len(d), "right": round(float((d[:, 1] == d[:, 0]).mean()), 3) if len(d) else None,
                          "behind": round(float(behind.mean()), 3) if len(d) else None,
                          "ahead": round(float((d[:, 1] > d[:, 0]).mean()), 3) if len(d) else None,
                          "longest_behind": best}))
        if a.trace:
            print(" ".join(trace))
    env.close()


if __name__ == "__main__":
    main()
