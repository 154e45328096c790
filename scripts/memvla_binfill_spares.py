"""BinFill outcomes split by the number of spare red cubes: what a memoryless policy can read off the table.

    .venv/bin/python scripts/memvla_binfill_spares.py [--spares S] RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a run folder (its ``results/*.jsonl``, as ``dynamem eval`` and ``dynamem study`` write them).
For every BinFill episode the seed's layout is drawn again with the task's own ``BinFillTask.draw_layout`` (no simulator):
N red cubes asked, N + s on the table, s uniform in 1..S (``--spares S``: the task's ``spares`` option the run used;
5 by default, 2 for runs made before 2026-12-23). Prints, per folder and arm, successes by spare count and how the
failures ended: ``early`` (the fail rule before N red cubes were in: a press too early or a wrong cube),
``extra`` (the fail rule after N were in: one red cube too many) and ``horizon``.

Why it matters (docs/memvla.md, "BinFill's memoryless bound"): a binned cube leaves the scene, so the current
frame shows the red cubes still on the table, r, and the prompt gives N. With s spares the bin holds N exactly
when r = s, and the frame cannot tell "N in, s spares" from "N - 1 in, s - 1 spares". With S spare counts no
memoryless policy, however good its motor control, exceeds 1/S: 50 % for the layout before 2026-12-23 (S = 2,
which a control arm trained without memory reached), 20 % for today's default (S = 5), close to the scripted
memoryless expert's ~17 %.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

from dynamem.sim_eval.tasks.base import layout_rng
from dynamem.sim_eval.tasks.bin_fill import MAX_SPARES, BinFillTask


def layout(seed: int, spares: int = MAX_SPARES) -> tuple[int, int]:
    """(N, spares) of a BinFill episode, drawn exactly as the environment draws it (``TaskEnv.reset``)."""
    lay = BinFillTask.draw_layout(layout_rng(seed), spares=spares)
    return int(lay["n"]), int(lay["n_red"] - lay["n"])


def rows(folder: Path) -> list[dict]:
    out = []
    for f in sorted(folder.glob("results/*.jsonl")):
        for line in f.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line of a run that was killed
            if r.get("task") == "BinFill" and "success" in r and not r.get("infra_failures"):
                out.append(r)
    return out


def ending(r: dict, n: int) -> str:
    if r["success"]:
        return "success"
    if not r.get("failed"):
        return "horizon"
    return "extra" if int(r.get("stages_completed", 0)) >= 2 * n else "early"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="memvla_binfill_spares.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spares", type=int, default=MAX_SPARES, choices=range(1, MAX_SPARES + 1), metavar="S",
                    help=f"the BinFill spares option the runs used (1..{MAX_SPARES}; 2 for runs before 2026-12-23)")
    ap.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:        # argparse has printed what is wrong
        return int(exc.code or 0)
    spares = args.spares
    for folder in args.run_dirs:
        if not folder.is_dir():
            print(f"{folder}: not a folder", file=sys.stderr)
            return 2
        found = rows(folder)
        if not found:
            print(f"{folder}: no BinFill episodes in results/*.jsonl")
            continue
        for arm in sorted({r.get("arm", "") for r in found}):
            table = {s: collections.Counter() for s in range(1, spares + 1)}
            for r in found:
                if r.get("arm", "") == arm:
                    n, s = layout(r["seed"], spares)
                    table[s][ending(r, n)] += 1
            cells = []
            for s, c in table.items():
                total = sum(c.values())
                ends = ", ".join(f"{k} {c[k]}" for k in ("early", "extra", "horizon") if c[k])
                cells.append(f"{s} spare{'s' if s > 1 else ''}: {c['success']}/{total}"
                             + (f" ({ends})" if ends else ""))
            wins = sum(c["success"] for c in table.values())
            total = sum(sum(c.values()) for c in table.values())
            print(f"{folder.name} {arm}: {wins}/{total} | " + " | ".join(cells))
    print(f"memoryless bound: {100 / spares:.0f} % (any policy that sees the table and the prompt but remembers "
          f"nothing; {spares} spare counts)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
