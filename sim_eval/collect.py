"""Scripted-expert demonstrations to robomimic-style HDF5: ``dynamem collect TASK --episodes N --workers W -o F``.

File layout (robomimic conventions, plus what the memory tasks need)::

    data/                        attrs: env_args (JSON: env_name, type, env_kwargs), total, task, failed_seeds
      demo_0/                    attrs: seed, instruction, stage_names (JSON), stage_steps (stage boundaries:
                                        the step at which each stage completed), num_samples, success,
                                        complete (written LAST: a demo without it is dropped on open)
        obs/observation/image    (T, H, W, 3) uint8   -- obs key "observation/image" (keys nest on '/')
        obs/observation/state    (T, 8) float32 ... obs/privileged/<key>
        actions                  (T, 7) float32      action executed after obs[t]
        states                   (T, D) float64      MuJoCo state (time, qpos, qvel) before action t
        rewards                  (T,) float32        stage completions at step t
        dones                    (T,) uint8          1 at the last step
        stage_flags              (T, K) bool         stage predicates after action t (for the scorer)
        stage                    (T,) int16          stages completed after action t (info["stage"])
        fail                     (T,) bool

Crash safety (a collect killed at any moment leaves every finished demo valid):

1. Workers (one process each) run episodes and write each finished demo to its own part file
   ``<out>.parts/seed_<s>.h5`` through :func:`dynamem.atomic.atomic_path` (a hidden temporary file, then a
   rename), so a part file either is whole or does not exist.
2. The parent appends part files to the main file one at a time: copy the group, ``flush``, then set the
   ``complete`` attribute, ``flush``, and only then delete the part file. The main file is open only during
   an append.
3. On open (resume), demos without ``complete`` are deleted and re-appended from their part file if it is
   still there; remaining part files are appended; seeds already done (or known to fail) are skipped.

Seeds are ``seed_start, seed_start + 1, ...`` handed out in order; a seed whose expert episode fails is
recorded in ``failed_seeds`` and skipped, so N successful demos are collected and a resumed run never
redoes or duplicates an episode.

Residual risk, stated plainly: HDF5 has no journal, so a kill landing *inside* the parent's flush of the
main file (milliseconds per demo) could in principle damage the file's metadata. The part file of the demo
being appended is still on disk in that case. The tests SIGKILL whole collects mid-run, and SIGKILL an
append loop at random moments (25 kills in a row here, several inside an append: every time the file
opened, the interrupted demo was dropped and re-appended from its part file).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynamem.atomic import atomic_path, is_partial

from .scoring import EpisodeScore


def _need(mod: str):
    import importlib

    try:
        return importlib.import_module(mod)
    except ImportError as exc:  # pragma: no cover
        raise ImportError(f"{mod} is needed for demonstrations: pip install 'dynamem[sim]'") from exc


@dataclass
class ExpertEpisode:
    """One expert episode; the per-step arrays are filled only when recorded."""

    seed: int
    score: EpisodeScore
    steps: int
    instruction: str
    stage_names: tuple[str, ...]
    obs: dict[str, list] = field(default_factory=dict)
    actions: list = field(default_factory=list)
    states: list = field(default_factory=list)
    rewards: list = field(default_factory=list)
    stage_flags: list = field(default_factory=list)
    stage: list = field(default_factory=list)
    fail: list = field(default_factory=list)

    def add_obs(self, obs: dict, sim_state) -> None:
        """Record the observation (all keys but the prompt) and the MuJoCo state seen before the next action."""
        for k, v in obs.items():
            if k != "prompt":
                self.obs.setdefault(k, []).append(v)
        self.states.append(sim_state)

    def add_step(self, action, reward, info) -> None:
        """Record the action taken (the label) and what the step returned."""
        self.actions.append(np.clip(np.asarray(action, np.float32), -1, 1))
        self.rewards.append(reward)
        self.stage_flags.append(np.asarray(info["stage_flags"], dtype=bool))
        self.stage.append(info["stage"])
        self.fail.append(bool(info["fail"]))


def run_expert_episode(env, expert, seed: int, record: bool = False, max_steps: int | None = None) -> ExpertEpisode:
    """Run ``expert`` (``sim_eval.experts.ScriptedExpert``) on ``env`` (a ``TaskEnv``) for one episode."""
    obs, info = env.reset(seed=seed)
    expert.reset()
    ep = ExpertEpisode(seed=int(seed), score=env.score(), steps=0, instruction=info["instruction"],
                       stage_names=tuple(info["stage_names"]))
    limit = max_steps or env.horizon
    for _ in range(limit):
        if record:
            ep.add_obs(obs, env.sim_state())
        action = np.asarray(expert.act(obs), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        ep.steps += 1
        if record:
            ep.add_step(action, reward, info)
        if terminated or truncated:
            break
    ep.score = env.score()
    return ep


# ------------------------------------------------------------------------------------------------- writing
def _write_demo(group, ep: ExpertEpisode) -> None:
    """Fill ``group`` with one demo's datasets and attributes (everything but ``complete``)."""
    for k, frames in ep.obs.items():
        arr = np.stack(frames)
        kw: dict[str, Any] = {}
        if arr.dtype == np.uint8 and arr.ndim == 4:
            kw = {"compression": "gzip", "compression_opts": 4, "chunks": (1, *arr.shape[1:])}
        group.create_dataset(f"obs/{k}", data=arr, **kw)
    T = ep.steps
    group.create_dataset("actions", data=np.stack(ep.actions).astype(np.float32))
    group.create_dataset("states", data=np.stack(ep.states).astype(np.float64))
    group.create_dataset("rewards", data=np.asarray(ep.rewards, dtype=np.float32))
    dones = np.zeros(T, dtype=np.uint8)
    dones[-1] = 1
    group.create_dataset("dones", data=dones)
    group.create_dataset("stage_flags", data=np.stack(ep.stage_flags).astype(bool))
    group.create_dataset("stage", data=np.asarray(ep.stage, dtype=np.int16))
    group.create_dataset("fail", data=np.asarray(ep.fail, dtype=bool))
    group.attrs["seed"] = ep.seed
    group.attrs["instruction"] = ep.instruction
    group.attrs["stage_names"] = json.dumps(list(ep.stage_names))
    group.attrs["stage_steps"] = np.asarray(ep.score.completion_steps, dtype=np.int64)
    group.attrs["num_samples"] = T
    group.attrs["success"] = bool(ep.score.success)


