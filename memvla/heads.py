"""How well a memvla network's memory heads (``inject='decision'`` / ``'belief'``) read the episode's variant and
the stages done, scored on recorded episodes: the one scoring function of ``scripts/memvla_heads.py`` (a trained
checkpoint) and ``scripts/memvla_heads_fit.py`` (heads trained alone).

Per task (the episode name's prefix), over every ``every``-th step plus every ``memory_critical`` step (weight > 1,
where the memoryless expert would act differently), counting only rows with a valid memory slot, as served:

- ``v`` / ``s``: accuracy of the variant head / the stage head;
- ``cv`` / ``cs``: the same on the critical steps;
- ``ep``: episodes whose two heads are right on every critical step ("k/n"), of those with a critical step;
- ``episodes``, ``unknown_variant``: episodes read, and those skipped because their variant is not a class.
"""

from __future__ import annotations

import numpy as np

__all__ = ["head_scores"]


def head_scores(net, episodes, variant_id: dict[str, int], every: int = 2) -> dict[str, dict]:
    import torch

    from .train import collate, sample_inputs

    vocab = {p: i for i, p in enumerate(net.cfg.prompts)}
    acc: dict[str, dict] = {}
    for e in episodes:
        task = e.name.split(":")[0]
        r = acc.setdefault(task, {"v": [], "s": [], "cv": [], "cs": [], "ep": [], "episodes": 0, "unknown": 0})
        r["episodes"] += 1
        if e.variant not in variant_id:
            r["unknown"] += 1
            continue
        if e.pooled is None:
            with torch.no_grad():
                e.pooled = net.pool_entries(torch.from_numpy(np.asarray(e.reads.pool, np.float32)))
        crit = np.flatnonzero(e.weight > 1)
        ts = np.union1d(np.arange(0, len(e.actions), every), crit)
        kw = collate([sample_inputs(e, int(t), False) for t in ts], vocab)
        with torch.no_grad():
            tl, sl, valid = net.decision(kw["prompt"], None, kw["mask"], kw["times"], kw["pooled"],
                                         kw.get("scene"), kw["state"], kw.get("prev_action"))
        v = valid.numpy()
        v_ok = tl.argmax(-1).numpy() == variant_id[e.variant]
        s_ok = sl.argmax(-1).numpy() == np.minimum(e.stage_before[ts], net.cfg.stage_classes - 1)
        c = np.isin(ts, crit) & v
        r["v"].append(v_ok[v]); r["s"].append(s_ok[v]); r["cv"].append(v_ok[c]); r["cs"].append(s_ok[c])
        if c.any():
            r["ep"].append(bool(v_ok[c].all() and s_ok[c].all()))
    out = {}
    for task, r in acc.items():
        out[task] = {m: (round(float(np.concatenate(r[m]).mean()), 3) if sum(map(len, r[m])) else None)
                     for m in ("v", "s", "cv", "cs")}
        out[task] |= {"ep": f"{sum(r['ep'])}/{len(r['ep'])}", "episodes": r["episodes"],
                      "unknown_variant": r["unknown"]}
    return out
