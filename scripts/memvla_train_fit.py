"""A memvla checkpoint's fit on its training demos: action L1 (normalised) with memory vs zeroed, on all steps
and on the ``memory_critical`` steps, and the stage head's accuracy (``--inject decision``).

    python scripts/memvla_train_fit.py CHECKPOINT STUDY_DIR [TASK ...]

Reads ``STUDY_DIR/demos/*.h5`` and ``STUDY_DIR/cache/dynamem/*.h5`` of all five tasks (the scene layout is the union
over them) and scores every third step of the named tasks (default ReopenDrawer PressButtonN). docs/memvla.md,
"Experiments", gives its output for the decision arm."""
import json
import sys
import time

import numpy as np
import torch
from dynamem.memvla.checkpoint import load_checkpoint
from dynamem.memvla.train import _targets, collate, load_training_data, sample_inputs

torch.set_num_threads(1)
S = sys.argv[2]
tasks = sys.argv[3:] or ["ReopenDrawer", "PressButtonN"]
ALL = ["PickPlace", "PutBackBlock", "PressButtonN", "BinFill", "ReopenDrawer"]
demos = [f"{S}/demos/{t}.h5" for t in ALL]; caches = [f"{S}/cache/dynamem/{t}.h5" for t in ALL]
net = load_checkpoint(sys.argv[1]).eval()
t0 = time.time()
data = load_training_data(demos, caches, "memory_critical", 3.0, True)
vocab = {p: i for i, p in enumerate(net.cfg.prompts)}
for e in data.episodes:
    e.pooled = net.pool_entries(torch.from_numpy(np.asarray(e.reads.pool, np.float32)))
    e.prepped = None
res = {}
for task in tasks:
    ds = f"{S}/demos/{task}.h5"
    eps = [e for e in data.episodes if e.name.startswith(ds.split("/")[-1] + ":")]
    l_mem, l_zero, crit_mem, crit_zero, stage_ok, n = [], [], [], [], 0, 0
    for e in eps:
        ts = np.arange(0, len(e.actions), 3)
        for zeroed, acc in ((False, l_mem), (True, l_zero)):
            kw = collate([sample_inputs(e, int(t), zeroed) for t in ts], vocab)
            with torch.no_grad():
                o = net(**kw)
            fut = torch.from_numpy(np.stack([_targets(e, int(t), net.cfg.chunk_len)[0] for t in ts]))
            err = ((o["actions_norm"] - (fut - net.action_mean) / net.action_std).abs().mean((1, 2))).numpy()
            acc.append((err, e.weight[ts] > 1))
            if not zeroed and "stage_logits" in o:
                v = o["memory_valid"].numpy()
                stage_ok += int((o["stage_logits"].argmax(-1).numpy() == e.stage_before[ts])[v].sum()); n += int(v.sum())
    m = np.concatenate([a for a, _ in l_mem]); z = np.concatenate([a for a, _ in l_zero]); c = np.concatenate([c for _, c in l_mem])
    res[task] = {"L1_mem_all": float(m.mean()), "L1_zeroed_all": float(z.mean()), "L1_mem_critical": float(m[c].mean()),
                 "L1_zeroed_critical": float(z[c].mean()), "stage_acc": stage_ok / max(n, 1)}
print(json.dumps(res, indent=1), f"{time.time() - t0:.0f}s")
