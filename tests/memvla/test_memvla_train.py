"""`dynamem train`: a smoke run through the real verb, bit-for-bit resume, the control arm, and the checkpoint
loader's refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
st = pytest.importorskip("safetensors.torch")
pytest.importorskip("h5py")

from mvhelpers import make_dataset, train_cli


def _tensors(path):
    return st.load_file(str(path))


def test_train_verb_writes_checkpoint_log_and_curve(dataset, tmp_path):
    from dynamem.memvla.checkpoint import load_checkpoint

    demos, cache, _, _ = dataset
    out = tmp_path / "run"
    s = train_cli(demos, cache, out, "--steps", "4", "--batch-size", "4", "--dim", "32", "--log-every", "1",
                  "--checkpoint-every", "2", "--aux-progress", "0.5", "--aux-past", "0.5", "--warmup", "1",
                  "--upweight", "3")
    assert s["steps"] == 4 and s["episodes"] == 2 and s["samples"] == 360 and len(s["prompts"]) == 2
    rows = [json.loads(x) for x in (out / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2, 3]
    assert all(np.isfinite(r["loss"]) and r["progress"] is not None and r["past"] is not None for r in rows)
    assert all(r["rss_mib"] > 100 for r in rows)     # the process's resident size (torch alone is above 100 MiB)
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    net = load_checkpoint(out / "model.safetensors")
    assert net.cfg.prompts == tuple(s["prompts"]) and net.cfg.max_slots == 8 and net.cfg.dim == 32
    assert float(net.gate.detach().abs().max()) > 0                  # the memory gate moved off zero
    assert float(net.action_std.min()) > 0 and not torch.equal(net.state_mean, torch.zeros(8))


def test_resume_continues_bit_for_bit(dataset, tmp_path):
    from dynamem.memvla.train import TrainConfig, load_training_data, train

    demos, cache, _, _ = dataset
    data = load_training_data([demos], [cache])
    kw = {"demos": (demos,), "caches": (cache,), "batch_size": 3, "dim": 32, "warmup": 2, "checkpoint_every": 3,
              "history_dropout": 0.3, "slot_dropout": 0.2, "aux_progress": 0.2, "progress": False}
    train(TrainConfig(out=str(tmp_path / "a"), steps=6, **kw), data, log=lambda *_: None)
    train(TrainConfig(out=str(tmp_path / "b"), steps=3, **kw), data, log=lambda *_: None)
    s = train(TrainConfig(out=str(tmp_path / "b"), steps=6, **kw), data, log=lambda *_: None)
    assert s["resumed_from"] == 3
    a, b = _tensors(tmp_path / "a" / "model.safetensors"), _tensors(tmp_path / "b" / "model.safetensors")
    assert sorted(a) == sorted(b)
    assert all(torch.equal(a[k], b[k]) for k in a)
    la = (tmp_path / "a" / "loss.jsonl").read_text().splitlines()
    lb = (tmp_path / "b" / "loss.jsonl").read_text().splitlines()
    assert [json.loads(x)["loss"] for x in la] == [json.loads(x)["loss"] for x in lb]
    with pytest.raises(ValueError, match="another config"):
        train(TrainConfig(out=str(tmp_path / "b"), steps=7, **{**kw, "batch_size": 4}), data, log=lambda *_: None)


def test_a_run_that_loads_its_own_data_drops_the_raw_frames_and_trains_the_same(dataset, tmp_path, monkeypatch):
    """The loop reads the prepped frames only, so a run that loaded the demos itself frees the raw ones (half the
    image memory of a large study); the weights are bit for bit those of a run given the same data, whose frames
    stay (the caller may still read them)."""
    from dynamem.memvla import train as tr

    demos, cache, _, _ = dataset
    kw = {"demos": (demos,), "caches": (cache,), "steps": 4, "batch_size": 4, "dim": 32, "warmup": 1,
          "progress": False}
    given = tr.load_training_data([demos], [cache])
    tr.train(tr.TrainConfig(out=str(tmp_path / "given"), **kw), given, log=lambda *_: None)
    assert all(e.frames is not None and e.prepped is not None for e in given.episodes)
    loaded = []
    real_load = tr.load_training_data
    monkeypatch.setattr(tr, "load_training_data", lambda *a, **k: loaded.append(real_load(*a, **k)) or loaded[-1])
    tr.train(tr.TrainConfig(out=str(tmp_path / "own"), **kw), log=lambda *_: None)
    assert len(loaded) == 1 and all(e.frames is None and e.prepped is not None for e in loaded[0].episodes)
    a, b = _tensors(tmp_path / "given" / "model.safetensors"), _tensors(tmp_path / "own" / "model.safetensors")
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_streamed_frames_train_bit_for_bit_as_held_ones(dataset, tmp_path):
    """``stream_frames``: the loader holds no frame (each episode reads its steps from the demo file), each
    batch is prepped as it is read, and the weights and losses are bit for bit those of the run that held every
    prepped frame, through the pooling of prep_image (64 px demos to 32 px) and history/slot dropout."""
    from dynamem.memvla import train as tr

    demos, cache, _, _ = dataset
    streamed = tr.load_training_data([demos], [cache], stream_frames=True)
    held = tr.load_training_data([demos], [cache])
    assert all(isinstance(e.frames, tr.DemoFrames) for e in streamed.episodes)
    for s, h in zip(streamed.episodes, held.episodes):
        assert len(s.frames) == len(h.frames) and np.array_equal(s.frames[len(h.frames) - 1], h.frames[-1])
        assert np.array_equal(s.frames[2:5], h.frames[2:5])
        with pytest.raises(IndexError):
            s.frames[len(h.frames)]
        # no chunk cache: the default one per open dataset grew a five-task run by gigabytes
        assert s.frames._dataset().file.id.get_access_plist().get_cache()[2] == 0     # rdcc_nbytes
    kw = {"demos": (demos,), "caches": (cache,), "steps": 5, "batch_size": 6, "dim": 32, "warmup": 1,
          "image_size": 32, "history_dropout": 0.3, "slot_dropout": 0.2, "progress": False}
    tr.train(tr.TrainConfig(out=str(tmp_path / "held"), **kw), log=lambda *_: None)
    tr.train(tr.TrainConfig(out=str(tmp_path / "streamed"), stream_frames=True, **kw), log=lambda *_: None)
    a, b = _tensors(tmp_path / "held" / "model.safetensors"), _tensors(tmp_path / "streamed" / "model.safetensors")
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
    la = [json.loads(x)["loss"] for x in (tmp_path / "held" / "loss.jsonl").read_text().splitlines()]
    assert la == [json.loads(x)["loss"] for x in (tmp_path / "streamed" / "loss.jsonl").read_text().splitlines()]
    # a finished run is recognised whichever way its frames are read (stream_frames is not in the resume key)
    s = tr.train(tr.TrainConfig(out=str(tmp_path / "held"), stream_frames=True, **kw), log=lambda *_: None)
    assert s["steps_done"] == 5


def test_mapped_frames_train_bit_for_bit_as_held_ones(dataset, tmp_path):
    """``frames_cache``: the prepped frames come from one memory-mapped file per demo file, written once; two
    processes starting together build it once between them and train bit for bit the weights of the run that
    held its frames (history and slot dropout on); a demo file that changed gets its file rebuilt."""
    import shutil
    import subprocess
    import sys

    from dynamem.memvla import train as tr

    src, cache, _, _ = dataset
    demos = str(tmp_path / Path(src).name)       # a copy: this test touches the file's modification time
    shutil.copy(src, demos)
    # one thread everywhere: bitwise agreement needs equal torch threads, and the child processes would otherwise
    # take torch's default while this process has whatever earlier tests left
    kw = {"demos": (demos,), "caches": (cache,), "steps": 5, "batch_size": 6, "dim": 32, "warmup": 1,
          "image_size": 32, "history_dropout": 0.3, "slot_dropout": 0.2, "progress": False, "threads": 1}
    for arm in ("memory", "control"):
        tr.train(tr.TrainConfig(out=str(tmp_path / f"held-{arm}"), arm=arm, **kw), log=lambda *_: None)
    frames = tmp_path / "frames"
    child = ("import json, sys\n"
             "from dynamem.memvla.train import TrainConfig, train\n"
             "kw = json.loads(sys.argv[1])\n"
             "train(TrainConfig(**kw), log=lambda m: print(m, flush=True))\n")
    runs = [subprocess.Popen([sys.executable, "-c", child,
                              json.dumps({**kw, "demos": [demos], "caches": [cache], "out": str(tmp_path / arm),
                                          "arm": arm, "frames_cache": str(frames)})],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for arm in ("memory", "control")]
    outs = [r.communicate(timeout=300) for r in runs]
    assert [r.returncode for r in runs] == [0, 0], [e[-2000:] for _, e in outs]
    assert sum(o.count("frames cache: prepping") for o, _ in outs) == 1      # one builder, the other waited
    for arm in ("memory", "control"):        # whichever arm built the file, both train as held ones do
        a = _tensors(tmp_path / f"held-{arm}" / "model.safetensors")
        b = _tensors(tmp_path / arm / "model.safetensors")
        assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)
        la = [json.loads(x)["loss"] for x in (tmp_path / f"held-{arm}" / "loss.jsonl").read_text().splitlines()]
        assert la == [json.loads(x)["loss"] for x in (tmp_path / arm / "loss.jsonl").read_text().splitlines()]
    (npy,) = frames.glob("*.npy")
    data = tr.load_training_data([demos], [cache])
    total = sum(len(e.actions) for e in data.episodes)
    assert np.load(npy, mmap_mode="r").shape == (total, 3, 32, 32)
    # the episodes' frames are views of the mapped file, whose bytes are prep_image's output
    from dynamem.memvla.frames import map_prepped
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    net = MemVLANet(MemVLAConfig(prompts=data.prompts, state_dim=8, action_dim=7, dim=32, image_size=32))
    e = data.episodes[-1]
    views = map_prepped(demos, [(x.source[1], len(x.actions)) for x in data.episodes], net.prep_image, 32, frames,
                        log=lambda m: pytest.fail(f"rebuilt an up-to-date file: {m}"))
    assert torch.equal(torch.from_numpy(np.asarray(views[e.source[1]])),
                       net.prep_image(torch.from_numpy(np.asarray(e.frames))))
    # a changed demo file (a frame rewritten, demos appended, collected again) is never read from a stale file,
    # and a view mapped before the rebuild keeps the bytes it had
    import h5py

    before = np.array(views[e.source[1]][0])
    with h5py.File(demos, "a") as f:
        ds = f[f"data/{e.source[1]}/obs/observation/image"]
        ds[0] = 255 - ds[0]
    said: list[str] = []
    new = map_prepped(demos, [(x.source[1], len(x.actions)) for x in data.episodes], net.prep_image, 32, frames,
                      log=said.append)
    assert any("stale" in m for m in said) and any("prepping" in m for m in said)
    assert np.array_equal(views[e.source[1]][0], before) and not np.array_equal(new[e.source[1]][0], before)
    assert torch.equal(torch.from_numpy(np.asarray(new[e.source[1]][:1])),
                       net.prep_image(torch.from_numpy(255 - np.asarray(e.frames[:1]))))
    # a finished run is recognised whichever way its frames are read (frames_cache is not in the resume key)
    s = tr.train(tr.TrainConfig(out=str(tmp_path / "held-memory"), frames_cache=str(frames), **kw),
                 log=lambda *_: None)
    assert s["steps_done"] == 5


_SLOW_BUILDER = r"""
import sys, time
from pathlib import Path
from dynamem.memvla.frames import map_prepped
demos, folder, go, eps = sys.argv[1], sys.argv[2], Path(sys.argv[3]), eval(sys.argv[4])
def prep(x):
    time.sleep(0.5)              # a slow build: the other process must find the lock taken
    return x.permute(0, 3, 1, 2).float() / 255.0
