"""The main job's own path: ``dynamem eval --config configs/main.toml``, shrunk by flags (1 seed, short
horizons, its own output and namespace) and otherwise as shipped: three embedded servers from its ``[[serve]]``
tables (the committed memvla checkpoints and the scripted expert), the memory / zeroed /
``control=memvla-control`` / ``oracle=scripted`` arms, 128 px, 2 shards over the five tasks
(the three memory tasks besides PressButtonN included), paired videos, the report and report.html, and
``resume = true``: running it again redoes nothing. About 40 s on two loaded cores, so it stays in the fast suite.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
TASKS = ["PickPlace", "PressButtonN", "PutBackBlock", "BinFill", "ReopenDrawer"]
ARMS = {"memory": "memvla", "zeroed": "memvla", "control": "memvla-control", "oracle": "scripted"}
BACKBONES = {"memvla": "memvla", "memvla-control": "memvla", "scripted": "scripted"}
HORIZON = 12  # far below every task's expert: each episode ends truncated, a failure with a video


def _records(run: Path) -> list[dict]:
    from dynamem.sim_eval.results import read_results

    return [r for p in sorted((run / "results").glob("*.jsonl")) for r in read_results(p)]


def test_main_toml_shrunk_runs_end_to_end_and_resumes(tmp_path):
    run = tmp_path / "main"
    argv = [sys.executable, "-m", "dynamem.cli", "eval", "--config", str(ROOT / "configs" / "main.toml"),
            "--seeds", "100", "--episodes-per-task", "1", "--horizon", str(HORIZON), "-o", str(run),
            "--namespace", f"main{os.getpid()}", "--progress", "none"]
    res = subprocess.run(argv, capture_output=True, text=True, env=ENV, timeout=600, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    # every [[serve]] table started a server
    for name, backbone in BACKBONES.items():
        assert f"embedded server '{name}' ({backbone})" in res.stdout, res.stdout[-2000:]
    plan = json.loads((run / "run.json").read_text())
    assert plan["rollout"]["image_size"] == 128 and plan["rollout"]["cameras"] == ["agentview"]
    recs = _records(run)
    assert sorted((r["arm"], r["task"]) for r in recs) == sorted((a, t) for a in ARMS for t in TASKS)
    assert {r["shard"] for r in recs} == {"0/2", "1/2"}
    for r in recs:
        assert r["policy"] == ARMS[r["arm"]] and r["seed"] == 100
        assert r["steps"] == HORIZON and r["truncated"] and not r["success"], r
        assert r["memory"]["bank"] and r["memory"]["zeroed"] is (r["arm"] == "zeroed")  # DynaMem on both
        assert r["memory"]["anchor_steps"] == sorted(set(r["memory"]["anchor_steps"]))
        assert len(r["memory"]["anchor_steps"]) == r["memory"]["anchors"]
        assert r["server"]["backbone"] == BACKBONES[ARMS[r["arm"]]] and r["server"]["fingerprint"]
        # first-failure video: every (arm, task) has its one failure recorded, at 128 px
        assert r["video"] and r["video"].endswith(f"seed{100:06d}-failure.mp4"), r["video"]
        assert (run / r["video"]).stat().st_size > 1000
    import imageio.v2 as imageio

    reader = imageio.get_reader(run / recs[0]["video"])
    try:
        frame = reader.get_data(0)
    finally:
        reader.close()
    assert frame.shape[:2] == (128, 128)
    # the report (report = true): the three-arm table and the first-failure videos
    report = (run / "report" / "report.md").read_text()
    for task in TASKS:
        assert f"## {task}" in report
    assert "| control |" in report
    fails = sorted(p.name for p in (run / "report" / "videos").rglob("*-first-failure.mp4"))
    assert len(fails) == len(ARMS) * len(TASKS)
    # report.html: video = "paired" recorded every arm of the seed, and the page shows them side by side
    page = (run / "report" / "report.html").read_text()
    for task in TASKS:
        for arm in ARMS:
            assert f'src="rollouts/{task}/seed100-{arm}.mp4"' in page
            assert (run / "report" / "rollouts" / task / f"seed100-{arm}.mp4").stat().st_size > 1000

    # resume = true: the same command again finds everything recorded and redoes nothing
    before = {p.name: p.read_bytes() for p in (run / "results").glob("*.jsonl")}
    again = subprocess.run(argv, capture_output=True, text=True, env=ENV, timeout=600, check=False)
    assert again.returncode == 0, again.stderr[-3000:]
    assert {p.name: p.read_bytes() for p in (run / "results").glob("*.jsonl")} == before
    assert f"{len(ARMS) * len(TASKS)} episodes recorded" in again.stdout
