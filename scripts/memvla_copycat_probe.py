"""Is a memvla checkpoint a copycat of its previous action? Roll it out alone (the DynaMem middleware and the policy
in process, a chunk re-planned every 5 steps, as `dynamem eval` serves it) and, every PERIOD steps, ask it again
with ``observation/prev_action`` negated:

    python scripts/memvla_copycat_probe.py CHECKPOINT TASK[,TASK...] SEED[-SEED] [PERIOD]

Per task it prints:
- ``copy gain``: over the translation components whose previous action is above 0.2 in size, the mean of
  (a(prev) - a(-prev)) / (2 prev) for the chunk's first action; 1 = the action moves with the previous action
  as far as it moves, 0 = the previous action is ignored;
- ``L1 to the expert``: the mean |a - expert| of the chunk's first action against the scripted expert's label for
  the same state (a shadow expert fed the same observations), and the same for the previous action itself
  (``prev to the expert``): a policy that copies is as far from the expert as its previous action is;
- successes over the rollouts.

A checkpoint trained without ``observation/prev_action`` (``dynamem train --no-prev-action``) has a copy gain of
0 by construction; the script says so and prints the rest. docs/memvla.md gives its output for the committed
arms."""
from __future__ import annotations

import sys

import numpy as np
import torch


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__)
        return 2
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.memvla.dagger import dagger_episode
    from dynamem.server.adapters.memvla import MemVLAPolicy
    from dynamem.sim_eval.tasks import get_task_class, make_task

    torch.set_num_threads(1)
    ckpt, tasks = argv[0], argv[1].split(",")
    lo, _, hi = argv[2].partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    period = int(argv[3]) if len(argv) > 3 else 5
    pol = MemVLAPolicy(ckpt)
    reads_prev = bool(pol.net.cfg.prev_action)
    seen: dict = {}
    inner = pol.act_batch

    def capture(obs, ctxs):
        seen["obs"] = obs[0]
        return inner(obs, ctxs)

    pol.act_batch = capture   # the observation as the middleware hands it to the policy (bank attached)
    gains: list[float] = []
    l1_pol: list[float] = []
    l1_prev: list[float] = []

    class Expert:
        """The task's expert, keeping its last label (dagger_episode asks it before the policy at each step)."""

        def __init__(self, task):
            self.inner = get_task_class(task).make_expert()

        def reset(self):
            self.inner.reset()

        def act(self, obs):
            seen["label"] = np.clip(np.asarray(self.inner.act(obs), np.float32), -1, 1)
            return seen["label"]

    class Probed:
        """The middleware-wrapped policy; every ``period`` steps it asks again with the previous action negated."""

        def __init__(self, policy):
            self.policy = policy

        def setup_episode(self, ctx):
            self.policy.setup_episode(ctx)

        def release(self, ctx):
            self.policy.release(ctx)

        def act(self, obs, ctx):
            out = self.policy.act(obs, ctx)
            if ctx.step % period == 0:
                o, label = seen["obs"], seen["label"]
                prev = np.asarray(o.get("observation/prev_action", np.zeros(7)), np.float32)
                a = out.actions[0]
                l1_pol.append(float(np.abs(np.clip(a, -1, 1) - label)[:3].mean()))
                l1_prev.append(float(np.abs(prev - label)[:3].mean()))
                if reads_prev:
                    a_neg = inner([{**o, "observation/prev_action": -prev}], [None])[0].actions[0]
                    gains.extend(float((a[d] - a_neg[d]) / (2 * prev[d])) for d in range(3) if abs(prev[d]) > 0.2)
            return out

    policy = Probed(DynaMem(pol, MemoryConfig()))
    rng = np.random.default_rng(0)
    for task in tasks:
        env = make_task(task, image_size=128, cameras=("agentview",), privileged=True)
        gains.clear(), l1_pol.clear(), l1_prev.clear()
        # beta 0: every executed action is the policy's (the rollout loop of DAgger and of `dynamem eval`)
        wins = sum(int(dagger_episode(env, Expert(task), policy, seed, 0.0, rng, replan=5).score.success)
                   for seed in seeds)
        env.close()
        gain = f"{np.mean(gains):.2f} over {len(gains)} components" if reads_prev else "0 (no prev_action input)"
        print(f"{task}: copy gain {gain}; L1 to the expert {np.mean(l1_pol):.3f}, prev to the expert "
              f"{np.mean(l1_prev):.3f} ({len(l1_pol)} probes); successes {wins}/{len(seeds)}", flush=True)
    return 0

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