print("ready", flush=True)
while not go.exists():
    time.sleep(0.01)
views = map_prepped(demos, eps, prep, 64, folder, log=lambda m: print(m, flush=True))
print("sum", float(sum(v.astype("float64").sum() for v in views.values())), flush=True)
"""


def test_two_processes_build_a_frames_file_once(dataset, tmp_path):
    """Two processes asking for the same file at the same moment: one builds it (slowly), the other says it is
    waiting, then maps the same bytes. A later call with another prep (a changed ``prep_image``) rebuilds it, and
    a killed builder's temporary file is removed by the next build."""
    import subprocess
    import sys

    from dynamem.memvla.frames import _base, map_prepped
    from dynamem.memvla.train import load_training_data

    demos, cache, _, _ = dataset
    data = load_training_data([demos], [cache], stream_frames=True)
    eps = [(e.source[1], len(e.actions)) for e in data.episodes]
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _SLOW_BUILDER, demos, str(tmp_path / "f"), str(go), repr(eps)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    go.touch()
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e[-2000:] for _, e in outs]
    text = [o for o, _ in outs]
    assert sum(t.count("prepping") for t in text) == 1 and sum(t.count("waiting for another") for t in text) == 1
    sums = {next(x for x in t.splitlines() if x.startswith("sum")) for t in text}
    assert len(sums) == 1
    # a killed builder's temporary file (SIGKILL: no cleanup ran) goes with the next build
    left = tmp_path / "f" / f".{_base(Path(demos), 64)}.4242.part.npy"
    left.write_bytes(b"\0" * 1000)
    said: list[str] = []
    map_prepped(demos, eps, lambda x: x.permute(0, 3, 1, 2).float() / 127.0, 64, tmp_path / "f", log=said.append)
    assert any("does not hold what prep_image makes" in m for m in said) and any("prepping" in m for m in said)
    assert not left.exists()


