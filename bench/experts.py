"""Expert and memoryless-expert success over N seeds for every registered task (the issue-4 tables).

    MUJOCO_GL=egl .venv/bin/python bench/experts.py                 # 50 seeds, all tasks, 1 process
    MUJOCO_GL=egl .venv/bin/python bench/experts.py --seeds 10 --tasks PutBackBlock --workers 2

Prints two tables (expert, memoryless: TSR, CSR, mean steps, against the ceiling in docs/sim_eval.md)
and a final JSON line. Runs without cameras: the experts read privileged state only, and pixels would cost
~30 ms per camera per step. Seeds are 0..N-1, the same for both variants, so the difference between the two
tables is the memory and nothing else.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

# memoryless ceilings of the task table in docs/sim_eval.md (a reference printed next to the measured figures)
CEILING = {"PutBackBlock": "25%", "PressButtonN": "~1/N", "BinFill": "20%", "ReopenDrawer": "33%",
           "PickPlace": "~100%"}


def _run(job: tuple[str, bool, list[int]]) -> dict:
    from dynamem.sim_eval.collect import run_expert_episode
    from dynamem.sim_eval.scoring import aggregate
    from dynamem.sim_eval.tasks import make_task

    name, memoryless, seeds = job
    env = make_task(name, cameras=())
    scores, steps, fails = [], [], 0
    t0 = time.perf_counter()
    for s in seeds:
        ep = run_expert_episode(env, env.make_expert(memoryless=memoryless), seed=s)
        scores.append(ep.score)
        steps.append(ep.steps)
        fails += ep.score.failed
    env.close()
    agg = aggregate(scores)
    return {"task": name, "memoryless": memoryless, "n": agg["n"], "tsr": agg["tsr"], "csr": agg["csr"],
            "fail_pct": 100.0 * fails / max(len(seeds), 1), "mean_steps": sum(steps) / max(len(steps), 1),
            "successes": [int(s.success) for s in scores], "wall_s": time.perf_counter() - t0}


def _table(rows: list[dict], title: str) -> str:
    out = [title, f"{'task':<14}{'TSR %':>8}{'CSR %':>8}{'fail %':>8}{'steps':>8}{'n':>5}  ceiling"]
    for r in rows:
        out.append(f"{r['task']:<14}{r['tsr']:>8.1f}{r['csr']:>8.1f}{r['fail_pct']:>8.1f}{r['mean_steps']:>8.0f}"
                   f"{r['n']:>5}  {CEILING.get(r['task'], '?')}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--tasks", nargs="*", default=None, help="default: every registered task")
    ap.add_argument("--workers", type=int, default=1, help="processes (one job = one task x variant)")
    args = ap.parse_args(argv)

    from dynamem.sim_eval.tasks import task_names

    names = args.tasks or task_names()
    seeds = list(range(args.seeds))
    jobs = [(n, ml, seeds) for n in names for ml in (False, True)]
    t0 = time.perf_counter()
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(_run, jobs)
    else:
        results = []
        for j in jobs:
            results.append(_run(j))
            r = results[-1]
            print(f"  {r['task']:<14} memoryless={r['memoryless']!s:<5} TSR {r['tsr']:5.1f}%  "
                  f"({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    expert = [r for r in results if not r["memoryless"]]
    memless = [r for r in results if r["memoryless"]]
    print(_table(expert, f"Expert success over {args.seeds} seeds"))
    print()
    print(_table(memless, f"Memoryless expert success over {args.seeds} seeds"))
    summary = {
        "seeds": args.seeds,
        "expert_tsr": {r["task"]: r["tsr"] for r in expert},
        "memoryless_tsr": {r["task"]: r["tsr"] for r in memless},
        "expert_csr": {r["task"]: r["csr"] for r in expert},
        "memoryless_csr": {r["task"]: r["csr"] for r in memless},
        "expert_min_tsr": min((r["tsr"] for r in expert), default=float("nan")),
        "wall_s": time.perf_counter() - t0,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
