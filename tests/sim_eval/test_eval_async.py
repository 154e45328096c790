"""`dynamem eval --lead N`: the async broker through a real run (a real `dynamem serve noop --memory dynamem`
process, real Zenoh on loopback, real robosuite at 64 px, 24-step episodes), against the same run in sync mode.

What it pins down: the lead reaches the shard's broker and the records (``lead``, ``sim_wait_share``); the step
count and episode outcome do not change; DynaMem on the server consumes every control step up to the last
query exactly once and in order (its ``strict_steps`` refuses a gap or a step out of order, so the episode would
error; ``memory.steps_seen`` counts what it consumed); the report shows each arm's sim-wait share next to its
serving share; a lead the server's chunks cannot carry is one fatal line; a lead >= replan a config error.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
STEPS, REPLAN, CHUNK = 24, 5, 10


def _eval(sp, run: Path, arm: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dynamem.cli", "eval", "--policy", "noop", "--arms", f"{arm}=noop", "--tasks",
         "PressButtonN", "--seeds", "3", "--horizon", str(STEPS), "--image-size", "64", "--cameras", "agentview",
         "--replan", str(REPLAN), "--video", "none", "--shard", "0/1", "--connect", sp.endpoint, "--namespace",
         sp.namespace, "--progress", "none", *extra, "-o", str(run)],
        capture_output=True, text=True, env=ENV, timeout=120, check=False)


def _record(run: Path) -> dict:
    lines = (run / "results" / "shard-0-of-1.jsonl").read_text().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


def test_lead_2_streams_every_step_and_waits_less_than_sync(server_factory, tmp_path):
    sp = server_factory("noop", "--arg", f"chunk_len={CHUNK}", "--memory", "dynamem")
    runs = {}
    for arm, lead in (("sync", 0), ("async", 2)):
        res = _eval(sp, tmp_path / arm, arm, "--lead", str(lead))
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
        runs[arm] = _record(tmp_path / arm)
    s, a = runs["sync"], runs["async"]
    assert (s["lead"], a["lead"]) == (0, 2) and s["replan"] == a["replan"] == REPLAN
    assert s["steps"] == a["steps"] == STEPS and s["truncated"] and a["truncated"]  # the noop never succeeds
    # sync asks at steps 0, 5, ..., 20 and waits each time; async asks at 0, then 3, 8, 13, 18 (lead 2 before
    # each chunk is due) and waits only for the first chunk, which cannot be asked for early
    assert s["queries"] == a["queries"] == 5
    assert s["sim_wait_share"] == round(5 / STEPS, 4)
    assert a["sim_wait_share"] == round(1 / STEPS, 4)
    # the memory's last reply is at the last query's step; it consumed every step up to it once, in order
    assert s["memory"]["step"] == 20 and a["memory"]["step"] == 18
    for r in (s, a):
        assert r["memory"]["bank"] == "dynamem"
        assert r["memory"]["steps_seen"] == r["memory"]["step"] + 1, r["memory"]

    from dynamem.sim_eval.report import write_report

    write_report([tmp_path / "sync", tmp_path / "async"], tmp_path / "report", videos=False)
    overall = json.loads((tmp_path / "report" / "summary.json").read_text())["overall"]
    assert overall["sync"]["sim_wait_share"] == pytest.approx(5 / STEPS, abs=1e-4)
    assert overall["async"]["sim_wait_share"] == pytest.approx(1 / STEPS, abs=1e-4)
    assert overall["async"]["lead"] == [2] and overall["async"]["serving_share_of_step"] is not None
    html = (tmp_path / "report" / "report.html").read_text()
    assert "the sim waited for the server on 4.2% of steps" in html  # async: 1 of 24
    assert "sim waited (share of steps)" in html  # the per-arm table

    # chunks of 10 cannot carry replan 9 + lead 2: one fatal line with the fix, before any episode
    res = _eval(sp, tmp_path / "short", "async", "--lead", "2", "--replan", "9")
    assert res.returncode == 3, res.stdout[-2000:] + res.stderr[-2000:]
    assert "needs chunks of >= replan + lead = 11 actions" in res.stderr and "--lead 0" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "short" / "results" / "shard-0-of-1.jsonl").exists()
    # a Ray worker (the same code in-process, no Ray needed) answers with that line as a fatal outcome
    from dynamem.sim_eval.ray_eval import _WORKERS, run_item

    plan = json.loads((tmp_path / "short" / "run.json").read_text())
    plan["connect"] = {"*": [sp.endpoint]}
    out = run_item(json.dumps(plan), "PressButtonN", 3, "async", False)
    assert set(out) == {"fatal"} and "replan + lead = 11" in out["fatal"] and not _WORKERS


@pytest.mark.parametrize("lead", ["5", "-1"])
def test_lead_outside_0_to_replan_is_a_config_error(lead, tmp_path):
    from dynamem.sim_eval.eval_cli import eval_config

    from dynamem.cli import build_parser
    from dynamem.config import ConfigError

    args = build_parser().parse_args(["eval", "--policy", "p", "--tasks", "PickPlace", "--seeds", "1",
                                      "--replan", "5", "--lead", lead, "-o", str(tmp_path)])
    with pytest.raises(ConfigError, match=rf"lead must be 0 \(sync\) or 1\.\.replan-1 .*got lead {lead} with "
                                          "replan 5"):
        eval_config(args)
    toml = tmp_path / "e.toml"
    toml.write_text('[eval]\ntasks = ["PickPlace"]\nseeds = "1"\npolicy = "p"\nlead = 2\n')
    cfg = eval_config(build_parser().parse_args(["eval", "--config", str(toml)]))
    assert cfg.rollout().lead == 2 and cfg.rollout().to_json()["lead"] == 2