def test_a_killed_frames_build_leaves_nothing_a_later_run_trusts(dataset, tmp_path, monkeypatch):
    """The data file is renamed into place only once complete, and its sidecar only after it: a builder that
    dies halfway leaves no sidecar, and the next call builds the file again. A disk without room for the file
    and a demo whose length differs from the training data's are refused with what to do."""
    from dynamem.memvla import frames as fr
    from dynamem.memvla.train import load_training_data

    demos, cache, _, _ = dataset
    data = load_training_data([demos], [cache], stream_frames=True)
    eps = [(e.source[1], len(e.actions)) for e in data.episodes]
    calls = {"n": 0}

    def dying(x):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return x.permute(0, 3, 1, 2).float() / 255.0

    with pytest.raises(KeyboardInterrupt):
        fr.map_prepped(demos, eps, dying, 64, tmp_path, log=lambda *_: None)
    assert not list(tmp_path.glob("*.json")) and not list(tmp_path.glob("*.npy"))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part.npy")]
    said: list[str] = []
    views = fr.map_prepped(demos, eps, lambda x: x.permute(0, 3, 1, 2).float() / 255.0, 64, tmp_path,
                           log=said.append)
    assert len(said) == 1 and "prepping" in said[0]
    assert [len(views[n]) for n, _ in eps] == [t for _, t in eps]
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    with monkeypatch.context() as m:        # a full disk: refused before anything is written
        m.setattr(fr.shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 1000, 1000))
        with pytest.raises(OSError, match=r"take 16.9 MiB and .* has 0.0 MiB free; make that much room there or give --frames-cache"):
            fr.map_prepped(demos, eps, lambda x: x.float(), 64, tmp_path / "full", log=lambda *_: None)
    assert not list((tmp_path / "full").glob("*.npy"))
    with pytest.raises(ValueError, match="frames, the training data"):
        fr.map_prepped(demos, [(eps[0][0], eps[0][1] + 1)], lambda x: x.float(), 64, tmp_path / "other",
                       log=lambda *_: None)


