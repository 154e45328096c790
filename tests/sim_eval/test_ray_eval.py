"""`dynamem eval --ray`: work items as Ray tasks on a real local Ray instance (``--ray local --ray-cpus 2``), real
embedded `dynamem serve scripted` servers over Zenoh on 127.0.0.1, real robosuite (64 px, one camera, 30 steps).

- the same plan gives the same results as the local-process run (``--shards 2``, the server embedded in the
  driver) with the server as a Ray actor (``--ray-serve``): every deterministic field of every record, and the
  same videos (written by the driver from the bytes the workers return); ``--resume`` then has nothing to do;
- a Ray worker that is SIGKILLed mid-episode (by itself, on the first attempt of one item: ``DYNAMEM_RAY_FAULT``)
  is retried by Ray: every item is recorded exactly once, the killed one by another process (the server embedded
  in the driver, reached by the workers on loopback);
- the fast checks: the flags' rules, the fault hook's once-only marker, ``--ray-connect``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _eval_helpers import procs_mentioning
from dynamem.sim_eval.eval_cli import EvalConfig, build_plan
from dynamem.sim_eval.ray_eval import FAULT_ENV, _fault_step, _worker_plan

ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
SEEDS = "0-2"
PLAN = ["--serve", "scripted", "--policy", "scripted", "--tasks", "PickPlace", "--seeds", SEEDS, "--horizon", "30",
        "--image-size", "64", "--cameras", "agentview", "--progress", "none"]
# the fields of a record that the plan alone decides (not timing, ids, pids, dates)
DETERMINISTIC = ("arm", "policy", "task", "seed", "instruction", "stage_names", "stages_completed", "num_stages",
                 "completion_steps", "csr", "tsr", "success", "failed", "fail_step", "terminated", "truncated",
                 "steps", "horizon", "queries", "options", "memory")


def _eval(*args: str, run: Path, env: dict | None = None, timeout: int = 300,
          plan: list[str] = PLAN) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "eval", *plan, "--namespace", f"r{os.getpid()}",
                          *args, "-o", str(run)], capture_output=True, text=True, env=env or ENV, timeout=timeout,
                         check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def _records(run: Path) -> list[dict]:
    from dynamem.sim_eval.results import read_run

    return [r for _, r in read_run(run)]


def _by_key(recs: list[dict]) -> dict:
    return {(r["arm"], r["task"], r["seed"]): {k: r.get(k) for k in DETERMINISTIC} for r in recs}


def _frames(path: Path) -> int:
    import imageio.v2 as imageio

    with imageio.get_reader(path) as r:
        return sum(1 for _ in r)


def _descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (children, their children, ...)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return out


def _ray_or_skip():
    pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")
    pytest.importorskip("ray", reason="needs the ray extra: pip install 'dynamem[ray]'")


@pytest.mark.slow
def test_ray_run_equals_the_local_process_run(tmp_path):
    _ray_or_skip()
    local, ray = tmp_path / "local", tmp_path / "ray"
    _eval("--shards", "2", "--video", "all", run=local)
    res = _eval("--ray", "local", "--ray-cpus", "2", "--ray-serve", "--video", "all", run=ray)
    assert "3 to run" in res.stdout and "ray server 'scripted' (scripted) on tcp/127.0.0.1:" in res.stdout
    a, b = _records(local), _records(ray)
    assert len(a) == len(b) == 3
    assert _by_key(a) == _by_key(b)
    assert {r["shard"] for r in b} == {"0/1"} and all(r["worker"]["pid"] != 0 for r in b)
    # the driver wrote the videos from the workers' bytes: the same files, one frame per step plus the last
    va = sorted(p.relative_to(local) for p in (local / "videos").rglob("*.mp4"))
    vb = sorted(p.relative_to(ray) for p in (ray / "videos").rglob("*.mp4"))
    assert va == vb and len(vb) == 3
    for r in b:
        assert r["video"] and _frames(ray / r["video"]) == r["steps"] + 1
    assert json.loads((ray / "run.json").read_text())["seeds"] == [0, 1, 2]
    # --resume: every item is recorded, so nothing runs (Ray is not even started) and nothing changes
    before = (ray / "results" / "shard-0-of-1.jsonl").read_bytes()
    again = _eval("--ray", "local", "--ray-cpus", "2", "--video", "all", "--resume", run=ray)
    assert "3 already recorded, 0 to run" in again.stdout
    assert (ray / "results" / "shard-0-of-1.jsonl").read_bytes() == before


@pytest.mark.slow
def test_a_ray_worker_killed_mid_episode_loses_and_doubles_nothing(tmp_path):
    _ray_or_skip()
    run, marker = tmp_path / "run", tmp_path / "killed"
    env = {**ENV, FAULT_ENV: f"kill:PickPlace:1:scripted:10:{marker}"}
    _eval("--ray", "local", "--ray-cpus", "2", "--video", "none", run=run, env=env)
    assert marker.exists()  # the first attempt of seed 1 killed its worker at step 10
    killed = int(marker.read_text())
    recs = _records(run)
    keys = [(r["arm"], r["task"], r["seed"]) for r in recs]
    assert sorted(keys) == [("scripted", "PickPlace", s) for s in (0, 1, 2)]  # each item exactly once
    again = next(r for r in recs if r["seed"] == 1)
    assert again["worker"]["pid"] != killed and again["steps"] == 30  # a whole episode, from its start
    assert not (run / "logs" / "errors-0-of-1.jsonl").exists()  # a worker death is retried, not an error


def test_fault_hook_fires_once_and_only_for_its_item(tmp_path, monkeypatch):
    marker = tmp_path / "m"
    monkeypatch.setenv(FAULT_ENV, f"kill:PickPlace:1:memory:7:{marker}")
    assert _fault_step("PickPlace", 2, "memory") is None and not marker.exists()
    assert _fault_step("PickPlace", 1, "memory") == 7 and int(marker.read_text()) == os.getpid()
    assert _fault_step("PickPlace", 1, "memory") is None  # the retry runs normally
    monkeypatch.delenv(FAULT_ENV)
    assert _fault_step("PickPlace", 1, "memory") is None


def test_ray_flags(tmp_path):
    with pytest.raises(ValueError, match="--shards N is for local worker processes"):
        EvalConfig(tasks=("PickPlace",), policy="p", ray="local", shards=2)
    with pytest.raises(ValueError, match="give --ray and --serve"):
        EvalConfig(tasks=("PickPlace",), policy="p", ray="local", ray_serve=1.0)
    with pytest.raises(ValueError, match="go with --ray"):
        EvalConfig(tasks=("PickPlace",), policy="p", ray_connect=("tcp/10.0.0.1:7447",))
    cfg = EvalConfig(tasks=("PickPlace",), policy="p", seeds="0-3", ray="auto", connect=("tcp/127.0.0.1:7000",),
                     ray_connect=("tcp/10.0.0.1:7447",))
    plan = build_plan(cfg)
    assert plan.endpoints_for("p") == ("tcp/127.0.0.1:7000",)
    assert _worker_plan(plan, cfg.ray_connect).endpoints_for("p") == ("tcp/10.0.0.1:7447",)
    assert _worker_plan(plan, cfg.ray_connect).identity() == plan.identity()  # where, not what
    # the TOML keys are the flags with "_"
    conf = tmp_path / "eval.toml"
    conf.write_text('[eval]\ntasks = ["PickPlace"]\npolicy = "p"\nseeds = "0-1"\nray = "local"\nray_cpus = 2\n'
                    'ray_retries = 1\noutput = "x"\n')
    import argparse

    from dynamem.sim_eval.eval_cli import add_eval_parser, eval_config

    ap = argparse.ArgumentParser()
    add_eval_parser(ap.add_subparsers())
    got = eval_config(ap.parse_args(["eval", "--config", str(conf)]))
    assert (got.ray, got.ray_cpus, got.ray_retries) == ("local", 2, 1)
    bare = eval_config(ap.parse_args(["eval", "--config", str(conf), "--ray", "--serve", "scripted", "--ray-serve"]))
    assert bare.ray == "default"  # --ray without a value: ray.init()'s own choice
    assert bare.ray_serve == 0.0 and bare.serve[0].backbone == "scripted"


@pytest.mark.slow
def test_kill9_of_the_ray_driver_then_resume_loses_and_redoes_nothing(tmp_path):
    """The driver is the only writer: killed (-9) after its first recorded episode, a ``--resume`` (here with local
    shards: the same plan and results) finishes the plan; nothing recorded before is rewritten or repeated. The
    embedded server goes with the driver (the kernel stops it)."""
    import time

    _ray_or_skip()
    run = tmp_path / "run"
    results = run / "results" / "shard-0-of-1.jsonl"
    plan = [a if a != SEEDS else "0-3" for a in PLAN]
    proc = subprocess.Popen([sys.executable, "-m", "dynamem.cli", "eval", *plan, "--namespace", f"k{os.getpid()}",
                             "--ray", "local", "--ray-cpus", "2", "--video", "none", "-o", str(run)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    try:
        deadline = time.monotonic() + 180
        while not (results.exists() and results.read_bytes().count(b"\n") >= 1):
            assert proc.poll() is None and time.monotonic() < deadline, "no episode recorded in time"
            time.sleep(0.2)
        ours = _descendants(proc.pid)
    finally:
        proc.kill()
        proc.wait(10)
    ns = f"--namespace k{os.getpid()}"
    deadline = time.monotonic() + 15
    while procs_mentioning(ns) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not procs_mentioning(ns), "the embedded server outlived its driver"
    before = results.read_bytes()
    done = [(r["task"], r["seed"]) for r in _records(run)]
    assert 1 <= len(done) < 4
    try:
        _eval("--shards", "2", "--video", "none", "--resume", run=run, plan=plan)
    finally:  # Ray's dashboard and runtime-env agents outlive a SIGKILLed driver by ~100 s: stop ours now
        for pid in ours:
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
    assert results.read_bytes().startswith(before)
    keys = sorted((r["task"], r["seed"]) for r in _records(run))
    assert keys == [("PickPlace", s) for s in range(4)]  # nothing lost, nothing doubled


def test_no_server_ends_the_ray_run_with_the_one_line_fix(tmp_path):
    """No server at --connect: the first Ray task says so, the driver prints the shard's one-line reason and fix
    (no remote traceback) and exits 3 without recording anything (about 9 s: a real local Ray instance)."""
    _ray_or_skip()
    from dynamem.client.launch import free_port

    port = free_port()
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "eval", "--policy", "scripted", "--tasks", "PickPlace",
                          "--seeds", "0-1", "--horizon", "10", "--image-size", "32", "--cameras", "agentview",
                          "--video", "none", "--progress", "none", "--ray", "local", "--ray-cpus", "1", "--connect",
                          f"tcp/127.0.0.1:{port}", "-o", str(tmp_path / "run")],
                         capture_output=True, text=True, env=ENV, timeout=120, check=False)
    assert res.returncode == 3, res.stdout[-2000:] + res.stderr[-2000:]
    line = f"no server for policy 'scripted' at tcp/127.0.0.1:{port}"
    assert line in res.stderr and "`dynamem serve scripted --listen" in res.stderr and "--serve scripted" in res.stderr
    assert "Traceback" not in res.stderr + res.stdout
    assert _records(tmp_path / "run") == []