def write_part_file(path: Path, ep: ExpertEpisode) -> None:
    """Atomically write one demo to ``path`` (``data/demo`` inside), marked complete."""
    h5py = _need("h5py")
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("data/demo")
        _write_demo(g, ep)
        g.attrs["complete"] = True


@dataclass(frozen=True)
class CollectConfig:
    """What ``dynamem collect`` does; the CLI flags map one to one."""

    task: str
    episodes: int
    out: str
    workers: int = 1
    seed_start: int = 0
    image_size: int = 128
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    task_kwargs: tuple[tuple[str, Any], ...] = ()
    progress: bool = True

    def env_kwargs(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "cameras": list(self.cameras), **dict(self.task_kwargs)}


def _worker(cfg: CollectConfig, parts_dir: str, jobs, results) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from .tasks import make_task  # imports robosuite quietly

    env = make_task(cfg.task, **cfg.env_kwargs())
    parent = os.getppid()
    while True:
        try:
            seed = jobs.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:  # the parent was killed: nobody will append our demos, stop
                break
            continue
        if seed is None:
            break
        ep = run_expert_episode(env, env.make_expert(memoryless=False), seed=seed, record=True)
        path = None
        if ep.score.success:
            path = Path(parts_dir) / f"seed_{seed}.h5"
            write_part_file(path, ep)
        results.put((seed, bool(ep.score.success), None if path is None else str(path)))
    env.close()