def test_the_loader_keeps_nothing_it_read_once_it_returns(dataset):
    """In a fresh process (the first import of the task suite happens inside the loader), no cache episode it read
    outlives the call: PyOpenGL keeps the traceback of an import error it caught, which kept the loader's frame,
    and with it every cache's per-version bank states (628 MiB on 160 PressButtonN demos), alive for good."""
    import subprocess
    import sys

    demos, cache, _, _ = dataset
    code = ("import gc, sys\n"
            "from dynamem.memvla.train import load_training_data\n"
            "assert 'dynamem.sim_eval.tasks' not in sys.modules\n"
            f"data = load_training_data([{demos!r}], [{cache!r}])\n"
            "assert 'dynamem.sim_eval.tasks' in sys.modules\n"
            "gc.collect()\n"
            "print(len(data.episodes), sum(type(o).__name__ == 'EpisodeCache' for o in gc.get_objects()))\n")
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == [str(_demo_count(demos)), "0"]


def _with_scene_keys(src: str, tmp_path) -> str:
    """A copy of the fixture's demo file with two ``privileged/*`` keys per step (random: what they hold does not
    matter here), under the same file name, which the cache's episode names carry."""
    import shutil

    import h5py

    demos = str(tmp_path / Path(src).name)
    shutil.copy(src, demos)
    g = np.random.default_rng(0)
    with h5py.File(demos, "a") as f:
        for name in f["data"]:
            T = f["data"][name]["actions"].shape[0]
            f["data"][name].create_dataset("obs/privileged/button_pos", data=g.standard_normal((T, 3)))
            f["data"][name].create_dataset("obs/privileged/button_q", data=g.standard_normal((T, 1)))
    return demos


def test_the_loader_builds_the_scene_with_a_given_layout(dataset, tmp_path):
    """A checkpoint trained on more tasks than a demo file holds (``scripts/memvla_heads.py`` on one task's demos)
    reads the scene in its own layout: the demos' keys in their columns, the other tasks' keys absent (zeros,
    presence flag 0); a demo key the layout lacks is refused by name."""
    from dynamem.memvla.scene import scene_dim
    from dynamem.memvla.train import load_training_data

    src, cache, _, _ = dataset
    demos = _with_scene_keys(src, tmp_path)
    own = load_training_data([demos], [cache])
    assert [k for k, _ in own.scene_keys] == ["privileged/button_pos", "privileged/button_q"]
    wider = (*own.scene_keys, ("privileged/zz_other_pos", 3))
    data = load_training_data([demos], [cache], layout=wider)
    assert data.scene_keys == wider
    n = scene_dim(own.scene_keys)
    for a, b in zip(own.episodes, data.episodes):
        assert b.scene.shape == (len(b.actions), n + scene_dim(wider[-1:]))
        assert np.array_equal(b.scene[:, :n], a.scene) and not b.scene[:, n:].any()
    missing = own.scene_keys[0][0]
    with pytest.raises(ValueError, match=f"scene key '{missing}'.*not in the given layout"):
        load_training_data([demos], [cache], layout=own.scene_keys[1:])


def test_train_verb_trains_heads_that_read_the_previous_action(dataset, tmp_path):
    """``dynamem train --head-scene --head-prev-action``: the checkpoint's memory heads read the scene, the proprio
    and the previous action (their first layer's width says so), and their decision moves with the previous
    action; the option is refused without ``--head-scene``."""
    from dynamem.memvla.checkpoint import load_checkpoint
    from dynamem.memvla.model import prepare_batch
    from dynamem.memvla.train import load_training_data, sample_obs

    src, cache, _, _ = dataset
    demos = _with_scene_keys(src, tmp_path)
    flags = ("--steps", "6", "--inject", "belief", "--aux-task", "1", "--aux-stage", "1", "--batch-size", "4",
             "--dim", "32", "--warmup", "1", "--lr", "3e-2", "--gate-scale", "10")
    out = tmp_path / "hp"
    train_cli(demos, cache, out, *flags, "--head-scene", "--head-prev-action")
    net = load_checkpoint(out / "model.safetensors").eval()
    assert net.cfg.head_prev_action and net.cfg.head_scene
    assert net.head_now[0].in_features == net.cfg.scene_dim + net.cfg.state_dim + net.cfg.action_dim
    ep = load_training_data([demos], [cache]).episodes[1]
    b = prepare_batch([sample_obs(ep, t, False) for t in (40, 80, 120)], net.cfg, use_memory=True)
    with torch.no_grad():
        s1 = net.decision(b.prompt, b.latents, b.mask, b.times, None, b.scene, b.state, b.prev_action)[1]
        s2 = net.decision(b.prompt, b.latents, b.mask, b.times, None, b.scene, b.state, -b.prev_action - 1)[1]
    assert not torch.equal(s1, s2)
    with pytest.raises(Exception, match="head_prev_action needs head_scene"):
        train_cli(demos, cache, tmp_path / "bad", *flags, "--head-prev-action")


