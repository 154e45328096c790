"""`dynamem eval` against real servers (real processes, real Zenoh, real robosuite, 64 px, short horizons).

- 2 shards with an embedded scripted server + DynaMem, arms memory and zeroed, then the report (slow: about a
  minute on two loaded cores);
- kill -9 of a shard process mid-run, then ``--resume``: no episode lost, none redone, old lines untouched;
- Ctrl-C (SIGINT to the process group): exit 130 with one line and no traceback, nothing left running.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _eval_helpers import JsonLines, describe_procs, procs_mentioning, start_server

pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
SMALL = ["--image-size", "64", "--cameras", "agentview", "--task-option", "PressButtonN.n_presses=1"]


def _records(run: Path) -> list[dict]:
    from dynamem.sim_eval.results import read_results  # tolerates the torn last line of a file being written

    out = []
    for p in sorted((run / "results").glob("*.jsonl")):
        out += read_results(p)
    return out


@pytest.mark.slow
def test_two_shards_embedded_server_memory_and_zeroed_arms(tmp_path):
    run = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "dynamem.cli", "eval", "--serve", "scripted", "--serve-flags", "--memory dynamem",
         "--policy", "scripted", "--arms", "memory,zeroed", "--tasks", "PickPlace,PressButtonN", "--seeds", "7",
         "--shards", "2", *SMALL, "--namespace", f"t{os.getpid()}", "--report", "--progress", "none",
         "-o", str(run)], capture_output=True, text=True, env=ENV, timeout=240, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    recs = _records(run)
    assert sorted((r["arm"], r["task"]) for r in recs) == [
        ("memory", "PickPlace"), ("memory", "PressButtonN"), ("zeroed", "PickPlace"), ("zeroed", "PressButtonN")]
    assert {r["shard"] for r in recs} == {"0/2", "1/2"}  # both workers did work
    for r in recs:
        assert r["success"] and r["csr"] == 100.0 and r["tsr"] == 100.0, r  # the scripted expert
        assert r["steps"] <= r["horizon"] and r["queries"] == r["steps"]
        assert r["server"]["rtt_ms"] > 0 and r["server"]["infer_ms"] is not None
        assert r["memory"]["bank"]  # DynaMem info travelled with every reply
        assert r["memory"]["zeroed"] is (r["arm"] == "zeroed")  # the per-request zeroing switch reached DynaMem
        assert r["memory"]["writes"] >= 1 and r["memory"]["anchors"] >= 1
    # same seed, same expert: zeroing memory the expert does not read changes nothing
    by = {(r["arm"], r["task"]): r for r in recs}
    for task in ("PickPlace", "PressButtonN"):
        assert by[("memory", task)]["completion_steps"] == by[("zeroed", task)]["completion_steps"]
    assert "PickPlace" in res.stdout and "CSR" in res.stdout  # the summary table
    report = (run / "report" / "report.md").read_text()
    assert "## PressButtonN" in report and "| zeroed |" in report
    assert (run / "report" / "plots" / "memory.png").exists()
    mp4s = list((run / "report" / "videos").rglob("*-first-success.mp4"))
    assert len(mp4s) == 4 and all(p.stat().st_size > 1000 for p in mp4s)
    # an existing run is not overwritten silently
    again = subprocess.run([sys.executable, "-m", "dynamem.cli", "eval", "--policy", "scripted", "--arms",
                            "memory,zeroed", "--tasks", "PickPlace,PressButtonN", "--seeds", "7", *SMALL,
                            "-o", str(run)], capture_output=True, text=True, env=ENV, timeout=60,
                           check=False)
    assert again.returncode != 0 and "--resume" in again.stderr


def test_kill9_then_resume_loses_and_redoes_nothing(tmp_path):
    sp = start_server("scripted", "--workers", "2")
    run = tmp_path / "run"
    args = [sys.executable, "-m", "dynamem.cli", "eval", "--policy", "scripted", "--tasks", "PressButtonN",
            "--seeds", "100-104", "--horizon", "30", *SMALL, "--video", "none", "--shard", "0/1",
            "--connect", sp.endpoint, "--namespace", sp.namespace, "--progress", "jsonl", "-o", str(run)]
    try:
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=ENV)
        events = JsonLines(proc)
        for _ in range(2):
            events.wait_for(lambda ev: ev.get("event") == "episode", timeout_s=120)
        # the worker says when it begins an episode: kill it inside the third one
        events.wait_for(lambda ev: ev.get("event") == "begin", timeout_s=60)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
        shard_file = run / "results" / "shard-0-of-1.jsonl"
        before = shard_file.read_bytes()
        done_before = [(r["task"], r["seed"]) for r in _records(run)]
        assert 2 <= len(done_before) < 5

        res = subprocess.run([*args, "--resume"], capture_output=True, text=True, env=ENV, timeout=180,
                             check=False)
        assert res.returncode == 0, res.stderr[-3000:]
        start = next(json.loads(x) for x in res.stdout.splitlines() if x.startswith('{"event": "start"'))
        assert start["done"] == len(done_before) and start["todo"] == 5 - len(done_before)
    finally:
        sp.stop()
    after = shard_file.read_bytes()
    assert after.startswith(before)  # nothing rewritten
    keys = [(r["task"], r["seed"]) for r in _records(run)]
    assert sorted(keys) == [("PressButtonN", s) for s in range(100, 105)]  # nothing lost, nothing doubled
    assert keys[: len(done_before)] == done_before


def test_kill9_of_the_parent_stops_workers_and_servers_then_resume_completes(tmp_path):
    """kill -9 of `dynamem eval --shards 2` itself: its workers and embedded server go too (no orphan keeps
    recording behind a resumed run's back), and --resume finishes the plan with every episode exactly once."""
    run = tmp_path / "run"
    ns = f"k{os.getpid()}"
    args = [sys.executable, "-m", "dynamem.cli", "eval", "--serve", "scripted", "--policy", "scripted",
            "--tasks", "PressButtonN", "--seeds", "100-105", "--horizon", "30", *SMALL, "--video", "none",
            "--shards", "2", "--namespace", ns, "--progress", "none", "-o", str(run)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    deadline = time.monotonic() + 150
    while len(_records(run)) < 2 if (run / "results").is_dir() else True:
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    # SIGTERM from the kernel (dynamem.lifetime): workers exit at once, the embedded server (drain timeout 0)
    # within its shutdown bound; under 1 s here on an idle machine. The bound tells "stopped" from "orphaned" (an
    # orphan never exits), not how fast; on failure the survivors are named (a worker, the server, or a forked
    # copy of the parent itself, which is what a child stuck before exec looks like)
    deadline = time.monotonic() + 90
    while survivors := procs_mentioning(str(run)) + procs_mentioning(f"--namespace {ns}"):
        assert time.monotonic() < deadline, ("workers or the embedded server outlived their eval parent:\n"
                                             + describe_procs(survivors))
        time.sleep(0.2)
    before = {p.name: p.read_bytes() for p in (run / "results").glob("*.jsonl")}
    n_before = len(_records(run))
    res = subprocess.run([*args, "--resume"], capture_output=True, text=True, env=ENV, timeout=180, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    for name, data in before.items():
        assert (run / "results" / name).read_bytes().startswith(data)
    keys = [(r["task"], r["seed"]) for r in _records(run)]
    assert sorted(keys) == [("PressButtonN", s) for s in range(100, 106)] and n_before < 6


def test_ctrl_c_stops_everything_with_one_line_then_resume_completes(tmp_path):
    """Ctrl-C in the terminal (SIGINT to the whole process group: the eval, its workers and its embedded server):
    exit status 130, one line that says how to go on and no traceback, nothing left running, and the same command
    with --resume finishes the plan with every episode exactly once."""
    run = tmp_path / "run"
    ns = f"i{os.getpid()}"
    args = [sys.executable, "-m", "dynamem.cli", "eval", "--serve", "scripted", "--policy", "scripted",
            "--tasks", "PressButtonN", "--seeds", "100-104", "--horizon", "30", *SMALL, "--video", "none",
            "--shards", "2", "--namespace", ns, "--progress", "none", "-o", str(run)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True)
    deadline = time.monotonic() + 150
    while len(_records(run)) < 1 if (run / "results").is_dir() else True:
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert err.strip().splitlines()[-1] == "dynamem eval: interrupted; re-running the same command resumes it"
    deadline = time.monotonic() + 30
    while survivors := procs_mentioning(str(run)) + procs_mentioning(f"--namespace {ns}"):
        assert time.monotonic() < deadline, "outlived Ctrl-C:\n" + describe_procs(survivors)
        time.sleep(0.2)
    n_before = len(_records(run))
    res = subprocess.run([*args, "--resume"], capture_output=True, text=True, env=ENV, timeout=180, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    keys = [(r["task"], r["seed"]) for r in _records(run)]
    assert sorted(keys) == [("PressButtonN", s) for s in range(100, 105)] and 1 <= n_before < 5


def test_resume_widens_a_finished_run_to_more_seeds(tmp_path):
    """A finished run over seed 7 resumed with seeds 7-8 runs seed 8 only; its first record stays byte for byte;
    a seed list that drops a finished seed is refused."""
    run = tmp_path / "run"
    base = [sys.executable, "-m", "dynamem.cli", "eval", "--serve", "scripted", "--policy", "scripted",
            "--arms", "memory", "--tasks", "PressButtonN", *SMALL, "--namespace", f"w{os.getpid()}",
            "--progress", "none", "-o", str(run)]
    first = subprocess.run([*base, "--seeds", "7"], capture_output=True, text=True, env=ENV, timeout=180,
                           check=False)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
    before = {p.name: p.read_bytes() for p in (run / "results").glob("*.jsonl")}
    wide = subprocess.run([*base, "--seeds", "7-8", "--resume"], capture_output=True, text=True, env=ENV,
                          timeout=180, check=False)
    assert wide.returncode == 0, wide.stdout[-2000:] + wide.stderr[-2000:]
    recs = _records(run)
    assert sorted(r["seed"] for r in recs) == [7, 8]                       # seed 7 not redone
    after = {p.name: p.read_bytes() for p in (run / "results").glob("*.jsonl")}
    assert all(after[name].startswith(data) for name, data in before.items())
    assert json.loads((run / "run.json").read_text())["seeds"] == [7, 8]
    narrow = subprocess.run([*base, "--seeds", "8", "--resume"], capture_output=True, text=True, env=ENV,
                            timeout=60, check=False)
    assert narrow.returncode != 0 and "can only grow" in narrow.stderr
