"""Durable per-episode results: one JSON object per line, appended as each episode finishes.

Durability rule: every record is written as one ``write`` of a complete line, then ``flush`` + ``os.fsync``,
before the next episode starts. A process killed at any moment therefore leaves every finished episode on
disk, plus at most one torn (incomplete) last line. Readers ignore a torn last line; the writer cuts it off
before appending, so a resumed run never leaves garbage in the middle of a file. A malformed line that is
*not* the last one is corruption and is refused (with the file and line number).

An episode is identified by its :func:`episode_key` ``(arm, task, seed)``; resume skips keys already
present in any results file of the run directory.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "OUTCOME_FIELDS",
    "RESULTS_DIR",
    "MergeConflict",
    "ResultsWriter",
    "episode_key",
    "merge_records",
    "read_results",
    "read_run",
    "results_files",
]

RESULTS_DIR = "results"
# Fields that define an episode's outcome: two records of one key that differ here conflict.
OUTCOME_FIELDS = ("policy", "stages_completed", "num_stages", "success", "failed", "steps")


def episode_key(rec: dict) -> tuple[str, str, int]:
    return (str(rec["arm"]), str(rec["task"]), int(rec["seed"]))


def _jsonable(x: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain JSON; NaN/inf -> None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class ResultsWriter:
    """Append-only JSONL writer with one fsync per record (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        _cut_torn_tail(self.path)
        self._f = open(self.path, "ab")  # noqa: SIM115 - open for the writer's life, closed by close()

    def append(self, record: dict) -> None:
        line = json.dumps(_jsonable(record), sort_keys=True, separators=(",", ":")) + "\n"
        self._f.write(line.encode("utf-8"))
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _cut_torn_tail(path: Path) -> None:
    """Truncate an incomplete last line (a write cut by a kill) so appends start on a fresh line."""
    if not path.exists():
        return
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return
    keep = data.rfind(b"\n") + 1
    with open(path, "r+b") as f:
        f.truncate(keep)
        f.flush()
        os.fsync(f.fileno())


def read_results(path: str | Path) -> list[dict]:
    """Records of one JSONL file; a torn last line is ignored, a bad line elsewhere raises ValueError."""
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")
    # After split, a file ending in "\n" has a final empty element; anything else there is a torn line.
    body, tail = lines[:-1], lines[-1]
    out = []
    for i, raw in enumerate(body, 1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except ValueError:
            raise ValueError(f"{path}:{i}: malformed results line (not the last line, so not a torn write); "
                             "the file is corrupt — move it away or fix that line") from None
        if not isinstance(rec, dict) or not {"arm", "task", "seed"} <= rec.keys():
            raise ValueError(f"{path}:{i}: a results line must be an object with arm, task and seed")
        out.append(rec)
    if tail.strip():
        try:  # a complete record that only misses its newline still counts
            rec = json.loads(tail)
            if isinstance(rec, dict) and {"arm", "task", "seed"} <= rec.keys():
                out.append(rec)
        except ValueError:
            pass  # torn last line: the episode was not finished; resume redoes it
    return out


def results_files(run_dir: str | Path) -> list[Path]:
    d = Path(run_dir) / RESULTS_DIR
    return sorted(d.glob("*.jsonl")) if d.is_dir() else []


def read_run(run_dir: str | Path) -> Iterator[tuple[Path, dict]]:
    """(file, record) for every record of every results file of a run directory."""
    for p in results_files(run_dir):
        for rec in read_results(p):
            yield p, rec


class MergeConflict(ValueError):
    """Two records of the same (arm, task, seed) disagree on the outcome."""


def merge_records(sources: Iterable[tuple[Any, dict]]) -> tuple[list[dict], int]:
    """Merge (origin, record) pairs into one record per episode key.

    Duplicates whose :data:`OUTCOME_FIELDS` agree are the same episode seen twice (e.g. a shard file copied
    into two run directories): the first is kept. Duplicates that disagree raise :class:`MergeConflict`
    naming both origins. Returns (records sorted by key, number of duplicates dropped).
    """
    seen: dict[tuple, tuple[Any, dict]] = {}
    dups = 0
    for origin, rec in sources:
        k = episode_key(rec)
        if k in seen:
            o0, r0 = seen[k]
            diff = [f for f in OUTCOME_FIELDS if r0.get(f) != rec.get(f)]
            if diff:
                raise MergeConflict(
                    f"conflicting results for arm={k[0]!r} task={k[1]!r} seed={k[2]}: {o0} and {origin} differ "
                    f"in {', '.join(f'{f} ({r0.get(f)!r} vs {rec.get(f)!r})' for f in diff)}; these are not "
                    "the same experiment — report them separately or remove one")
            dups += 1
            continue
        seen[k] = (origin, rec)
    return [seen[k][1] for k in sorted(seen)], dups
