"""How well a memvla checkpoint's memory heads (``--inject decision`` / ``belief``) read the hidden variable and the
stages done, on recorded episodes (held-out ones are the test):

    python scripts/memvla_heads.py CHECKPOINT --demos D.h5 --cache C.h5 [--demos ... --cache ...] [--every 2]

Per demo file and task: :func:`dynamem.memvla.heads.head_scores`, the accuracy of the variant head (the episode's
instruction, stage names and the task's ``hidden_variant``) and of the stage head, over every ``--every``-th step
and over the ``memory_critical`` steps (where the memoryless expert would act differently), and the episodes whose
heads are right on every critical step. One JSON object on stdout."""
import argparse
import json
import time

import torch
from dynamem.memvla.checkpoint import load_checkpoint
from dynamem.memvla.heads import head_scores
from dynamem.memvla.train import load_training_data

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
t0 = time.time()
res = {}
for dpath, cpath in zip(args.demos, args.cache):
    data = load_training_data([dpath], [cpath], "memory_critical", 3.0, bool(net.cfg.scene_keys),
                              layout=net.cfg.scene_keys or None)
    res[dpath] = head_scores(net, data.episodes, variant_id, args.every)
print(json.dumps(res, indent=1))
print(f"{time.time() - t0:.0f}s")
