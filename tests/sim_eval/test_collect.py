"""dynamem collect: HDF5 round trip, resume, and a real SIGKILL in the middle of a collect."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from dynamem.sim_eval.collect import CollectConfig, collect
from dynamem.sim_eval.demos import DemoReader
from dynamem.sim_eval.scoring import score_flags

IMG = 48
CAMS = ("agentview",)


def _cfg(out, n, **kw):
    return CollectConfig(task="PickPlace", episodes=n, out=str(out), image_size=IMG, cameras=CAMS,
                         progress=False, **kw)


def _check_demo_valid(d, image_size=IMG):
    T = len(d)
    assert T > 0 and d.actions.shape == (T, 7) and d.actions.dtype == np.float32
    assert d.obs["observation/image"].shape == (T, image_size, image_size, 3)
    assert d.obs["observation/state"].shape == (T, 8)
    assert d.states.shape[0] == T and d.rewards.shape == (T,) and d.dones.shape == (T,)
    assert d.dones[-1] == 1 and d.dones[:-1].sum() == 0
    assert d.stage_flags.shape[0] == T and d.fail.shape == (T,) and d.stage.shape == (T,)
    s = score_flags(d.stage_flags, d.fail)
    assert s.success and s.completion_steps == d.stage_steps
    assert d.rewards.sum() == len(d.stage_names)
    assert d.attrs["complete"] and d.attrs["num_samples"] == T


def test_round_trip_and_resume(tmp_path):
    out = tmp_path / "demos.h5"
    s1 = collect(_cfg(out, 2))
    assert s1["demos"] == 2 and s1["new"] == 2
    with DemoReader(out) as r:
        assert r.env_name == "PickPlace"
        assert r.env_kwargs == {"image_size": IMG, "cameras": list(CAMS)}
        assert len(r) == 2
        demos = list(r)
    for d in demos:
        _check_demo_valid(d)
        assert d.instruction.startswith("pick up")
    assert sorted(d.seed for d in demos) == [0, 1]
    # obs[0] of the recorded demo is exactly what a fresh env shows for that seed
    from dynamem.sim_eval.tasks import make_task

    env = make_task("PickPlace", image_size=IMG, cameras=CAMS)
    try:
        obs, _ = env.reset(seed=demos[0].seed)
        assert np.array_equal(obs["observation/image"], demos[0].obs["observation/image"][0])
        assert np.allclose(env.sim_state(), demos[0].states[0])
    finally:
        env.close()
    # resume: asking for 3 adds exactly one new seed, nothing redone
    s2 = collect(_cfg(out, 3))
    assert s2["new"] == 1 and s2["demos"] == 3
    with DemoReader(out) as r:
        assert sorted(d.seed for d in r) == [0, 1, 2]
    # same file, different options: refused with a message saying what to do
    with pytest.raises(ValueError, match="same task and options"):
        collect(CollectConfig(task="PickPlace", episodes=4, out=str(out), image_size=64, cameras=CAMS,
                              progress=False))


def test_incomplete_demo_is_dropped_on_open(tmp_path):
    out = tmp_path / "demos.h5"
    collect(_cfg(out, 1))
    with h5py.File(out, "a") as f:  # what an interrupted append leaves: a demo without `complete`
        g = f["data"].create_group("demo_1")
        g.create_dataset("actions", data=np.zeros((3, 7), np.float32))
        g.attrs["seed"] = 99
    with DemoReader(out) as r:
        assert r.names == ["demo_0"]
    s = collect(_cfg(out, 2))
    assert s["dropped_incomplete"] == 1 and s["demos"] == 2
    with DemoReader(out) as r:
        assert sorted(d.seed for d in r) == [0, 1]


def test_sigkill_during_collect_leaves_finished_demos_valid(tmp_path):
    out = tmp_path / "demos.h5"
    cmd = [sys.executable, "-m", "dynamem.sim_eval.cli", "collect", "PickPlace", "--episodes", "8",
           "--workers", "2", "-o", str(out), "--image-size", str(IMG), "--cameras", *CAMS, "--no-progress"]
    env = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 150
        n = 0
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.3)
            try:
                with DemoReader(out) as r:
                    n = len(r)
            except (OSError, KeyError):
                n = 0
            if n >= 2:
                break
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert n >= 2, "collect produced no demo in time"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole job: parent and workers, mid-episode / mid-append
        proc.wait(10)
    time.sleep(0.5)
    with DemoReader(out) as r:
        killed = list(r)
    assert len(killed) >= 2
    for d in killed:
        _check_demo_valid(d)
    # resuming finishes the job without redoing or duplicating any seed
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=200)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    with DemoReader(out) as r:
        seeds = [d.seed for d in r]
        for d in r:
            _check_demo_valid(d)
    assert len(seeds) == len(set(seeds)) == 8 == summary["demos"]
    assert {d.seed for d in killed} <= set(seeds)
