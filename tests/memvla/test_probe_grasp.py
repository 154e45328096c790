"""scripts/probe_grasp.py: a shipped checkpoint's rollout logged step by step (docs/memvla.md quotes it on seed 33).
A short rollout on a real robosuite PickPlace env: one JSONL row per step with the fields the card reads, the
summary agrees with the rows, and a task without a block is refused by name."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("robosuite")

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "checkpoints" / "memvla" / "five_task.memory.safetensors"
SCRIPT = ROOT / "scripts" / "probe_grasp.py"


def _run(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, str(SCRIPT), str(CKPT), "--out", str(tmp_path), *args],
                          check=False, capture_output=True, text=True, timeout=240, env=env)


def test_probe_grasp_logs_every_step_of_a_rollout(tmp_path):
    r = _run(tmp_path, "--seeds", "33,34", "--max-steps", "12")
    assert r.returncode == 0, r.stderr[-2000:]
    summaries = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert [s["seed"] for s in summaries] == [33, 34]
    for s in summaries:
        rows = [json.loads(x) for x in Path(s["log"]).read_text().splitlines()]
        assert s["steps"] == len(rows) == 12 and [r["t"] for r in rows] == list(range(12))
        assert s["success"] is False                # 12 steps cannot place a block
        for row in rows:
            assert len(row["eef"]) == len(row["block"]) == 3 and len(row["action"]) == len(row["expert"]) == 7
            assert all(-1 <= v <= 1 for v in row["action"] + row["expert"])
            assert abs(row["q7"]) <= 2.8973 + 1e-3
        assert s["max_abs_q7"] == max(abs(row["q7"]) for row in rows)
        assert s["gripper_closed"] == any(row["action"][6] > 0 for row in rows)
    first = [json.loads(Path(s["log"]).read_text().splitlines()[0]) for s in summaries]
    # the two seeds start from different blocks, with the arm at the same home pose (robosuite's initial-joint
    # noise is about a degree): the gripper's yaw about the vertical agrees, read off the gripper's frame
    assert first[0]["block"] != first[1]["block"]
    assert abs(first[0]["gripper_yaw_deg"] - first[1]["gripper_yaw_deg"]) < 10


def test_probe_grasp_refuses_a_task_without_a_block(tmp_path):
    r = _run(tmp_path, "--task", "PressButtonN", "--max-steps", "2")
    assert r.returncode != 0 and "has no block to probe" in r.stderr
    r = _run(tmp_path, "--max-steps", "-1")
    assert r.returncode != 0 and "--max-steps must be >= 0" in r.stderr