def expert_info(task: str) -> dict[str, Any]:
    """What a demo file records about the expert that wrote it (``data.attrs["expert"]``, JSON): its class and the
    yaw it adds to every grasp (``WaypointExpert.yaw_offset``; 0 for experts without one). Demos written before
    2026-12-24 have no record; PickPlace's and PutBackBlock's were then written with offset 0."""
    from .tasks import get_task_class

    return _describe(get_task_class(task).make_expert())


def _describe(ex) -> dict[str, Any]:
    return {"class": type(ex).__name__, "yaw_offset": round(float(getattr(ex, "yaw_offset", 0.0)), 6)}


# The yaw offsets of the experts that wrote demo files without an "expert" record (before 45d11f2, 2026-12-24).
UNRECORDED_YAW_OFFSET = {"PickPlace": 0.0, "PutBackBlock": 0.0}


def expert_of_file(task: str, record: str | bytes | None) -> dict[str, Any]:
    """``expert_info`` of the expert that wrote a file, from its ``data.attrs["expert"]`` (None: unrecorded)."""
    if record is not None:
        return dict(json.loads(record))
    try:
        return _describe(recorded_expert(task, None))
    except (ValueError, ImportError):     # not a registered task (a synthetic file), or no sim installed
        return {"class": None, "yaw_offset": None}


def recorded_expert(task: str, record: str | bytes | None, memoryless: bool = False):
    """The task's expert as it was when it wrote a file: ``record`` is the file's ``data.attrs["expert"]`` (JSON),
    or None for a file written before experts were recorded. A pass that compares an expert's actions with the
    recorded ones (the relabel) has to use this one, not today's."""
    from .tasks import get_task_class

    ex = get_task_class(task).make_expert(memoryless=memoryless)
    if record is None:
        if task in UNRECORDED_YAW_OFFSET:
            ex.yaw_offset = UNRECORDED_YAW_OFFSET[task]
        return ex
    info = json.loads(record)
    if info.get("class") != type(ex).__name__:
        raise ValueError(f"the file was written by {info.get('class')}, not {type(ex).__name__}: another task?")
    if hasattr(ex, "yaw_offset"):
        ex.yaw_offset = float(info.get("yaw_offset", 0.0))
    return ex


APPEND_WAIT_S = 120.0     # how long a write to the main file waits for a reader to close it


