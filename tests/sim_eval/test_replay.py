"""Replay of recorded demos through real servers (real processes, real Zenoh, real robosuite).

- the ``replay`` backbone, driven closed-loop in sim by ``dynamem eval``, reproduces the recorded stages;
- ``dynamem replay`` open loop: the scripted expert on the server gives the recorded actions exactly, and with
  DynaMem on, the server-side bank equals the offline cache byte for byte at every step.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _eval_helpers import start_server

pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
SEED = 300


def _cli(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "dynamem.cli", *args], capture_output=True, text=True,
                          env=ENV, timeout=timeout)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demos") / "pb1.h5"
    res = _cli("collect", "PressButtonN", "--episodes", "1", "-o", str(out), "--seed-start", str(SEED),
               "--image-size", "64", "--cameras", "agentview", "--task-arg", "n_presses=1", "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def test_replay_backbone_reproduces_recorded_stages(demo_file, tmp_path):
    from dynamem.sim_eval.demos import DemoReader

    with DemoReader(demo_file) as r:
        demo = r[0]
        assert r.env_name == "PressButtonN"
    sp = start_server("replay", "--arg", f"path={demo_file}")
    try:
        res = _cli("eval", "--policy", "replay", "--tasks", "PressButtonN", "--seeds", str(demo.seed),
                   "--task-option", "PressButtonN.n_presses=1", "--shard", "0/1", "--connect", sp.endpoint,
                   "--namespace", sp.namespace, "--image-size", "64", "--cameras", "agentview", "--video", "none",
                   "--progress", "none", "-o", str(tmp_path / "run"))
    finally:
        sp.stop()
    assert res.returncode == 0, res.stderr[-3000:]
    [rec] = [json.loads(x) for x in (tmp_path / "run/results/shard-0-of-1.jsonl").read_text().splitlines()]
    assert rec["success"] and rec["stages_completed"] == len(demo.stage_names)
    assert tuple(rec["completion_steps"]) == demo.stage_steps       # the same stages at the same steps
    assert rec["steps"] == len(demo) and rec["queries"] == len(demo)  # chunk_len 1: one query per step


def test_replay_command_exact_actions_and_memory(demo_file, tmp_path):
    out = tmp_path / "rp"
    res = _cli("replay", str(demo_file), "--policy", "scripted", "--serve", "scripted", "--serve-flags",
               "--memory dynamem", "-o", str(out))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    [ep] = s["episodes"]
    # the expert is deterministic in its observation: open loop on the recorded obs gives the recorded actions
    assert ep["action_max_abs"] == 0.0 and ep["exact_action_steps"] == ep["steps"]
    assert s["memory_checked"] and s["memory_exact"]
    assert ep["memory_steps_equal"] == ep["steps"] and ep["memory_writes"] > 0  # the bank was written to
    assert (out / "action_error.png").read_bytes()[:4] == b"\x89PNG"
    assert sum(1 for _ in open(out / "steps.jsonl")) == ep["steps"]


def test_replay_refuses_unknown_demo(demo_file):
    from dynamem.protocol import BadRequest
    from dynamem.sim_eval.backbones import make_replay

    pol = make_replay(path=str(demo_file))
    with pytest.raises(BadRequest, match="no demo of task 'PressButtonN' with seed 9999"):
        pol.choose("PressButtonN", 9999, {})
    assert pol.choose("PressButtonN", SEED, {})["name"] == "demo_0"
    assert pol.choose(None, None, {"demo": "0"})["name"] == "demo_0"
