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
from _eval_helpers import StdoutLines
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
    # a finished file is left untouched by a re-run (its mtime dates the caches `dynamem study` built from it)
    before = (out.stat().st_mtime_ns, out.read_bytes())
    s3 = collect(_cfg(out, 3))
    assert s3["new"] == 0 and s3["demos"] == 3
    assert (out.stat().st_mtime_ns, out.read_bytes()) == before
    # same file, different options: refused with a message saying what to do
    with pytest.raises(ValueError, match="same task and options"):
        collect(CollectConfig(task="PickPlace", episodes=4, out=str(out), image_size=64, cameras=CAMS,
                              progress=False))
    # the file records the expert that wrote it; appending to demos of another expert (or of an unrecorded one,
    # written before experts were recorded) is refused instead of mixing them
    with h5py.File(out, "r") as f:
        assert json.loads(f["data"].attrs["expert"]) == {"class": "PickPlaceExpert", "yaw_offset": 1.570796}
    with h5py.File(out, "a") as f:
        del f["data"].attrs["expert"]
    with pytest.raises(ValueError, match="another expert .not recorded: written before 45d11f2"):
        collect(_cfg(out, 4))
    # an unrecorded file of a task whose expert did not change (BinFill always grasped at HOME_YAW) is the same expert
    from dynamem.sim_eval.collect import expert_info, expert_of_file

    assert expert_of_file("BinFill", None) == expert_info("BinFill")
    assert expert_of_file("PickPlace", None) != expert_info("PickPlace")


def _synthetic_episode(seed, T=40, img=32):
    from dynamem.sim_eval.collect import ExpertEpisode
    from dynamem.sim_eval.scoring import EpisodeScore

    rng = np.random.default_rng(seed)
    ep = ExpertEpisode(seed=seed, score=EpisodeScore(2, 2, (5, 20), False), steps=T, instruction="x",
                       stage_names=("a", "b"))
    ep.obs = {"observation/image": list(rng.integers(0, 255, (T, img, img, 3), dtype=np.uint8))}
    ep.actions, ep.states = list(np.zeros((T, 7), np.float32)), list(np.zeros((T, 20)))
    ep.rewards, ep.stage, ep.fail = [0.0] * T, [0] * T, [False] * T
    ep.stage_flags = list(np.zeros((T, 2), bool))
    return ep


def test_incomplete_demo_is_dropped_on_open_and_reappended_from_its_part(tmp_path):
    from dynamem.sim_eval.collect import DemoFile, write_part_file

    out = tmp_path / "demos.h5"
    parts = tmp_path / "demos.h5.parts"
    parts.mkdir()
    cfg = CollectConfig(task="PickPlace", episodes=10, out=str(out), image_size=32, cameras=CAMS)
    df = DemoFile(out, cfg)
    write_part_file(parts / "seed_0.h5", _synthetic_episode(0))
    assert df.append_part(parts / "seed_0.h5") and not (parts / "seed_0.h5").exists()
    # what an append killed before `complete` leaves: a half-copied demo, its part file still on disk
    write_part_file(parts / "seed_1.h5", _synthetic_episode(1))
    with h5py.File(out, "a") as f:
        g = f["data"].create_group("demo_1")
        g.create_dataset("actions", data=np.zeros((3, 7), np.float32))
        g.attrs["seed"] = 1
    with DemoReader(out) as r:
        assert r.names == ["demo_0"]  # readers never see it
    df = DemoFile(out, cfg)
    assert df.dropped == ["demo_1"] and df.count == 1 and df.done_seeds == {0}
    assert df.append_part(parts / "seed_1.h5")
    with DemoReader(out) as r:
        assert [d.seed for d in r] == [0, 1]
        assert all(len(d) == 40 for d in r)
    # a part file whose seed is already in the file is discarded, not duplicated
    write_part_file(parts / "seed_1.h5", _synthetic_episode(1))
    assert not df.append_part(parts / "seed_1.h5")
    with DemoReader(out) as r:
        assert len(r) == 2


