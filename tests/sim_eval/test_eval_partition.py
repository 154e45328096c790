"""Sharding is a partition for any N; seeds/shard parsing; the durable JSONL (torn last line, corruption)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from dynamem.sim_eval.plan import EvalPlan, parse_seeds, parse_shard, shard_items, work_items
from dynamem.sim_eval.results import ResultsWriter, merge_records, read_results
from dynamem.sim_eval.rollout import ArmSpec
from hypothesis import given, settings
from hypothesis import strategies as st


def _plan(n_tasks, n_seeds, n_arms):
    return EvalPlan(tasks=tuple(f"T{i}" for i in range(n_tasks)), seeds=tuple(range(100, 100 + n_seeds)),
                    arms=tuple(ArmSpec(f"a{i}", "p") for i in range(n_arms)))


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 5), st.integers(1, 12), st.integers(1, 3), st.integers(1, 40))
def test_shards_partition_the_work_for_any_n(n_tasks, n_seeds, n_arms, n):
    items = work_items(_plan(n_tasks, n_seeds, n_arms))
    assert len(items) == len(set(items)) == n_tasks * n_seeds * n_arms
    shares = [shard_items(items, i, n) for i in range(n)]
    flat = [it for s in shares for it in s]
    assert sorted(flat) == sorted(items)          # nothing lost
    assert len(flat) == len(set(flat))            # nothing doubled
    sizes = [len(s) for s in shares]
    assert max(sizes) - min(sizes) <= 1           # balanced
    # deterministic: the same plan built again gives the same shares
    assert shares == [shard_items(work_items(_plan(n_tasks, n_seeds, n_arms)), i, n) for i in range(n)]


def test_partition_does_not_depend_on_seed_order():
    a = EvalPlan(("A", "B"), (3, 1, 2), (ArmSpec("m", "p"),))
    b = EvalPlan(("A", "B"), (1, 2, 3), (ArmSpec("m", "p"),))
    assert work_items(a) == work_items(b)


def test_parse_seeds_and_shard():
    assert parse_seeds("100-104") == (100, 101, 102, 103, 104)
    assert parse_seeds("1,5,9-10") == (1, 5, 9, 10)
    assert parse_seeds("100-109", 3) == (100, 101, 102)
    assert parse_seeds(None, 3) == (0, 1, 2)
    with pytest.raises(ValueError, match="needs at least"):
        parse_seeds("1-2", 5)
    with pytest.raises(ValueError, match="empty"):
        parse_seeds("5-1")
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0", "-1/2"):
        with pytest.raises(ValueError):
            parse_shard(bad)
    with pytest.raises(ValueError, match="distinct"):
        EvalPlan(("A",), (1, 1), (ArmSpec("m", "p"),))


def test_plan_round_trips_through_json():
    p = _plan(2, 3, 2)
    q = EvalPlan.from_json(json.loads(json.dumps(p.to_json())))
    assert q.identity() == p.identity() and work_items(q) == work_items(p)


def _rec(task, seed, arm="m", **kw):
    return {"arm": arm, "task": task, "seed": seed, "policy": "p", "stages_completed": 1, "num_stages": 2,
            "success": False, "failed": False, "steps": 10, **kw}


def test_writer_is_durable_and_reader_ignores_a_torn_last_line(tmp_path: Path):
    path = tmp_path / "results" / "s.jsonl"
    with ResultsWriter(path) as w:
        w.append(_rec("A", 1))
        w.append(_rec("A", 2, extra=float("nan")))  # NaN is not JSON: written as null
    # a kill mid-write leaves a partial line
    with open(path, "ab") as f:
        f.write(b'{"arm": "m", "task": "A", "se')
    recs = read_results(path)
    assert [r["seed"] for r in recs] == [1, 2] and recs[1]["extra"] is None
    # a resumed writer cuts the torn tail first, so the file stays valid line by line
    with ResultsWriter(path) as w:
        w.append(_rec("A", 3))
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b"" and all(json.loads(x) for x in lines[:-1])
    assert [r["seed"] for r in read_results(path)] == [1, 2, 3]


def test_corruption_in_the_middle_is_refused(tmp_path: Path):
    path = tmp_path / "s.jsonl"
    path.write_text(json.dumps(_rec("A", 1)) + "\nnot json\n" + json.dumps(_rec("A", 2)) + "\n")
    with pytest.raises(ValueError, match=r"s.jsonl:2: malformed"):
        read_results(path)


def test_fsync_per_record(tmp_path: Path, monkeypatch):
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd)))
    with ResultsWriter(tmp_path / "s.jsonl") as w:
        for s in range(3):
            w.append(_rec("A", s))
    assert len(calls) == 3


def test_merge_keeps_one_record_per_episode():
    recs, dups = merge_records([("x", _rec("A", 1)), ("y", _rec("A", 1, wall_s=9.0)), ("x", _rec("B", 1))])
    assert dups == 1 and [(r["task"], r["seed"]) for r in recs] == [("A", 1), ("B", 1)]


def test_a_resumed_run_may_widen_its_seeds_but_not_change_them(tmp_path):
    from dynamem.sim_eval.plan import write_or_check_plan

    def plan(seeds, arms=("m",)):
        return EvalPlan(("A",), tuple(seeds), tuple(ArmSpec(a, "p") for a in arms))

    run = tmp_path / "run"
    write_or_check_plan(run, plan([0, 1]), resume=False)
    with pytest.raises(SystemExit, match="--resume to widen"):
        write_or_check_plan(run, plan([0, 1, 2]), resume=False)
    write_or_check_plan(run, plan([0, 1, 2]), resume=True)          # widened: run.json now holds the superset
    assert json.loads((run / "run.json").read_text())["seeds"] == [0, 1, 2]
    write_or_check_plan(run, plan([0, 1, 2]), resume=True)          # the same plan again: fine
    for seeds in ([0, 1], [0, 1, 5], [3, 4, 5]):                   # narrowed or changed: refused, and untouched
        with pytest.raises(SystemExit, match="can only grow"):
            write_or_check_plan(run, plan(seeds), resume=True)
    with pytest.raises(SystemExit, match="differs in arms, seeds"):  # widening does not excuse another change
        write_or_check_plan(run, plan([0, 1, 2, 3], arms=("m", "z")), resume=True)
    assert json.loads((run / "run.json").read_text())["seeds"] == [0, 1, 2]