def _demo_count(demos) -> int:
    from dynamem.sim_eval.demos import DemoReader

    with DemoReader(demos) as r:
        return len(r)


def test_rerun_of_a_finished_run_loads_no_data(dataset, tmp_path):
    """A study re-run passes finished runs again: it must return at once, not load every demo first."""
    from dynamem.memvla.train import TrainConfig, train

    demos, cache, _, _ = dataset
    kw = {"caches": (cache,), "batch_size": 3, "dim": 32, "warmup": 1, "checkpoint_every": 2, "progress": False}
    out = tmp_path / "run"
    first = train(TrainConfig(out=str(out), demos=(demos,), steps=4, **kw), log=lambda *_: None)
    model = (out / "model.safetensors").read_bytes()
    cfg = TrainConfig(out=str(out), demos=(demos,), steps=4, **kw)
    hidden = tmp_path / "hidden.h5"
    Path(demos).rename(hidden)          # loading the demos would now raise: the finished run must not try
    try:
        s = train(cfg, log=lambda *_: None)
        assert s["steps_done"] == 4 and s["samples"] == first["samples"] and s["prompts"] == first["prompts"]
        assert (out / "model.safetensors").read_bytes() == model
        with pytest.raises((OSError, ValueError)):      # more steps: it loads the data, and fails here
            train(TrainConfig(out=str(out), demos=(demos,), steps=6, **kw), log=lambda *_: None)
    finally:
        hidden.rename(demos)


def test_control_arm_never_sees_memory(dataset, tmp_path, monkeypatch):
    from dynamem.memvla import train as tr

    demos, cache, _, _ = dataset
    seen = []
    orig = tr.sample_inputs

    def spy(ep, t, zeroed):
        o = orig(ep, t, zeroed)
        seen.append((bool(o["memory/mask"].any()), bool(o["memory/pooled"].any())))
        return o

    monkeypatch.setattr(tr, "sample_inputs", spy)
    data = tr.load_training_data([demos], [cache])
    s = tr.train(tr.TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path / "c"), arm="control", steps=3,
                                batch_size=8, dim=32, aux_progress=1.0, progress=False), data, log=lambda *_: None)
    assert len(seen) == 24 and not any(m or x for m, x in seen)
    assert s["final"]["progress"] is None                   # no memory: the memory heads get no loss
    seen.clear()
    tr.train(tr.TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path / "m"), steps=3, batch_size=8,
                            dim=32, progress=False), data, log=lambda *_: None)
    assert any(m for m, _ in seen)


def test_prev_action_dropout_zeroes_whole_rows_and_reaches_the_network(dataset, tmp_path, monkeypatch):
    """``prev_action_dropout``: a dropped row is all zeros (as at step 0), a kept row is untouched; at 1.0 the
    network never sees a previous action in training, at 0 it sees the demos' own."""
    from dynamem.memvla import train as tr
    from dynamem.memvla.model import MemVLANet

    prev = torch.arange(1, 8 * 7 + 1, dtype=torch.float32).view(8, 7)
    gen = torch.Generator().manual_seed(0)
    out = tr.drop_prev_action(prev, 0.5, gen)
    gone = (out == 0).all(1)
    assert 0 < int(gone.sum()) < 8 and torch.equal(out[~gone], prev[~gone])
    assert torch.equal(tr.drop_prev_action(prev, 1.0, gen), torch.zeros_like(prev))
    assert torch.equal(tr.drop_prev_action(prev, 0.0, gen), prev)
    with pytest.raises(ValueError, match="needs the prev_action input"):
        tr.TrainConfig(demos=("d",), caches=("c",), out="o", prev_action=False, prev_action_dropout=0.5)

    demos, cache, _, _ = dataset
    data = tr.load_training_data([demos], [cache])
    seen = []
    forward = MemVLANet.forward

    def spy(self, *a, **kw):
        seen.append(kw["prev_action"].abs().sum(1))
        return forward(self, *a, **kw)

    monkeypatch.setattr(MemVLANet, "forward", spy)
    kw = {"demos": (demos,), "caches": (cache,), "steps": 3, "batch_size": 8, "dim": 32, "progress": False}
    tr.train(tr.TrainConfig(out=str(tmp_path / "all"), prev_action_dropout=1.0, **kw), data, log=lambda *_: None)
    assert len(seen) == 3 and all(bool((r == 0).all()) for r in seen)
    seen.clear()
    tr.train(tr.TrainConfig(out=str(tmp_path / "none"), **kw), data, log=lambda *_: None)
    assert float(torch.cat(seen).sum()) > 0


