"""How well a memvla checkpoint's memory heads (``--inject decision`` / ``belief``) read the hidden variable and the
stages done, on recorded episodes (held-out ones are the test):

    python scripts/memvla_heads.py CHECKPOINT --demos D.h5 --cache C.h5 [--demos ... --cache ...] [--every 2]

Per demo file: accuracy of the task head (the episode's variant: instruction, stage names and the task's
``hidden_variant``) and of the stage head, over every ``--every``-th step and over the ``memory_critical`` steps
(where the memoryless expert would act differently), and the fraction of episodes whose head decision is right on
every critical step. One JSON object on stdout. Only rows with a valid memory slot count (as served)."""
import argparse
import json
import time

import numpy as np
import torch
from dynamem.memvla.checkpoint import load_checkpoint
from dynamem.memvla.train import collate, load_training_data, sample_inputs

ap = argparse.ArgumentParser()
ap.add_argument("checkpoint")
ap.add_argument("--demos", action="append", required=True)
ap.add_argument("--cache", action="append", required=True)
ap.add_argument("--every", type=int, default=2)
args = ap.parse_args()
torch.set_num_threads(1)
net = load_checkpoint(args.checkpoint).eval()
if net.cfg.inject not in ("decision", "belief") or not net.cfg.task_variants:
    raise SystemExit(f"{args.checkpoint}: no memory heads with a variant list (inject={net.cfg.inject!r})")
variant_id = {v: i for i, v in enumerate(net.cfg.task_variants)}
vocab = {p: i for i, p in enumerate(net.cfg.prompts)}
t0 = time.time()
res = {}
for dpath, cpath in zip(args.demos, args.cache):
    data = load_training_data([dpath], [cpath], "memory_critical", 3.0, bool(net.cfg.scene_keys))
    tot = {"task": [], "stage": [], "crit_task": [], "crit_stage": []}
    ep_ok, unknown = [], 0
    for e in data.episodes:
        if e.variant not in variant_id:
            unknown += 1
            continue
        e.pooled = net.pool_entries(torch.from_numpy(np.asarray(e.reads.pool, np.float32)))
        ts = np.arange(0, len(e.actions), args.every)
        crit = np.flatnonzero(e.weight > 1)
        ts = np.union1d(ts, crit)
        kw = collate([sample_inputs(e, int(t), False) for t in ts], vocab)
        with torch.no_grad():
            tl, sl, valid = net.decision(kw["prompt"], None, kw["mask"], kw["times"], kw["pooled"])
        v = valid.numpy()
        t_ok = tl.argmax(-1).numpy() == variant_id[e.variant]
        s_ok = sl.argmax(-1).numpy() == np.minimum(e.stage_before[ts], net.cfg.stage_classes - 1)
        c = np.isin(ts, crit) & v
        tot["task"].append(t_ok[v]); tot["stage"].append(s_ok[v])
        tot["crit_task"].append(t_ok[c]); tot["crit_stage"].append(s_ok[c])
        if c.any():
            ep_ok.append(bool(t_ok[c].all() and s_ok[c].all()))
    res[dpath] = {k: round(float(np.concatenate(x).mean()), 4) if sum(map(len, x)) else None for k, x in tot.items()}
    res[dpath] |= {"episodes": len(data.episodes), "unknown_variant": unknown,
                   "episodes_right_on_every_critical_step": f"{sum(ep_ok)}/{len(ep_ok)}"}
print(json.dumps(res, indent=1))
print(f"{time.time() - t0:.0f}s")
