"""Replay of recorded demos through real servers (real processes, real Zenoh, real robosuite).

- the ``replay`` backbone, driven closed-loop in sim by ``dynamem eval``, reproduces the recorded stages;
- ``dynamem replay`` open loop: the scripted expert on the server gives the recorded actions exactly, and with
  DynaMem on, the server-side bank equals the offline cache byte for byte at every step (the cache built in the
  replay process, or given by ``--cache``);
- ``dynamem replay demos.h5 --serve replay`` serves the command's own demo file without ``--serve-arg path=``.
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
                          env=ENV, timeout=timeout, check=False)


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
    assert len((out / "steps.jsonl").read_text().splitlines()) == ep["steps"]


def test_replay_command_with_an_embedded_replay_server_defaults_its_demo_file(demo_file, tmp_path):
    out = tmp_path / "rr"
    res = _cli("replay", str(demo_file), "--policy", "replay", "--serve", "replay", "-o", str(out))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    [ep] = s["episodes"]
    assert s["backbone"] == "replay" and not s["memory_checked"]
    assert ep["action_max_abs"] == 0.0 and ep["exact_action_steps"] == ep["steps"] > 0  # its own recording


def test_replay_command_against_a_given_cache_file(demo_file, tmp_path):
    """--cache: the bank is compared with a cache built beforehand by `dynamem memory cache` (same default
    config as the server); a cache that lacks the demo is refused with what to fix."""
    cache = tmp_path / "c.h5"
    res = _cli("memory", "cache", str(demo_file), "-o", str(cache), "--quiet")
    assert res.returncode == 0, res.stderr[-2000:]
    out = tmp_path / "rc"
    res = _cli("replay", str(demo_file), "--policy", "scripted", "--serve", "scripted", "--serve-flags",
               "--memory dynamem", "--cache", str(cache), "-o", str(out))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["cache"] == str(cache) and s["memory_exact"] and s["episodes"][0]["memory_writes"] > 0


def test_replay_refuses_unknown_demo(demo_file):
    from dynamem.protocol import BadRequest
    from dynamem.server.adapters.replay import make_replay

    pol = make_replay(path=str(demo_file))
    with pytest.raises(BadRequest, match="no demo of task 'PressButtonN' with seed 9999"):
        pol.choose("PressButtonN", 9999, {})
    assert pol.choose("PressButtonN", SEED, {})["name"] == "demo_0"
    assert pol.choose(None, None, {"demo": "0"})["name"] == "demo_0"
