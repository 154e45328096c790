"""Episode by episode: which (task, seed) pairs changed their outcome between two evaluations of one arm.

    .venv/bin/python scripts/memvla_compare_outcomes.py A_DIR[:ARM] B_DIR[:ARM]

Each DIR is a run folder (its ``results/*.jsonl``, as ``dynamem eval`` writes them); ``:ARM`` keeps that arm only.
Prints, per task, the seeds in both, each side's successes, the seeds whose outcome differs and the
difference B - A in TSR points with its Newcombe 95% interval (treating the two runs as independent). The model card
uses it for the float16 check (docs/figures/memvla_scaling/half16 against bd120 / pp120) and for "Run to run"
(pp120 against d120).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dynamem.sim_eval.report import newcombe_diff


def outcomes(spec: str) -> dict[tuple[str, int], bool]:
    folder, _, arm = spec.partition(":")
    out = {}
    for f in sorted(Path(folder).glob("results/*.jsonl")):
        for line in f.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line of a run that was killed
            if "success" in r and "task" in r and (not arm or r.get("arm") == arm):
                out[(r["task"], int(r["seed"]))] = bool(r["success"])
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = outcomes(argv[0]), outcomes(argv[1])
    for task in sorted({k[0] for k in a} & {k[0] for k in b}):
        both = sorted(k for k in a if k[0] == task and k in b)
        diff = [s for _, s in both if a[(task, s)] != b[(task, s)]]
        ka, kb, n = sum(a[k] for k in both), sum(b[k] for k in both), len(both)
        d, lo, hi = newcombe_diff(kb, n, ka, n)
        print(f"{task}: {n} seeds in both, successes {ka} / {kb}, {len(diff)} changed: {diff}; "
              f"B - A {d:+.0f} [{lo:+.0f}, {hi:+.0f}] (Newcombe 95%)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
