"""BinFill outcomes split by the number of spare red cubes: what a memoryless policy can read off the table.

    .venv/bin/python scripts/memvla_binfill_spares.py RUN_DIR [RUN_DIR ...]

Each RUN_DIR is a run folder (its ``results/*.jsonl``, as ``dynamem eval`` and ``dynamem study`` write them).
For every BinFill episode the seed's layout is drawn again with the task's own ``BinFillTask.draw_layout`` (no simulator):
N red cubes asked, N + 1 or N + 2 on the table. Prints, per folder and arm, successes by spare count and how the
failures ended: ``early`` (the fail rule before N red cubes were in: a press too early or a wrong cube),
``extra`` (the fail rule after N were in: one red cube too many) and ``horizon``.

Why it matters (docs/memvla.md, "BinFill's memoryless bound"): a binned cube leaves the scene, so the current
frame shows the red cubes still on the table, r, and the prompt gives N. With s spares (s drawn uniformly from
{1, 2}) the bin holds N exactly when r = s. At r = 2 a memoryless policy cannot tell "N in, two spares" from
"N - 1 in, one spare", and whatever it does there (press with any probability p) it succeeds with probability
p / 2 + (1 - p) / 2 = 1/2. So no memoryless policy, however good its motor control, exceeds 50 % on BinFill,
and every one that always finishes reaches it; the scripted memoryless expert's 22 % is not that bound.
"""

from __future__ import annotations

import collections
import json
import sys
from pathlib import Path

from dynamem.sim_eval.tasks.base import layout_rng
from dynamem.sim_eval.tasks.bin_fill import BinFillTask


def layout(seed: int) -> tuple[int, int]:
    """(N, spares) of a BinFill episode, drawn exactly as the environment draws it (``TaskEnv.reset``)."""
    lay = BinFillTask.draw_layout(layout_rng(seed))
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
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    for folder in map(Path, argv):
        if not folder.is_dir():
            print(f"{folder}: not a folder", file=sys.stderr)
            return 2
        found = rows(folder)
        if not found:
            print(f"{folder}: no BinFill episodes in results/*.jsonl")
            continue
        for arm in sorted({r.get("arm", "") for r in found}):
            table: dict[int, collections.Counter] = {1: collections.Counter(), 2: collections.Counter()}
            for r in found:
                if r.get("arm", "") == arm:
                    n, spares = layout(r["seed"])
                    table[spares][ending(r, n)] += 1
            cells = []
            for spares, c in table.items():
                total = sum(c.values())
                ends = ", ".join(f"{k} {c[k]}" for k in ("early", "extra", "horizon") if c[k])
                cells.append(f"{spares} spare{'s' if spares > 1 else ''}: {c['success']}/{total}"
                             + (f" ({ends})" if ends else ""))
            wins = sum(c["success"] for c in table.values())
            total = sum(sum(c.values()) for c in table.values())
            print(f"{folder.name} {arm}: {wins}/{total} | " + " | ".join(cells))
    print("memoryless bound: 50 % (any policy that sees the table and the prompt but remembers nothing)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