@pytest.mark.slow
def test_sigkill_during_collect_leaves_finished_demos_valid(tmp_path):
    out = tmp_path / "demos.h5"
    cmd = [sys.executable, "-m", "dynamem.sim_eval.cli", "collect", "PickPlace", "--episodes", "5",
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
    _wait_group_gone(proc.pid, timeout_s=30)
    with DemoReader(out) as r:
        killed = list(r)
    assert len(killed) >= 2
    for d in killed:
        _check_demo_valid(d)
    # resuming finishes the job without redoing or duplicating any seed
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=200, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    with DemoReader(out) as r:
        seeds = [d.seed for d in r]
        for d in r:
            _check_demo_valid(d)
    assert len(seeds) == len(set(seeds)) == 5 == summary["demos"]
    assert {d.seed for d in killed} <= set(seeds)


def _wait_group_gone(pgid: int, timeout_s: float) -> None:
    """Until no process of the group is left (SIGKILL'd workers are reaped by init), with a deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        assert time.monotonic() < deadline, "collect workers outlived SIGKILL"
        time.sleep(0.05)


_APPENDER = r'''
import sys
from pathlib import Path
import numpy as np
from dynamem.sim_eval.collect import CollectConfig, DemoFile, ExpertEpisode, write_part_file
from dynamem.sim_eval.scoring import EpisodeScore

out = Path(sys.argv[1])
cfg = CollectConfig(task="PickPlace", episodes=10**6, out=str(out), image_size=32, cameras=("agentview",))
df = DemoFile(out, cfg)
seed = max(df.done_seeds | {0}) + 1
rng = np.random.default_rng(seed)
while True:  # append synthetic demos as fast as possible until killed
    T = 60
    ep = ExpertEpisode(seed=seed, score=EpisodeScore(2, 2, (5, 20), False), steps=T, instruction="x",
                       stage_names=("a", "b"))
    ep.obs = {"observation/image": list(rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8))}
    ep.actions, ep.states = list(np.zeros((T, 7), np.float32)), list(np.zeros((T, 20)))
    ep.rewards, ep.stage, ep.fail = [0.0] * T, [0] * T, [False] * T
    ep.stage_flags = list(np.zeros((T, 2), bool))
    part = Path(str(out) + ".parts") / f"seed_{seed}.h5"
    part.parent.mkdir(exist_ok=True)
    write_part_file(part, ep)
    df.append_part(part)
    print("appended", seed, flush=True)  # the test kills at some point after the k-th of these
    seed += 1
'''


_READER = r"""
import sys, time, h5py
with h5py.File(sys.argv[1], "r"):       # HDF5's file lock, as any reader of the file holds it
    print("open", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def test_a_reader_holding_the_demo_file_delays_the_append_instead_of_killing_it(tmp_path, capfd):
    """A process reading the main file (HDF5 file lock) made the collector's next append fail at once and the
    collection die (found by the SIGKILL test's own reader): the write now waits for the reader to close it, and
    past its wait it says what to do."""
    from dynamem.sim_eval import collect as col

    path = tmp_path / "demos.h5"
    with h5py.File(path, "w") as f:
        f.create_group("data")
    df = object.__new__(col.DemoFile)       # only the open: no task or expert needed
    df.path, df._h5py = path, h5py
    for hold, wait, ok in ((1.5, 30.0, True), (30.0, 1.0, False)):
        reader = subprocess.Popen([sys.executable, "-c", _READER, str(path), str(hold)], stdout=subprocess.PIPE,
                                  text=True)
        try:
            assert reader.stdout is not None and reader.stdout.readline().strip() == "open"
            t0 = time.monotonic()
            if ok:
                with df._open(wait_s=wait) as f:
                    f["data"].attrs["x"] = 1
                assert time.monotonic() - t0 > 0.5       # it did wait for the reader
                assert "is open in another process; waiting" in capfd.readouterr().err
            else:
                with pytest.raises(BlockingIOError, match="stayed locked by another process for 1 s; close what "
                                                          "reads it and run the same command again"):
                    df._open(wait_s=wait)
        finally:
            reader.kill()
            reader.wait(timeout=30)
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["x"] == 1


def test_sigkill_during_appends_never_corrupts_the_file(tmp_path):
    """The parent's append path (copy, flush, mark complete) killed at random moments, several times."""
    out = tmp_path / "main.h5"
    cfg = CollectConfig(task="PickPlace", episodes=10**6, out=str(out), image_size=32, cameras=("agentview",))
    rng = np.random.default_rng(0)
    total_dropped = 0
    for _ in range(6):
        proc = subprocess.Popen([sys.executable, "-c", _APPENDER, str(out)], stdout=subprocess.PIPE, text=True)
        lines = StdoutLines(proc)
        for _ in range(int(rng.integers(2, 4))):  # wait (with a deadline) for k appends, then kill mid-cycle
            assert lines.get(timeout=60).startswith("appended")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        from dynamem.sim_eval.collect import DemoFile

        df = DemoFile(out, cfg)  # drops an interrupted append
        total_dropped += len(df.dropped)
        for part in sorted((tmp_path / "main.h5.parts").glob("seed_*.h5")):
            df.append_part(part)  # the demo being appended is still in its part file
        with DemoReader(out) as r:
            seeds = [d.seed for d in r]
            for d in r:
                assert d.actions.shape == (60, 7) and d.obs["observation/image"].shape == (60, 32, 32, 3)
        assert len(seeds) == len(set(seeds)) == df.count
    assert df.count > 6


def test_the_relabel_compares_with_the_expert_that_wrote_the_file(tmp_path):
    """PickPlace marks no memory-critical step: its memoryless expert is its expert. Judged against another
    expert's record (yaw offset 0, the grasp of the experts before 45d11f2; or no record, which means that expert
    for PickPlace), the same demo differs on its wrist at nearly every step: the relabel must use the recorded one."""
    from dynamem.memvla.relabel import relabel_file
    from dynamem.sim_eval.collect import recorded_expert

    out = tmp_path / "demos.h5"
    collect(_cfg(out, 1))
    assert relabel_file(out)["marked"] == 0
    with h5py.File(out, "a") as f:
        f["data"].attrs["expert"] = json.dumps({"class": "PickPlaceExpert", "yaw_offset": 0.0})
    r = relabel_file(out)
    assert r["marked"] > r["steps"] // 2, r
    with h5py.File(out, "a") as f:
        del f["data"].attrs["expert"]
    assert relabel_file(out)["marked"] == r["marked"]
    assert recorded_expert("PutBackBlock", None).yaw_offset == 0.0
    assert recorded_expert("BinFill", None).yaw_offset == pytest.approx(np.pi / 2)
    with pytest.raises(ValueError, match="written by PickPlaceExpert"):
        recorded_expert("BinFill", json.dumps({"class": "PickPlaceExpert", "yaw_offset": 0.0}))