class DemoFile:
    """The parent's handle on the main file: open briefly per append, never left half-written."""

    def __init__(self, path: Path, cfg: CollectConfig):
        self.path = Path(path)
        self.cfg = cfg
        h5py = _need("h5py")
        self._h5py = h5py
        if self.path.exists() and self._load_finished():
            return      # nothing to write: a finished file is left as it is (its mtime dates the caches built after)
        with self._open() as f:
            data = f.require_group("data")
            env_args = {"env_name": cfg.task, "type": "dynamem.sim_eval", "env_kwargs": cfg.env_kwargs()}
            expert = expert_info(cfg.task)
            if "env_args" in data.attrs:
                old = json.loads(data.attrs["env_args"])
                if old["env_name"] != cfg.task or old["env_kwargs"] != env_args["env_kwargs"]:
                    raise ValueError(f"{self.path} holds {old['env_name']} demos with env_kwargs "
                                     f"{old['env_kwargs']}; resume with the same task and options, or "
                                     f"write to another file")
                record = data.attrs.get("expert")
                was = expert_of_file(cfg.task, record)
                if was != expert and len(data):
                    what = was if record is not None else f"not recorded: written before 45d11f2, so {was}"
                    raise ValueError(f"{self.path} holds demos of another expert ({what}; this one is {expert}); "
                                     f"appending would mix them: write to another file")
                data.attrs["expert"] = json.dumps(expert)
            else:
                data.attrs["env_args"] = json.dumps(env_args)
                data.attrs["task"] = cfg.task
                data.attrs["expert"] = json.dumps(expert)
                data.attrs["failed_seeds"] = np.zeros(0, dtype=np.int64)
            self._take_state(data, drop_incomplete(f))
            self._set_total(f)

    def _load_finished(self) -> bool:
        """Read a file that needs no repair (same task and options, no interrupted append, total right) without
        opening it for writing; False if it needs one."""
        with self._h5py.File(self.path, "r") as f:
            data = f.get("data")
            if data is None or "env_args" not in data.attrs:
                return False
            old = json.loads(data.attrs["env_args"])
            if old["env_name"] != self.cfg.task or old["env_kwargs"] != self.cfg.env_kwargs():
                return False    # the append path raises the error that says what to do
            groups = list(data.values())
            if not all(g.attrs.get("complete", False) for g in groups):
                return False
            if int(data.attrs.get("total", -1)) != sum(int(g.attrs["num_samples"]) for g in groups):
                return False
            if expert_of_file(self.cfg.task, data.attrs.get("expert")) != expert_info(self.cfg.task) and \
                    len(groups) < self.cfg.episodes:
                return False    # more demos wanted from another expert: the append path refuses to mix them
            self._take_state(data, [])
        return True

    def _take_state(self, data, dropped: list) -> None:
        """What the file holds (from its ``data`` group, after any repair): seeds done and failed, demo count."""
        self.dropped = dropped
        self.done_seeds = {int(g.attrs["seed"]) for g in data.values()}
        self.failed_seeds = {int(x) for x in data.attrs["failed_seeds"]}
        self.count = len(data)

    @staticmethod
    def _set_total(f) -> None:
        f["data"].attrs["total"] = int(sum(int(g.attrs["num_samples"]) for g in f["data"].values()))

    def _open(self, wait_s: float = APPEND_WAIT_S):
        """The main file opened for writing. A process reading it (a user's h5py or ``dynamem memory inspect`` while the
        collection runs) holds HDF5's file lock, and the open would fail at once: wait for the reader to close it,
        up to ``wait_s``, instead of losing the collection (the parts stay on disk either way)."""
        deadline = time.monotonic() + wait_s
        said = False
        while True:
            try:
                return self._h5py.File(self.path, "a")
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise BlockingIOError(f"{self.path} stayed locked by another process for {wait_s:.0f} s; close "
                                          "what reads it and run the same command again (finished episodes are "
                                          "kept)") from None
                if not said:
                    print(f"collect: {self.path} is open in another process; waiting for it to close it",
                          file=sys.stderr, flush=True)
                    said = True
                time.sleep(0.2)

    def append_part(self, part: Path) -> bool:
        """Move one part file's demo into the main file; returns False if its seed was already there."""
        h5py = self._h5py
        with h5py.File(part, "r") as src:
            seed = int(src["data/demo"].attrs["seed"])
            if seed in self.done_seeds:
                part.unlink()
                return False
            with self._open() as f:
                name = _free_name(f["data"])
                src.copy(src["data/demo"], f["data"], name=name)
                g = f["data"][name]
                if "complete" in g.attrs:
                    del g.attrs["complete"]  # the source was complete; ours is not until flushed
                f.flush()
                g.attrs["complete"] = True
                self._set_total(f)
                f.flush()
        self.done_seeds.add(seed)
        self.count += 1
        part.unlink()
        return True

    def add_failed(self, seed: int) -> None:
        self.failed_seeds.add(int(seed))
        with self._open() as f:
            f["data"].attrs["failed_seeds"] = np.asarray(sorted(self.failed_seeds), dtype=np.int64)


def _free_name(data) -> str:
    i = 0
    while f"demo_{i}" in data:
        i += 1
    return f"demo_{i}"


def drop_incomplete(f) -> list[str]:
    """Delete every ``data/demo_*`` without the ``complete`` attribute (an interrupted append)."""
    dropped = [n for n, g in f["data"].items() if not g.attrs.get("complete", False)]
    for n in dropped:
        del f["data"][n]
    return dropped