def test_train_verb_trains_the_flow_head_and_resumes_it_bit_for_bit(dataset, tmp_path):
    """``--action-head flow``: the loss log carries the velocity loss (what trains) beside the integrated chunk's
    L1, the checkpoint records the head, a run stopped at step 2 and resumed ends on the uninterrupted run's
    weights, and a regression checkpoint is refused as --init-from (its head's tensors are not the flow head's)."""
    from dynamem.memvla.checkpoint import load_checkpoint

    demos, cache, _, _ = dataset
    flags = ("--batch-size", "4", "--dim", "32", "--log-every", "1", "--checkpoint-every", "2", "--warmup", "1",
             "--action-head", "flow", "--flow-steps", "3")
    train_cli(demos, cache, tmp_path / "full", "--steps", "4", *flags)
    rows = [json.loads(x) for x in (tmp_path / "full" / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2, 3]
    assert all(np.isfinite(r["flow"]) and r["loss"] == r["flow"] and r["action"] > 0 for r in rows)
    full = load_checkpoint(tmp_path / "full" / "model.safetensors")
    assert (full.cfg.action_head, full.cfg.flow_steps) == ("flow", 3)
    train_cli(demos, cache, tmp_path / "cut", "--steps", "2", *flags)
    train_cli(demos, cache, tmp_path / "cut", "--steps", "4", *flags)
    cut = load_checkpoint(tmp_path / "cut" / "model.safetensors")
    assert all(torch.equal(a, b) for a, b in zip(full.state_dict().values(), cut.state_dict().values(),
                                                 strict=True))
    # The chunk is integrated only on logged steps, and the weights do not depend on which steps those are.
    sparse = [f if f != "1" or flags[i - 1] != "--log-every" else "3" for i, f in enumerate(flags)]
    train_cli(demos, cache, tmp_path / "sparse", "--steps", "4", *sparse)
    rows = [json.loads(x) for x in (tmp_path / "sparse" / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 3] and all(r["action"] > 0 for r in rows)
    sp = load_checkpoint(tmp_path / "sparse" / "model.safetensors")
    assert all(torch.equal(a, b) for a, b in zip(full.state_dict().values(), sp.state_dict().values(),
                                                 strict=True))
    train_cli(demos, cache, tmp_path / "reg", "--steps", "1", "--batch-size", "4", "--dim", "32")
    with pytest.raises(AssertionError, match="its action_head is .regression."):
        train_cli(demos, cache, tmp_path / "bad", "--steps", "1", *flags,
                  "--init-from", str(tmp_path / "reg" / "model.safetensors"))


def test_a_run_stored_before_a_later_field_still_resumes():
    """Fields added to TrainConfig after runs were stored stay out of the resume key at their defaults."""
    from dynamem.memvla.train import LATER_FIELDS, TrainConfig

    base = TrainConfig(demos=("d",), caches=("c",), out="o")
    assert not set(LATER_FIELDS) & set(base.resume_key())
    later = TrainConfig(demos=("d",), caches=("c",), out="o", prev_action_dropout=0.5)
    assert later.resume_key()["prev_action_dropout"] == 0.5


def test_loader_refuses_wrong_files(dataset, tmp_path):
    from dynamem.memvla.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from dynamem.memvla.model import MemVLAConfig, MemVLANet

    net = MemVLANet(MemVLAConfig(prompts=("a",), dim=32, max_slots=8))
    good = tmp_path / "good.safetensors"
    save_checkpoint(good, net)
    assert load_checkpoint(good).cfg == net.cfg
    t = _tensors(good)
    md = {"format": "memvla/1", "config": net.cfg.to_json()}

    bad = dict(t)
    bad["slot_pos"] = torch.zeros(4, 32)
    st.save_file(bad, str(tmp_path / "shape.safetensors"), metadata=md)
    with pytest.raises(CheckpointError, match=r"'slot_pos' has shape \(4, 32\), the config needs \(8, 32\)"):
        load_checkpoint(tmp_path / "shape.safetensors")

    bad = {k: v for k, v in t.items() if k != "gate"}
    bad["extra.weight"] = torch.zeros(2)
    st.save_file(bad, str(tmp_path / "keys.safetensors"), metadata=md)
    with pytest.raises(CheckpointError, match=r"missing tensors \['gate'\].*unexpected tensors \['extra.weight'\]"):
        load_checkpoint(tmp_path / "keys.safetensors")

    st.save_file(t, str(tmp_path / "fmt.safetensors"), metadata={"config": net.cfg.to_json()})
    with pytest.raises(CheckpointError, match="not a memvla checkpoint"):
        load_checkpoint(tmp_path / "fmt.safetensors")

    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(tmp_path / "junk.safetensors")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "absent.safetensors")


def test_train_verb_reports_a_mismatched_cache(dataset, tmp_path):
    import subprocess
    import sys

    from mvhelpers import write_demo_file

    _, cache, _, _ = dataset
    other = tmp_path / "other.h5"
    write_demo_file(str(other), 2, seed0=7)
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "train", "--demos", str(other), "--cache", cache,
                        "--out", str(tmp_path / "x"), "--steps", "1", "--no-progress"],
                       check=False, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "built from another recording" in r.stderr and "Traceback" not in r.stderr


