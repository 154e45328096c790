"""The memory heads alone (``--inject belief``): train them on a study's demos, score them on its DAgger episodes,
which they never saw (held out), per task. How well memory tells the hidden variable and the stages done, without
training a policy (a few minutes on one core):

    python scripts/memvla_heads_fit.py --study runs/study [--head-scene [--head-prev-action]] [--mem-pool 8]
        [--steps 1500]

Reads ``STUDY/demos/TASK.h5`` + ``STUDY/cache/dynamem/TASK.h5`` (training) and ``STUDY/dagger/dynamem/TASK.h5``
(or, in a study folder of before 2026-12-20, ``STUDY/dagger/TASK.h5``) + ``STUDY/cache/dynamem/dagger-TASK.h5``
(held out). Prints one JSON object: per split and task,
:func:`dynamem.memvla.heads.head_scores` (variant head ``v``, stage head ``s``, the same on the ``memory_critical``
steps ``cv``/``cs``, and ``ep``: episodes whose heads are right on every critical step).
docs/memvla.md ("The memory heads on held-out episodes") gives its output."""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch
from dynamem.memvla.heads import head_scores
from dynamem.memvla.model import MemVLAConfig, MemVLANet
from dynamem.memvla.train import load_training_data, sample_inputs
from torch.nn import functional as F

ap = argparse.ArgumentParser()
ap.add_argument("--study", required=True, help="a dynamem study folder (demos/, dagger/, cache/dynamem/)")
ap.add_argument("--tasks", default="PutBackBlock,PressButtonN,ReopenDrawer,BinFill")
ap.add_argument("--steps", type=int, default=1500)
ap.add_argument("--slot-dropout", type=float, default=0.0)
ap.add_argument("--wd", type=float, default=1e-4)
ap.add_argument("--dim", type=int, default=128)
ap.add_argument("--no-times", action="store_true")
ap.add_argument("--no-slotpos", action="store_true")
ap.add_argument("--lr", type=float, default=1e-3)
ap.add_argument("--mem-pool", type=int, default=4)
ap.add_argument("--head-scene", action="store_true")
ap.add_argument("--head-prev-action", action="store_true", help="the heads also read observation/prev_action")
a = ap.parse_args()
torch.set_num_threads(1)
S = a.study
tasks = a.tasks.split(",")
t0 = time.time()
tr = load_training_data([f"{S}/demos/{t}.h5" for t in tasks], [f"{S}/cache/dynamem/{t}.h5" for t in tasks], upweight=3.0, scene=True)
dg = f"{S}/dagger/dynamem" if os.path.isdir(f"{S}/dagger/dynamem") else f"{S}/dagger"
te = load_training_data([f"{dg}/{t}.h5" for t in tasks], [f"{S}/cache/dynamem/dagger-{t}.h5" for t in tasks], upweight=3.0, scene=True,
                        layout=tr.scene_keys)   # the held-out files read in the training layout
print("load", round(time.time() - t0), "s", file=sys.stderr)
variants = sorted({e.variant for e in tr.episodes} | {e.variant for e in te.episodes})
vid = {v: i for i, v in enumerate(variants)}
nst = max(e.n_stages for e in tr.episodes + te.episodes) + 1
prompts = tuple(sorted(set(tr.prompts) | set(te.prompts)))
cfg = MemVLAConfig(prompts=prompts, dim=a.dim, max_slots=tr.slots, inject="belief", task_classes=len(variants),
                   stage_classes=nst, use_times=not a.no_times, image_size=64, prev_action=a.head_prev_action,
                   mem_pool=a.mem_pool, head_scene=a.head_scene, scene_keys=tuple(tr.scene_keys),
                   head_prev_action=a.head_prev_action)
torch.manual_seed(0)
net = MemVLANet(cfg)
if a.no_slotpos:
    net.slot_pos.data.zero_(); net.slot_pos.requires_grad_(False)
with torch.no_grad():
    for e in tr.episodes + te.episodes:
        e.pooled = net.pool_entries(torch.from_numpy(np.asarray(e.reads.pool, np.float32)))
        e.prepped = None
    allsc = np.concatenate([e.scene for e in tr.episodes]); allst = np.concatenate([e.states for e in tr.episodes])
    net.scene_mean.copy_(torch.from_numpy(allsc.mean(0))); net.scene_std.copy_(torch.from_numpy(np.maximum(allsc.std(0), 1e-3)))
    net.state_mean.copy_(torch.from_numpy(allst.mean(0))); net.state_std.copy_(torch.from_numpy(np.maximum(allst.std(0), 1e-3)))
    alla = np.concatenate([e.actions for e in tr.episodes])
    net.action_mean.copy_(torch.from_numpy(alla.mean(0))); net.action_std.copy_(torch.from_numpy(np.maximum(alla.std(0), 1e-3)))
    ent = torch.cat([e.pooled for e in tr.episodes if len(e.pooled)])
    net.entry_mean.copy_(ent.mean(0)); net.entry_std.copy_(ent.std(0, unbiased=False).clamp(min=1e-3))
vocab = {p: i for i, p in enumerate(prompts)}
params = [p for n, p in net.named_parameters() if n.split(".")[0] in
          ("mem_enc", "dec_query", "dec_attn", "task_head", "stage_head", "slot_pos", "time_in", "mem_self",
           "mem_mlp", "mem_norm1", "mem_norm2", "count_emb", "prompt_emb", "head_now") and p.requires_grad]
opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=a.wd)
idx = tr.index
g = np.random.default_rng(0)

def batch(data, pairs, drop=0.0):
    obs = [sample_inputs(data.episodes[i], t, False) for i, t in pairs]
    m = torch.from_numpy(np.stack([o["memory/mask"] for o in obs]))
    if drop > 0:
        m = m & (torch.rand(m.shape) >= drop)
    kw = {"prompt": torch.tensor([vocab[data.episodes[i].prompt] for i, _ in pairs]), "mask": m,
              "times": torch.from_numpy(np.stack([o["memory/times"] for o in obs])),
              "pooled": torch.stack([o["memory/pooled"] for o in obs]),
              "scene": torch.from_numpy(np.stack([data.episodes[i].scene[t] for i, t in pairs])),
              "state": torch.from_numpy(np.stack([data.episodes[i].states[t] for i, t in pairs])),
              "prev_action": torch.from_numpy(np.stack([data.episodes[i].prev_actions[t] for i, t in pairs]))}
    yv = torch.tensor([vid[data.episodes[i].variant] for i, _ in pairs])
    ys = torch.tensor([min(int(data.episodes[i].stage_before[t]), nst - 1) for i, t in pairs])
    return kw, yv, ys

for step in range(a.steps):
    pairs = [tuple(idx[j]) for j in g.integers(0, len(idx), 128)]
    kw, yv, ys = batch(tr, pairs, a.slot_dropout)
    tl, sl, valid = net.decision(kw["prompt"], None, kw["mask"], kw["times"], kw["pooled"], kw["scene"], kw["state"],
                               kw.get("prev_action"))
    loss = F.cross_entropy(tl[valid], yv[valid]) + F.cross_entropy(sl[valid], ys[valid])
    opt.zero_grad(); loss.backward(); opt.step()
    if step % 500 == 0 or step == a.steps - 1:
        print(step, round(loss.item(), 4), file=sys.stderr)
net.eval()
print(json.dumps({"args": vars(a), "train": head_scores(net, tr.episodes, vid), "heldout": head_scores(net, te.episodes, vid),
                  "wall_s": round(time.time() - t0)}))