def collect(cfg: CollectConfig) -> dict[str, Any]:
    """Collect ``cfg.episodes`` successful demos into ``cfg.out`` (resuming whatever is already there)."""
    if cfg.episodes < 1 or cfg.workers < 1:
        raise ValueError(f"episodes and workers must be >= 1, got {cfg.episodes} and {cfg.workers}")
    from .tasks import get_task_class

    get_task_class(cfg.task)  # did-you-mean error before any process starts
    out = Path(cfg.out)
    parts = _parts_dir(out)
    demos = DemoFile(out, cfg)
    recovered = sum(demos.append_part(p) for p in sorted(parts.glob("seed_*.h5")))
    start_count = demos.count
    t0 = time.perf_counter()
    if demos.count < cfg.episodes:
        _WorkerPool(cfg, demos, parts).run()
    try:
        parts.rmdir()  # only when empty: nothing left to recover
    except OSError:
        pass
    return _summary(demos, cfg, recovered, start_count, t0)


def _parts_dir(out: Path) -> Path:
    """``OUT.parts/``: one finished episode per file until the parent appends it (a killed worker's temporary
    file removed)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = Path(str(out) + ".parts")
    parts.mkdir(exist_ok=True)
    for tmp in parts.iterdir():
        if is_partial(tmp):
            tmp.unlink()  # a worker died mid-write: that episode was not finished
    return parts


class _WorkerPool:
    """``cfg.workers`` spawned processes rolling out seeds; the parent hands out seeds (at most workers + 1 in
    flight) and appends each finished part to the demo file, until it holds ``cfg.episodes`` demos."""

    def __init__(self, cfg: CollectConfig, demos: DemoFile, parts: Path):
        self.cfg, self.demos, self.parts = cfg, demos, parts
        self.next_seed = cfg.seed_start
        self.in_flight = 0
        ctx = mp.get_context("spawn")
        self.jobs, self.results = ctx.Queue(), ctx.Queue()
        self.procs = [ctx.Process(target=_worker, args=(cfg, str(parts), self.jobs, self.results), daemon=True)
                      for _ in range(cfg.workers)]

    def dispatch(self) -> None:
        cfg, demos = self.cfg, self.demos
        while self.in_flight < cfg.workers + 1 and demos.count + self.in_flight < cfg.episodes:
            while self.next_seed in demos.done_seeds or self.next_seed in demos.failed_seeds:
                self.next_seed += 1
            self.jobs.put(self.next_seed)
            self.next_seed += 1
            self.in_flight += 1

    def _next_result(self) -> tuple | None:
        """A worker's (seed, ok, part path), or None after 5 s without one (RuntimeError if a worker died)."""
        try:
            return self.results.get(timeout=5.0)
        except queue.Empty:
            dead = [p for p in self.procs if not p.is_alive()]
            if dead:
                raise RuntimeError(f"{len(dead)} collect worker(s) died (exit codes "
                                   f"{[p.exitcode for p in dead]}); rerun the same command to resume") from None
            return None

    def run(self) -> None:
        for p in self.procs:
            p.start()
        bar = None
        if self.cfg.progress:
            tqdm = _need("tqdm").tqdm
            bar = tqdm(total=self.cfg.episodes, initial=self.demos.count, desc=f"collect {self.cfg.task}",
                       unit="demo")
        try:
            self.dispatch()
            while self.demos.count < self.cfg.episodes:
                got = self._next_result()
                if got is None:
                    continue
                seed, ok, path = got
                self.in_flight -= 1
                if ok:
                    if self.demos.append_part(Path(path)) and bar is not None:
                        bar.update(1)
                else:
                    self.demos.add_failed(seed)
                self.dispatch()
        finally:
            self.stop()
            if bar is not None:
                bar.close()

    def stop(self) -> None:
        for _ in self.procs:
            self.jobs.put(None)
        for p in self.procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()


def _summary(demos: DemoFile, cfg: CollectConfig, recovered: int, start_count: int, t0: float) -> dict[str, Any]:
    return {"out": str(demos.path), "task": cfg.task, "demos": demos.count, "new": demos.count - start_count,
            "recovered_parts": recovered, "dropped_incomplete": len(demos.dropped),
            "failed_seeds": sorted(demos.failed_seeds), "wall_s": time.perf_counter() - t0}