def test_train_verb_is_registered():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "--help"], check=False, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "train" in r.stdout
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "train", "--help"], check=False, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "--history-dropout" in r.stdout and "--arm" in r.stdout


def test_upweight_samples_marked_steps_more(dataset, tmp_path, monkeypatch):
    from dynamem.memvla import train as tr

    demos, cache, _, _ = dataset
    picked = []
    orig = tr.sample_inputs

    def spy(ep, t, zeroed):
        picked.append((ep.name.endswith("demo_1"), t))
        return orig(ep, t, zeroed)

    monkeypatch.setattr(tr, "sample_inputs", spy)
    counts = {}
    for w in (1.0, 20.0):
        picked.clear()
        data = tr.load_training_data([demos], [cache], upweight=w)
        tr.train(tr.TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path / f"w{w}"), steps=2,
                                batch_size=64, dim=32, upweight=w, progress=False), data, log=lambda *_: None)
        counts[w] = sum(1 for d1, t in picked if d1 and 100 <= t < 140) / len(picked)
    assert counts[1.0] < 0.25 < counts[20.0]         # 40 of 360 steps marked: ~11% vs ~73% of samples
    with pytest.raises(ValueError, match="none of"):
        tr.load_training_data([demos], [cache], upweight=2.0, upweight_key="absent")


def test_multibank_cache_trains_with_times(tmp_path):
    from dynamem.memvla.model import MemVLAConfig, prepare_batch
    from dynamem.memvla.train import TrainConfig, load_training_data, sample_obs, train

    demos, cache, _, _ = make_dataset(tmp_path, "multibank")
    data = load_training_data([demos], [cache])
    assert data.multi and data.slots == 8
    ep = data.episodes[0]
    t = len(ep.actions) - 1
    b = prepare_batch([sample_obs(ep, t, False)], MemVLAConfig(prompts=data.prompts))
    assert b.times is not None and float(b.times.max()) > 0
    s = train(TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path / "mb"), steps=2, batch_size=4, dim=32,
                          progress=False), data, log=lambda *_: None)
    assert np.isfinite(s["final"]["loss"])


def test_training_inputs_equal_the_served_observation(dataset, tmp_path):
    """The training loop's pooled-once inputs give bit for bit the output of the served observation path
    (prepare_batch on sample_obs: raw latents pooled inside the network), memory on and zeroed."""
    import torch
    from dynamem.memvla import train as tr
    from dynamem.memvla.checkpoint import load_checkpoint
    from dynamem.memvla.model import prepare_batch

    demos, cache, _, _ = dataset
    data = tr.load_training_data([demos], [cache])
    tr.train(tr.TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path / "e"), steps=3, batch_size=4,
                            dim=32, progress=False), data, log=lambda *_: None)
    net = load_checkpoint(tmp_path / "e" / "model.safetensors")
    with torch.no_grad():
        net.gate.fill_(0.5)                         # make the memory path count
    vocab = {p: i for i, p in enumerate(net.cfg.prompts)}
    ep = data.episodes[0]
    steps = [0, len(ep.actions) // 2, len(ep.actions) - 1]
    for zeroed in (False, True):
        kw = tr.collate([tr.sample_inputs(ep, t, zeroed) for t in steps], vocab)
        b = prepare_batch([tr.sample_obs(ep, t, zeroed) for t in steps], net.cfg)
        with torch.inference_mode():
            fast = net(**kw)["actions"]
            served = net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene,
                         prev_action=b.prev_action)["actions"]
            bare = net(kw["image"], kw["state"], kw["prompt"], scene=kw.get("scene"), prev_action=kw["prev_action"],
                       image_prepped=kw.get("image_prepped"))["actions"]
        assert torch.equal(fast, served)
        assert torch.equal(fast, bare) == zeroed    # memory moves the actions; zeroed memory is exactly none


@pytest.mark.parametrize("bank", ["tokenmerge", "slot"])
def test_the_other_banks_train_and_serve_what_they_trained_on(tmp_path, bank):
    """A tokenmerge cache (latent entries, merged) and a slot-memory cache (vector entries (D,): the model reads
    them unpooled) train; the trained model's pooled-once training inputs equal the served observation path bit
    for bit, and a served bank of the other layout is refused with the shape it expects."""
    import torch
    from dynamem.memvla import train as tr
    from dynamem.memvla.checkpoint import load_checkpoint
    from dynamem.memvla.model import prepare_batch

    demos, cache, _, _ = make_dataset(tmp_path, bank)
    data = tr.load_training_data([demos], [cache])
    tr.train(tr.TrainConfig(demos=(demos,), caches=(cache,), out=str(tmp_path / "e"), steps=3, batch_size=4,
                            dim=32, progress=False), data, log=lambda *_: None)
    net = load_checkpoint(tmp_path / "e" / "model.safetensors")
    assert net.cfg.entry_ndim == (1 if bank == "slot" else 3)
    assert net.cfg.entry_channels == (64 if bank == "slot" else 16)
    with torch.no_grad():
        net.gate.fill_(0.5)
    vocab = {p: i for i, p in enumerate(net.cfg.prompts)}
    ep = data.episodes[1]
    steps = [len(ep.actions) // 2, len(ep.actions) - 1]
    obs = [tr.sample_obs(ep, t, False) for t in steps]
    kw = tr.collate([tr.sample_inputs(ep, t, False) for t in steps], vocab)
    b = prepare_batch(obs, net.cfg)
    with torch.inference_mode():
        fast = net(**kw)["actions"]
        served = net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene,
                     prev_action=b.prev_action)["actions"]
        bare = net(kw["image"], kw["state"], kw["prompt"], prev_action=kw["prev_action"],
                   image_prepped=kw.get("image_prepped"))["actions"]
    assert torch.equal(fast, served) and not torch.equal(fast, bare)
    wrong = np.zeros((4, 64), np.float32) if bank != "slot" else np.zeros((4, 16, 8, 8), np.float32)
    with pytest.raises(ValueError, match=r"memory/latents must be \(S, "):
        prepare_batch([{**obs[0], "memory/latents": wrong, "memory/mask": np.ones(4, bool)}], net.cfg)


def test_balance_tasks_draws_every_task_with_the_same_weight(dataset, tmp_path, monkeypatch):
    """``--balance-tasks``: a task with half the steps of another is drawn as often; without it, in proportion to
    its steps. Relative weights inside a task (``upweight``'s) are kept; run.json records the shares."""
    import shutil

    import h5py
    from dynamem.memvla import train as tr

    demos, cache, _, _ = dataset
    other = tmp_path / "other.h5"
    shutil.copy(demos, other)
    with h5py.File(other, "r+") as f:
        args = json.loads(f["data"].attrs["env_args"])
        f["data"].attrs["env_args"] = json.dumps({**args, "env_name": "Other"})
    files = [demos, demos, str(other)]          # Synthetic holds twice Other's steps
    data = tr.load_training_data(files, [cache] * 3)
    assert [e.task for e in data.episodes] == ["Synthetic"] * 4 + ["Other"] * 2
    ones = np.ones(len(data))
    assert tr.task_shares(data, ones) == pytest.approx({"Other": 1 / 3, "Synthetic": 2 / 3})
    w = np.where(data.index[:, 1] < 20, 5.0, 1.0)
    bal = tr.task_balanced_weights(data, w)
    assert tr.task_shares(data, bal) == pytest.approx({"Other": 0.5, "Synthetic": 0.5})
    other_rows = data.index[:, 0] >= 4
    assert bal[other_rows] / bal[other_rows].max() == pytest.approx(w[other_rows] / w[other_rows].max())

    drawn = []
    orig = tr.sample_inputs

    def spy(ep, t, zeroed):
        drawn.append(ep.task)
        return orig(ep, t, zeroed)

    monkeypatch.setattr(tr, "sample_inputs", spy)
    share = {}
    for balance in (False, True):
        drawn.clear()
        out = tmp_path / f"b{int(balance)}"
        tr.train(tr.TrainConfig(demos=tuple(files), caches=(cache,) * 3, out=str(out), steps=4, batch_size=64,
                                dim=32, balance_tasks=balance, progress=False), data, log=lambda *_: None)
        share[balance] = drawn.count("Other") / len(drawn)
        recorded = json.loads((out / "run.json").read_text())["task_shares"]
        assert recorded == pytest.approx({"Other": 0.5 if balance else 1 / 3,
                                          "Synthetic": 0.5 if balance else 2 / 3}, abs=1e-4)
    assert share[False] < 0.42 < share[True]    # 256 draws each: ~0.33 against ~0.5
    assert "balance_tasks" not in tr.TrainConfig(demos=("d",), caches=("c",), out="o").resume_key()


def test_training_refuses_one_tasks_demos_from_two_experts(dataset, tmp_path):
    """A DAgger round labelled by today's expert beside demos of the expert before 45d11f2 (or any two experts of
    one task) would train on two label distributions: ``load_training_data`` refuses, naming both files."""
    import shutil

    import h5py
    from dynamem.memvla.train import load_training_data

    demos, cache, _, _ = dataset
    other = tmp_path / "other.h5"
    shutil.copy(demos, other)
    assert len(load_training_data([demos, str(other)], [cache, cache]).episodes) == 4   # same (unrecorded) expert
    with h5py.File(other, "a") as f:
        f["data"].attrs["expert"] = json.dumps({"class": "SyntheticExpert", "yaw_offset": 1.570796})
    with pytest.raises(ValueError, match="one task's demos and DAgger rounds must come from one expert"):
        load_training_data([demos, str(other)], [cache, cache])
