"""``dynamem study``: the whole memvla measurement in one command.

    dynamem study --config configs/study.toml            # the model card's table (docs/memvla.md)
    dynamem study --config configs/study.toml --eval-seeds 0-9 --out runs/study-small

Stages (each one is the user-facing verb, run as a subprocess with its command printed; each skips or resumes
what is already done, so re-running the command continues an interrupted study; Ctrl-C or SIGTERM stops the
running children too):

1. ``dynamem collect TASK`` per task: ``demos_per_task`` expert demos from seed ``demo_seed_start`` up (the
   evaluation seeds ``eval_seeds`` must not overlap them: refused otherwise);
2. relabel (:mod:`dynamem.memvla.relabel`): the ``memory_critical`` steps the up-weighting samples more;
3. ``dynamem memory cache`` per bank and task;
4. ``dynamem train`` per bank: the memory arm and the control arm (same network, data, seed and steps, memory
   zeroed throughout training); with ``dagger_episodes`` > 0 this trains round 0's memory arm, and
   4b. (``dagger``) rolls it out on ``dagger_episodes`` new seeds per task with the scripted expert labelling every
   visited state (:mod:`dynamem.memvla.dagger`, one process per task, ``jobs`` at once), caches those episodes,
   and trains the final memory and control arms on demos + DAgger episodes (the two arms side by side); with
   ``dagger_rounds`` R > 1, round r rolls out a memory arm trained on the demos and rounds 1..r-1;
5. ``dynamem eval`` per bank: arms ``memory`` (the memory checkpoint), ``zeroed`` (the same server, memory zeroed
   per request) and ``control`` (the control checkpoint), through real embedded ``dynamem serve memvla``
   processes, on every task and evaluation seed;
6. ``dynamem report`` per bank, then ``study.md`` / ``study.json`` in ``out``: TSR with Wilson 95% intervals,
   per bank, arm and task, beside the targets.

With several banks and ``share_across_banks`` (``configs/study_banks.toml``: the model card's bank rows), the banks
differ in their memory alone: DAgger rolls out once (the first bank's policy; ``dagger_round0`` may give it), each
bank caches those episodes, one control arm is trained (with the first bank; its memory is zeroed throughout, so
no bank reaches it) and serves every bank's control row, and every bank's final arms train in one batch.

Layout of ``out``: ``demos/TASK.h5``, ``dagger/BANK/[roundR/]TASK.{h5,log}`` (round 1 at the top),
``cache/BANK/[daggerR-]TASK.h5`` (round 1: ``dagger-``), ``train/BANK/{round0..,memory,control}/`` (with ``memory.log``/``control.log``: the output of a side-by-side run),
``eval/BANK/`` (results, logs, ``report/``), ``study.md``, ``study.json``, ``study.log`` (stage timings).

``continue_from = PREV`` (``configs/study_five_r2.toml``) goes on from a finished study with further DAgger rounds:
PREV's demos, caches and DAgger rounds 1..P are read in place (collect, relabel, cache and train have nothing to
do), PREV's final memory arm rolls out round P+1, and every arm trained here starts from PREV's arm of the same
name (``dynamem train --init-from``) for ``steps`` more steps. ``dagger_rounds`` counts PREV's rounds too.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from dynamem.atomic import write_text
from dynamem.lifetime import EXIT_INTERRUPTED

__all__ = ["Study", "StudyConfig", "load_study_config", "render_study", "study_table"]

ALL_TASKS = ("PickPlace", "PutBackBlock", "PressButtonN", "BinFill", "ReopenDrawer")
BANKS = ("dynamem", "multibank", "tokenmerge", "slot")
# issue targets (TSR %): memory arm; zeroed/control arms at most the memoryless-expert ceiling + 10
MEMORY_TARGET = {"PickPlace": 90.0, "PutBackBlock": 80.0, "PressButtonN": 80.0, "BinFill": 80.0,
                 "ReopenDrawer": 80.0}
# (docs/sim_eval.md; BinFill: its bound with five spare counts, 20, over its memoryless expert's 14)
MEMORYLESS_CEILING = {"PutBackBlock": 22.0, "PressButtonN": 34.0, "BinFill": 20.0, "ReopenDrawer": 30.0}


@dataclass(frozen=True)
class StudyConfig:
    """The ``[study]`` table of ``configs/study.toml`` (flags with ``_``)."""

    out: str = "runs/study"
    tasks: tuple[str, ...] = ALL_TASKS
    banks: tuple[str, ...] = ("dynamem",)
    demos_per_task: int = 40
    demo_seed_start: int = 1000
    eval_seeds: str = "0-49"
    collect_workers: int = 2
    eval_shards: int = 2
    jobs: int = 2             # processes side by side for the DAgger rollouts and the two arms' training
    image_size: int = 128
    # what the demo collection renders: memvla, the cache and the frames read only the agent view
    # (observation/image), so the wrist camera was a render a step that nothing read (about a quarter of a
    # demo's collection time at 128 px); the agent-view pixels and every other dataset are the same bytes either way
    collect_cameras: tuple[str, ...] = ("agentview",)
    replan: int = 5
    steps: int = 5000
    batch_size: int = 64
    dim: int = 128
    lr: float = 1e-3
    seed: int = 0
    aux_progress: float = 0.5
    aux_past: float = 0.0
    upweight: float = 3.0
    history_dropout: float = 0.0
    slot_dropout: float = 0.0
    inject: str = "trunk"     # where memory enters (dynamem train --inject); "belief" needs aux_task/aux_stage > 0
    belief_teacher: float = 0.5
    head_scene: bool = False
    head_prev_action: bool = False  # dynamem train --head-prev-action: the memory heads read the previous action
    prev_action: bool = True  # the policy reads observation/prev_action (false: dynamem train --no-prev-action)
    prev_action_dropout: float = 0.0  # dynamem train --prev-action-dropout: P(a sample's prev_action is zeroed)
    gate_scale: float = 1.0
    mem_pool: int = 4
    aux_task: float = 0.0
    aux_stage: float = 0.0
    threads: int = 1
    stream_frames: bool = False   # training reads frames from the demo files as it goes (dynamem train --stream-frames)
    frames_cache: bool = False    # the arms share prepped frames mapped from OUT/frames (dynamem train --frames-cache)
    keep_frames: bool = False     # keep OUT/frames once the final arms are trained (else removed: ~9 GB for five tasks)
    balance_tasks: bool = False   # every task drawn with the same total weight (dynamem train --balance-tasks)
    action_head: str = "regression"  # or "flow" (dynamem train --action-head): flow matching, pi0-style
    video: str = "first"
    horizon: int = 0          # 0: each task's own horizon; N: every episode stops after N steps (smoke runs)
    dagger_episodes: int = 0  # per task; 0: no DAgger round
    dagger_beta: float = 0.5
    dagger_seed_start: int = 2000
    dagger_rounds: int = 1    # rounds of dagger_episodes each; round r >= 2 rolls out round r-1's memory arm
    # an existing memory checkpoint that DAgger round 1 rolls out instead of a round 0 trained here (a finished
    # study's train/BANK/memory/model.safetensors: the demos-alone memory arm, which is what round 0 is); one bank.
    # Several, comma-separated, are served as one memvla server serves them (each task by the first that knows it)
    dagger_round0: str = ""
    # several banks, one comparison (the model card's bank rows): every bank trains on the same DAgger episodes,
    # rolled out once by the first bank's policy and cached with each bank, and one control arm, trained with the
    # first bank, serves every bank's control column (memory is zeroed throughout its training, so its gate never
    # opens and no bank reaches its actions); the final arms of all banks train side by side, ``jobs`` at once
    share_across_banks: bool = False
    # a finished study's out folder that this one goes on from with more DAgger rounds (module docstring): the
    # settings that shape its data and network must be its own (CONTINUE_SAME; refused otherwise)
    continue_from: str = ""
    # per-task options of the tasks (``[study.task_options.BinFill] spares = 2``: the layout before 2026-12-23),
    # given to the collection, the DAgger rollouts and the evaluation alike; a table of the TOML file only
    task_options: dict = field(default_factory=dict)
    stages: tuple[str, ...] = ("collect", "relabel", "cache", "train", "dagger", "eval", "report")

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in ALL_TASKS]
        if bad:
            raise ValueError(f"unknown task(s) {bad}; tasks: {list(ALL_TASKS)}")
        if not isinstance(self.task_options, dict) or not all(isinstance(v, dict)
                                                             for v in self.task_options.values()):
            raise ValueError("task_options is a table of tables: [study.task_options.TASK] key = value")
        bad = [t for t in self.task_options if t not in self.tasks]
        if bad:
            raise ValueError(f"task_options for {bad}, which the study does not run (tasks: {list(self.tasks)})")
        bad = [b for b in self.banks if b not in BANKS]
        if bad:
            raise ValueError(f"unknown bank(s) {bad}; banks: {list(BANKS)}")
        from dynamem.sim_eval.cli import CAMERA_CHOICES  # (no robosuite import)

        object.__setattr__(self, "collect_cameras", tuple(self.collect_cameras))
        bad = [c for c in self.collect_cameras if c not in CAMERA_CHOICES]
        if bad or "agentview" not in self.collect_cameras or len(set(self.collect_cameras)) != len(self.collect_cameras):
            raise ValueError(f"collect_cameras must hold 'agentview' (memvla reads observation/image) and only "
                             f"cameras of {list(CAMERA_CHOICES)}, each once, got {list(self.collect_cameras)}")
        known = ("collect", "relabel", "cache", "train", "dagger", "eval", "report")
        bad = [s for s in self.stages if s not in known]
        if bad:
            raise ValueError(f"unknown stage(s) {bad}; stages: {list(known)}")
        from .model import INJECTIONS

        if self.inject not in INJECTIONS:
            raise ValueError(f"inject must be one of {INJECTIONS}, got {self.inject!r}")
        if self.inject in ("decision", "belief") and (self.aux_task <= 0 or self.aux_stage <= 0):
            raise ValueError(f"inject = {self.inject!r} trains its memory heads on the labels alone: give "
                             "aux_task > 0 and aux_stage > 0")
        if self.inject in ("decision", "belief") and (self.aux_progress > 0 or self.aux_past > 0):
            raise ValueError(f"aux_progress and aux_past train heads on the trunk injection's readout, which "
                             f"inject = {self.inject!r} does not have: set both to 0")
        if self.demos_per_task < 1 or self.steps < 1:
            raise ValueError("demos_per_task and steps must be >= 1")
        if self.jobs < 1 or self.collect_workers < 1 or self.eval_shards < 1:
            raise ValueError("jobs, collect_workers and eval_shards must be >= 1")
        ev = set(eval_seed_list(self.eval_seeds))
        demo_range = set(range(self.demo_seed_start, self.demo_seed_start + 4 * self.demos_per_task))
        if ev & demo_range:
            raise ValueError(f"evaluation seeds {self.eval_seeds} overlap the demo seeds from "
                             f"{self.demo_seed_start}: move demo_seed_start past them")
        if self.dagger_rounds < 1:
            raise ValueError(f"dagger_rounds must be >= 1, got {self.dagger_rounds}")
        if self.dagger_round0 and (not self.dagger_episodes
                                   or (len(self.banks) != 1 and not self.share_across_banks)):
            raise ValueError("dagger_round0 gives the policy of one bank's first DAgger round: it needs "
                             "dagger_episodes > 0 and a single bank (or share_across_banks = true, where the "
                             "first bank's rollouts serve every bank)")
        if self.continue_from and (self.dagger_round0 or not self.dagger_episodes):
            raise ValueError("continue_from goes on from a finished study with more DAgger rounds: it needs "
                             "dagger_episodes > 0, and no dagger_round0 (its first new round rolls out that "
                             "study's memory arm)")
        if not 0.0 <= self.prev_action_dropout <= 1.0:
            raise ValueError(f"prev_action_dropout must be in [0, 1], got {self.prev_action_dropout}")
        from .model import ACTION_HEADS

        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        dagger_range = set(range(self.dagger_seed_start,
                                 self.dagger_seed_start + self.dagger_rounds * self.dagger_episodes))
        if self.dagger_episodes and (ev | demo_range) & dagger_range:
            raise ValueError(f"DAgger seeds from {self.dagger_seed_start} ({self.dagger_rounds} round(s) of "
                             f"{self.dagger_episodes}) overlap the evaluation or demo seeds")

    def dagger_seed(self, rnd: int) -> int:
        """The first seed of DAgger round ``rnd`` (1-based): the rounds take consecutive blocks of seeds."""
        return self.dagger_seed_start + (rnd - 1) * self.dagger_episodes


# what a study that goes on from another (continue_from) must share with it: its data and the network it trained
CONTINUE_SAME = ("tasks", "banks", "demos_per_task", "demo_seed_start", "image_size", "replan", "horizon",
                 "task_options", "share_across_banks", "dagger_episodes", "dagger_seed_start", "dim", "inject",
                 "head_scene", "head_prev_action", "prev_action", "mem_pool", "action_head")


def previous_study(cfg: StudyConfig) -> tuple[Path, int]:
    """(its out folder, its DAgger rounds P) of the study ``cfg.continue_from`` names; refuses one that
    is not a finished study, differs in a :data:`CONTINUE_SAME` setting, or has as many rounds as ``cfg`` asks."""
    prev = Path(cfg.continue_from)
    saved = prev / "study_config.json"
    if not saved.is_file():
        raise FileNotFoundError(f"continue_from = {str(prev)!r}: no study_config.json there (the out folder of a "
                                "finished `dynamem study`)")
    raw = json.loads(saved.read_text())

    def theirs(key: str):
        """That study's saved setting (today's default where it was saved before the setting existed). The saved
        config is read as it is, not re-validated: a rule added since need not hold for a study that ran."""
        f = next(f for f in fields(StudyConfig) if f.name == key)
        v = raw[key] if key in raw else (f.default_factory() if f.default is MISSING else f.default)
        return tuple(v) if isinstance(v, list) else v

    differ = [k for k in CONTINUE_SAME if theirs(k) != getattr(cfg, k)]
    if differ:
        raise ValueError(f"continue_from = {str(prev)!r}: this study's " + ", ".join(
            f"{k} = {getattr(cfg, k)!r}" for k in differ) + " differ from that study's (" + ", ".join(
            f"{theirs(k)!r}" for k in differ) + "): a continued study trains on its data and network")
    rounds = int(theirs("dagger_rounds"))
    if cfg.dagger_rounds <= rounds:
        raise ValueError(f"continue_from = {str(prev)!r} ran {rounds} DAgger round(s); dagger_rounds counts "
                         f"them too: set it above {rounds}")
    return prev, rounds


def collected_cameras(path: Path) -> tuple[str, ...] | None:
    """The cameras an existing demo file was collected with (None: no file, or none recorded yet), so that a
    study resumes a collection with the cameras it began with: ``dynamem collect`` refuses to append demos of
    other options to a file (a study begun before ``collect_cameras`` rendered both cameras)."""
    from dynamem.memory.cache import DemoFile

    if not Path(path).exists():
        return None
    try:
        with DemoFile(path) as demos:
            env_args = demos.env_args or {}
    except (OSError, ValueError):
        return None     # not a demo file (yet): `dynamem collect` says what is wrong with it
    return tuple(env_args.get("env_kwargs", {}).get("cameras", ())) or None


def eval_seed_list(spec: str) -> list[int]:
    out: list[int] = []
    for part in str(spec).split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _exit_text(rc: int) -> tuple[str, str]:
    """(how a stage's child ended, what to do) for the study's error: a child stopped by a signal or interrupted
    has nothing of its own to fix."""
    if rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        return f"was stopped by {name}", "re-run the study (it resumes)"
    if rc == EXIT_INTERRUPTED:
        return "was interrupted (Ctrl-C)", "re-run the study (it resumes)"
    return f"exited with {rc}", "fix it and re-run the study (it resumes)"


class Study:
    def __init__(self, cfg: StudyConfig, log=print):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.log = log
        self.timings: dict[str, float] = {}
        self._moved = 0.0       # seconds booked to another stage by :meth:`_booked`
        # continue_from: (its out folder, its DAgger rounds); rounds 1..P and its data are read from there
        self.prev: Path | None = None
        self.prev_rounds = 0
        if cfg.continue_from:
            self.prev, self.prev_rounds = previous_study(cfg)

    # ------------------------------------------------------------------ helpers
    def _run(self, *args: str) -> None:
        cmd = [sys.executable, "-m", "dynamem.cli", *args]
        self.log("$ dynamem " + " ".join(shlex.quote(a) for a in args))
        proc = subprocess.Popen(cmd)
        try:
            rc = proc.wait()
        except BaseException:       # interrupted (Ctrl-C, SIGTERM): the child stops too, and cleans up its own
            _stop(proc)
            raise
        if rc != 0:
            how, todo = _exit_text(rc)
            raise RuntimeError(f"`dynamem {args[0]}` {how}; {todo}")

    def _parallel(self, jobs: list[tuple[str, list[str], Path]]) -> None:
        """Run ``(shown, argv, log)`` commands side by side, at most ``cfg.jobs`` at once (each one is a
        single-threaded process: a task's DAgger rollouts, an arm's training), each one's output appended to its
        log file. A failure stops new starts; the running ones finish, then it raises naming the log."""
        pending = list(jobs)
        running: list[tuple[subprocess.Popen[bytes], str, Path]] = []
        failed: list[tuple[str, Path, int]] = []
        try:
            while running or (pending and not failed):
                while pending and not failed and len(running) < self.cfg.jobs:
                    shown, argv, log = pending.pop(0)
                    log.parent.mkdir(parents=True, exist_ok=True)
                    self.log(f"$ {shown}  > {log}")
                    with open(log, "ab") as fh:     # the child holds its own copy of the descriptor
                        running.append((subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT), shown, log))
                time.sleep(0.2)
                still = []
                for proc, shown, log in running:
                    rc = proc.poll()
                    if rc is None:
                        still.append((proc, shown, log))
                    elif rc != 0:
                        failed.append((shown, log, rc))
                running = still
        finally:
            for proc, _, _ in running:      # interrupted: leave no orphan behind
                _stop(proc)
        if failed:
            shown, log, rc = failed[0]
            tail = log.read_text(errors="replace").strip().splitlines()[-5:]
            how, todo = _exit_text(rc)
            raise RuntimeError(f"`{shown.split(' --')[0]}` {how} (its output: {log}"
                               + (": " + " | ".join(tail) if tail else "") + f"); {todo}")

    def _stage(self, name: str, fn) -> None:
        if name not in self.cfg.stages:
            return
        t0, moved = time.perf_counter(), self._moved
        fn()
        # the time of work booked to another stage while this one ran (:meth:`_booked`) is not this stage's
        self._record(name, time.perf_counter() - t0 - (self._moved - moved))

    @contextlib.contextmanager
    def _booked(self, name: str):
        """Work done inside the current stage whose time is booked to stage ``name``: the DAgger stage trains the
        final arms (and the later rounds' policies), and that time is training, not rollouts."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            wall = time.perf_counter() - t0
            self._moved += wall
            self._record(name, wall)

    def _record(self, name: str, wall_s: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + wall_s
        with open(self.out / "study.log", "a") as f:
            f.write(json.dumps({"stage": name, "wall_s": round(wall_s, 1),
                                "at": time.strftime("%Y-%m-%dT%H:%M:%S")}) + "\n")

    def _data_root(self, rnd: int = 0) -> Path:
        """Where the demos (``rnd`` 0) and DAgger round ``rnd`` live: ``continue_from``'s folder for its own."""
        return self.prev if self.prev is not None and rnd <= self.prev_rounds else self.out

    def demo(self, task: str) -> Path:
        return self._data_root() / "demos" / f"{task}.h5"

    def cache(self, bank: str, task: str) -> Path:
        return self._data_root() / "cache" / bank / f"{task}.h5"

    def run_dir(self, bank: str, arm: str) -> Path:
        return self.out / "train" / bank / arm

    def dagger_demo(self, bank: str, task: str, rnd: int = 1) -> Path:
        """A bank's DAgger episodes of round ``rnd``: rolled out by that bank's own previous-round memory arm (with
        ``share_across_banks``: the first bank's, for every bank)."""
        src = self.cfg.banks[0] if self.cfg.share_across_banks else bank
        return self._data_root(rnd) / "dagger" / src / ("" if rnd == 1 else f"round{rnd}") / f"{task}.h5"

    def dagger_cache(self, bank: str, task: str, rnd: int = 1) -> Path:
        return self._data_root(rnd) / "cache" / bank / f"dagger{'' if rnd == 1 else rnd}-{task}.h5"

    def init_weights(self, bank: str, arm: str) -> Path | None:
        """The checkpoint an arm trained here starts from: ``continue_from``'s arm of the same name (a round's
        policy: its memory arm); None for a study that starts from scratch."""
        return None if self.prev is None else self._prev_arm(self.prev, bank, arm)

    @staticmethod
    def _prev_arm(prev: Path, bank: str, arm: str) -> Path:
        """``continue_from``'s trained ``arm`` of ``bank``; refused if that study did not train it."""
        path = prev / "train" / bank / arm / "model.safetensors"
        if not path.is_file():
            raise FileNotFoundError(f"continue_from: {path} is not there (that study's {arm} arm is not trained)")
        return path

    def arms(self, bank: str) -> tuple[str, ...]:
        """The arms trained (and served from their own checkpoint) for ``bank``: memory and control, or with
        ``share_across_banks`` the memory arm alone for every bank after the first."""
        shared = self.cfg.share_across_banks and bank != self.cfg.banks[0]
        return ("memory",) if shared else ("memory", "control")

    def round_dir(self, bank: str, rnd: int) -> Path:
        """The memory arm that DAgger round ``rnd + 1`` rolls out: round 0 on the demos alone, round k on the demos
        and DAgger rounds 1..k (the final arms, ``memory``/``control``, are trained on every round)."""
        return self.out / "train" / bank / f"round{rnd}"

    # ------------------------------------------------------------------ stages
    def _continued(self, what: str) -> bool:
        if self.prev is not None:
            self.log(f"{what}: {self.prev}'s (continue_from)")
        return self.prev is not None

    def collect(self) -> None:
        c = self.cfg
        if self._continued("demos"):
            return
        for task in c.tasks:
            cams = collected_cameras(self.demo(task))
            if not cams:
                cams = c.collect_cameras
            elif cams != c.collect_cameras:
                self.log(f"{self.demo(task)}: collected with cameras {list(cams)}; its collection goes on with "
                         f"them (collect_cameras = {list(c.collect_cameras)} applies to new demo files)")
            self._run("collect", task, "--episodes", str(c.demos_per_task), "--workers", str(c.collect_workers),
                      "--seed-start", str(c.demo_seed_start), "--image-size", str(c.image_size),
                      "--cameras", *cams, *self.task_args(task), "-o", str(self.demo(task)), "--no-progress")

    def task_args(self, task: str) -> list[str]:
        """``--task-arg key=JSON`` for each of ``task``'s options (``dynamem collect`` and the DAgger rollouts)."""
        return [x for k, v in sorted(self.cfg.task_options.get(task, {}).items())
                for x in ("--task-arg", f"{k}={json.dumps(v)}")]

    def relabel(self) -> None:
        from .relabel import is_relabelled, relabel_file

        if self._continued("relabelled demos"):
            return
        for task in self.cfg.tasks:     # a re-run leaves labelled files (and so the caches built after) alone
            if not is_relabelled(self.demo(task)):
                self.log(f"relabel {self.demo(task)}: {json.dumps(relabel_file(self.demo(task)))}")

    def caches(self) -> None:
        if self._continued("caches"):
            return
        for bank in self.cfg.banks:
            for task in self.cfg.tasks:
                path = self.cache(bank, task)
                if path.exists() and path.stat().st_mtime >= self.demo(task).stat().st_mtime:
                    continue
                path.parent.mkdir(parents=True, exist_ok=True)
                self._run("memory", "cache", str(self.demo(task)), "-o", str(path), "--memory", bank, "--quiet")

    def _train_arm(self, bank: str, arm: str, out: Path, rounds: int) -> None:
        self._run(*self._train_args(bank, arm, out, rounds))

    def _train_job(self, bank: str, arm: str, out: Path, rounds: int) -> tuple[str, list[str], Path]:
        args = self._train_args(bank, arm, out, rounds)
        return ("dynamem " + " ".join(shlex.quote(a) for a in args), [sys.executable, "-m", "dynamem.cli", *args],
                out.parent / f"{out.name}.log")

    def _train_args(self, bank: str, arm: str, out: Path, rounds: int) -> list[str]:
        """``dynamem train`` of one arm on the demos and DAgger rounds 1..``rounds`` (0: the demos alone)."""
        c = self.cfg
        pairs: list[str] = []
        for task in c.tasks:
            pairs += ["--demos", str(self.demo(task)), "--cache", str(self.cache(bank, task))]
            for r in range(1, rounds + 1):
                pairs += ["--demos", str(self.dagger_demo(bank, task, r)),
                          "--cache", str(self.dagger_cache(bank, task, r))]
        init = self.init_weights(bank, arm)
        return ["train", *pairs, "--out", str(out), "--arm", arm, *(["--init-from", str(init)] if init else []),
                "--steps", str(c.steps), "--batch-size", str(c.batch_size), "--dim", str(c.dim),
                "--lr", str(c.lr), "--seed", str(c.seed), "--aux-progress", str(c.aux_progress),
                "--aux-past", str(c.aux_past), "--upweight", str(c.upweight),
                "--history-dropout", str(c.history_dropout), "--slot-dropout", str(c.slot_dropout),
                "--inject", "trunk" if (arm, c.inject) == ("control", "decision") else c.inject,
                "--belief-teacher", str(c.belief_teacher), "--aux-task", str(c.aux_task),
                *(["--head-scene"] if c.head_scene and c.inject == "belief" else []),
                *(["--head-prev-action"] if c.head_prev_action and c.inject == "belief" else []),
                *([] if c.prev_action else ["--no-prev-action"]),
                *(["--prev-action-dropout", str(c.prev_action_dropout)] if c.prev_action_dropout else []),
                "--gate-scale", str(c.gate_scale), "--mem-pool", str(c.mem_pool),
                "--aux-stage", str(c.aux_stage), "--threads", str(c.threads), "--no-progress",
                *(["--stream-frames"] if c.stream_frames else []),
                *(["--frames-cache", str(self.out / "frames")] if c.frames_cache else []),
                *(["--balance-tasks"] if c.balance_tasks else []),
                *(["--action-head", c.action_head] if c.action_head != "regression" else [])]

    def train(self) -> None:
        """Without DAgger: the final memory and control arms. With DAgger: round 0's memory arm (the policy the
        DAgger rollouts run); the final arms are trained by :meth:`dagger`."""
        c = self.cfg
        if not c.dagger_episodes:
            self._final_arms(rounds=0)
            return
        if self._continued("round 0"):
            return
        for bank in (c.banks[:1] if c.share_across_banks else c.banks):
            if c.dagger_round0:
                self.log(f"round 0: {c.dagger_round0} (dagger_round0), not trained here")
            else:
                self._train_arm(bank, "memory", self.round_dir(bank, 0), rounds=0)

    def _final_arms(self, rounds: int) -> None:
        """The final arms (:meth:`arms`) on demos + DAgger rounds 1..``rounds``: bank by bank, the two arms side
        by side; with ``share_across_banks`` every bank's arms in one batch (``jobs`` at once)."""
        if self.cfg.share_across_banks:   # the bank that reads the most slots first (the multibank's 96): longest job
            from ..memory.banks import BANK_CONFIGS
            jobs = [(b, a) for b in self.cfg.banks for a in self.arms(b)]
            batches = [sorted(jobs, key=lambda j: -BANK_CONFIGS[j[0]]().slots)]
        else:
            batches = [[(b, a) for a in self.arms(b)] for b in self.cfg.banks]
        for batch in batches:
            self._parallel([self._train_job(b, a, self.run_dir(b, a), rounds=rounds) for b, a in batch])

    def dagger(self) -> None:
        """``dagger_rounds`` DAgger rounds per bank. Round r rolls the memory arm of round r-1 (round 0: trained on
        the demos alone) out on ``dagger_episodes`` new seeds per task with the expert labelling every state
        (:mod:`dynamem.memvla.dagger`), relabels and caches them; between rounds the next rollout policy is
        trained on the demos and every round so far. Then the final memory and control arms are trained on demos
        + every round (the same data for both arms, side by side)."""
        c = self.cfg
        if not c.dagger_episodes:
            return
        if c.share_across_banks:        # the first bank's rounds, then every bank caches those episodes
            first = c.banks[0]
            for rnd in range(self.prev_rounds + 1, c.dagger_rounds + 1):
                if rnd > self.prev_rounds + 1:
                    with self._booked("train"):
                        self._train_arm(first, "memory", self.round_dir(first, rnd - 1), rounds=rnd - 1)
                self._dagger_round(first, rnd, self.round_policy(first, rnd))
                for bank in c.banks[1:]:
                    self._dagger_caches(bank, rnd)
            with self._booked("train"):
                self._final_arms(rounds=c.dagger_rounds)
            return
        for bank in c.banks:
            for rnd in range(self.prev_rounds + 1, c.dagger_rounds + 1):
                if rnd > self.prev_rounds + 1:
                    with self._booked("train"):
                        self._train_arm(bank, "memory", self.round_dir(bank, rnd - 1), rounds=rnd - 1)
                self._dagger_round(bank, rnd, self.round_policy(bank, rnd))
            with self._booked("train"):
                self._parallel([self._train_job(bank, arm, self.run_dir(bank, arm), rounds=c.dagger_rounds)
                                for arm in self.arms(bank)])

    def round_policy(self, bank: str, rnd: int) -> Path | str:
        """The checkpoint DAgger round ``rnd`` rolls out: round ``rnd - 1``'s memory arm, or for round 1 the
        ``dagger_round0`` checkpoint where one is given, or ``continue_from``'s memory arm for the first round run
        here (refused if it is not there). ``dagger_round0`` may list several checkpoints, comma-separated: the
        rollouts serve them as one ``memvla`` server does, each task by the first file whose prompts hold it (the
        main job's per-task models); every file must be there."""
        if rnd == 1 and self.cfg.dagger_round0:
            from .checkpoint import checkpoint_paths

            # checked only while a rollout is still to run (a resumed study need not keep the file)
            parts = self.check_round0() if self.round0_pending() else checkpoint_paths(self.cfg.dagger_round0)
            return Path(parts[0]) if len(parts) == 1 else ",".join(parts)
        if self.prev is not None and rnd == self.prev_rounds + 1:
            return self._prev_arm(self.prev, bank, "memory")
        return self.round_dir(bank, rnd - 1) / "model.safetensors"

    def round0_pending(self) -> bool:
        """Whether the DAgger stage will run and some task's round-1 rollout (by ``dagger_round0``) is not there."""
        return (bool(self.cfg.dagger_round0) and "dagger" in self.cfg.stages
                and any(not self.dagger_demo(self.cfg.banks[0], t, 1).exists() for t in self.cfg.tasks))

    def check_round0(self) -> list[str]:
        """``dagger_round0``'s files, checked before anything runs: each must exist, one server must be able to
        serve them together, and together they must know every prompt the study's tasks can give (a rollout of an
        unknown prompt would be refused by the server only once the DAgger stage starts, after the collection)."""
        from dynamem.sim_eval.tasks import get_task_class

        from .checkpoint import check_same_wire, checkpoint_paths, read_config

        spec = self.cfg.dagger_round0
        parts = checkpoint_paths(spec)
        if not parts:
            raise ValueError(f"dagger_round0 = {spec!r} names no checkpoint")
        for part in parts:
            if not Path(part).is_file():
                raise FileNotFoundError(f"dagger_round0 = {spec!r}: no such checkpoint {part!r} (give the path "
                                        f"of a memvla checkpoint, or dagger_round0 = \"\" to train round 0 here)")
        cfgs = [(part, read_config(part)) for part in parts]
        check_same_wire(cfgs)
        known = {p for _, cfg in cfgs for p in cfg.prompts}
        for task in self.cfg.tasks:
            missing = [p for p in get_task_class(task).instructions(**self.cfg.task_options.get(task, {}))
                       if p not in known]
            if missing:
                raise ValueError(f"dagger_round0 = {spec!r} cannot roll out {task}: no listed checkpoint knows "
                                 f"the prompt(s) {missing}; list one trained on {task}, or train round 0 here "
                                 f"(dagger_round0 = \"\")")
        return parts

    def _dagger_round(self, bank: str, rnd: int, ckpt: Path | str) -> None:
        from .relabel import is_relabelled, relabel_file

        c = self.cfg
        self._check_dagger_expert(bank, rnd)
        jobs = []
        # one process per task, cfg.jobs at once (a rollout is single-threaded); the longest first (a task's
        # demo file size stands for its episode length), so that the last one to finish is a short one
        by_length = sorted(c.tasks, key=lambda t: -self.demo(t).stat().st_size if self.demo(t).exists() else 0)
        for task in by_length:
            path = self.dagger_demo(bank, task, rnd)
            if path.exists():
                continue
            path.parent.mkdir(parents=True, exist_ok=True)
            args = ["--checkpoint", str(ckpt), "--task", task, "--episodes", str(c.dagger_episodes),
                    "--seed-start", str(c.dagger_seed(rnd)), "--beta", str(c.dagger_beta),
                    "--image-size", str(c.image_size), "--replan", str(c.replan), "--max-steps", str(c.horizon),
                    *self.task_args(task), "-o", str(path)]
            jobs.append(("python -m dynamem.memvla.dagger " + " ".join(shlex.quote(a) for a in args),
                         [sys.executable, "-m", "dynamem.memvla.dagger", *args],
                         path.with_name(f"{task}.log")))
        self._parallel(jobs)
        for task in c.tasks:
            path = self.dagger_demo(bank, task, rnd)
            if not is_relabelled(path):
                self.log(f"relabel {path}: {json.dumps(relabel_file(path))}")
        self._dagger_caches(bank, rnd)

    def _check_dagger_expert(self, bank: str, rnd: int) -> None:
        """Refuse a DAgger round before any rollout when today's expert, which labels its states, is not the one
        that wrote the task's demos (or the round's episodes already there): training refuses one task's data from
        two experts (``load_training_data``), and would otherwise find out only after the rollouts."""
        import h5py
        from dynamem.sim_eval.collect import expert_info, expert_of_file

        for task in self.cfg.tasks:
            today = expert_info(task)
            for path in (self.demo(task), self.dagger_demo(bank, task, rnd)):
                if not path.is_file():
                    continue
                with h5py.File(path, "r") as f:
                    wrote = expert_of_file(task, f["data"].attrs.get("expert") if "data" in f else None)
                if wrote != today:
                    raise ValueError(
                        f"{path} was written by the {task} expert {wrote}, but today's expert {today} would label "
                        f"DAgger round {rnd}: one task's demos and DAgger rounds must come from one expert. Collect "
                        f"the demos again in a new study folder, or run this study at the commit that wrote them")

    def _dagger_caches(self, bank: str, rnd: int) -> None:
        """``dynamem memory cache`` of round ``rnd``'s DAgger episodes with ``bank`` (rebuilt when older)."""
        for task in self.cfg.tasks:
            path = self.dagger_demo(bank, task, rnd)
            cache = self.dagger_cache(bank, task, rnd)
            if not cache.exists() or cache.stat().st_mtime < path.stat().st_mtime:
                self._run("memory", "cache", str(path), "-o", str(cache), "--memory", bank, "--quiet")

    def eval_config(self, bank: str) -> Path:
        """The ``dynamem eval`` TOML of one bank (written into the eval folder, so the run can be repeated)."""
        c = self.cfg
        seeds = eval_seed_list(c.eval_seeds)
        d = self.out / "eval" / bank
        d.mkdir(parents=True, exist_ok=True)
        mem_flags = ["--memory", bank, "--arg", "threads=1"]
        lines = [
            f"# written by `dynamem study` ({bank} bank): dynamem eval --config {d / 'eval.toml'}",
            "[eval]",
            f"tasks = {json.dumps(list(c.tasks))}",
            f"episodes_per_task = {len(seeds)}",
            f"seeds = {json.dumps(c.eval_seeds)}",
            f"shards = {c.eval_shards}",
            f"output = {json.dumps(str(d))}",
            'policy = "memvla"',
            "arms = " + json.dumps(["memory", "zeroed", *(["control=memvla-control"]
                                                           if "control" in self.arms(bank) else [])]),
            f"image_size = {c.image_size}",
            'cameras = ["agentview"]',
            f"replan = {c.replan}",
            f"video = {json.dumps(c.video)}",
            "resume = true",
            "report = false",
        ]
        if c.horizon:
            lines.append(f"horizon = {int(c.horizon)}")
        for task, opts in sorted(c.task_options.items()):
            lines += ["", f"[eval.task_options.{task}]", *(f"{k} = {json.dumps(v)}" for k, v in sorted(opts.items()))]
        for name, arm in (("memvla", "memory"), ("memvla-control", "control")):
            if arm not in self.arms(bank):
                continue
            ckpt = (self.run_dir(bank, arm) / "model.safetensors").resolve()
            lines += ["", "[[serve]]", 'backbone = "memvla"', f"name = {json.dumps(name)}",
                      f"flags = {json.dumps(mem_flags)}", "[serve.args]", f"checkpoint = {json.dumps(str(ckpt))}"]
        path = d / "eval.toml"
        write_text(path, "\n".join(lines) + "\n")
        return path

    def drop_frames(self) -> None:
        """Remove OUT/frames (``frames_cache``'s prepped frames, float32: about 9 GB for the five-task study) once
        the stage that trains the final arms has run to its end here; nothing after training reads it, and a later
        training rebuilds it from the demo files in minutes. ``keep_frames = true`` keeps it. A symlinked folder
        (frames kept on another disk) is the user's: left as it is."""
        c = self.cfg
        final = "dagger" if c.dagger_episodes else "train"
        d = self.out / "frames"
        if not c.frames_cache or c.keep_frames or final not in c.stages or not d.is_dir():
            return
        if d.is_symlink():
            self.log(f"frames: {d} is a link to {d.resolve()}; not removed (delete it there when done)")
            return
        size = sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
        shutil.rmtree(d)
        self.log(f"frames: removed {d} ({size / 1e9:.1f} GB), which only training reads (keep_frames = true "
                 f"keeps it)")

    def evaluate(self) -> None:
        for bank in self.cfg.banks:
            self._run("eval", "--config", str(self.eval_config(bank)))

    def report(self) -> None:
        for bank in self.cfg.banks:
            d = self.out / "eval" / bank
            self._run("report", str(d))
            try:
                sheet = contact_sheet(d, self.out / f"contact_sheet_{bank}.png")
                self.log(f"contact sheet: {sheet}")
            except (ValueError, OSError) as exc:
                self.log(f"no contact sheet for {bank}: {exc}")
        table = study_table(self.out, self.cfg)
        write_text(self.out / "study.json", json.dumps(table, indent=1))
        write_text(self.out / "study.md", render_study(table))
        self.log(render_study(table))

    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        write_text(self.out / "study_config.json", json.dumps(asdict(self.cfg), indent=1))
        t0 = time.perf_counter()
        if self.round0_pending():
            self.check_round0()
        self._stage("collect", self.collect)
        self._stage("relabel", self.relabel)
        self._stage("cache", self.caches)
        self._stage("train", self.train)
        self._stage("dagger", self.dagger)
        self.drop_frames()
        self._stage("eval", self.evaluate)
        self._stage("report", self.report)
        summary = {"out": str(self.out), "wall_s": round(time.perf_counter() - t0, 1),
                   "stages_s": {k: round(v, 1) for k, v in self.timings.items()}}
        self.log(json.dumps(summary))
        return summary


def study_table(out: Path, cfg: StudyConfig) -> dict:
    """Per bank, arm and task: n, successes, TSR and its Wilson 95% interval, CSR; from the eval results."""
    from dynamem.sim_eval.report import build_summary, load_records, wilson

    table: dict = {"banks": {}, "targets": {"memory": MEMORY_TARGET, "memoryless_ceiling": MEMORYLESS_CEILING},
                   "eval_seeds": cfg.eval_seeds, "demos_per_task": cfg.demos_per_task, "steps": cfg.steps}
    for bank in cfg.banks:
        d = out / "eval" / bank
        if not d.exists():
            continue
        records, _, _ = load_records([d])
        if not records:
            continue
        s = build_summary(records, cfg.tasks, ("memory", "zeroed", "control"))
        rows = {}
        for arm, cells in s["cells"].items():
            rows[arm] = {t: {"n": c["n"], "successes": c["successes"], "tsr": c["tsr"],
                             "tsr_ci": list(wilson(c["successes"], c["n"])), "csr": c["csr"]}
                         for t, c in cells.items()}
        table["banks"][bank] = rows
    first = table["banks"].get(cfg.banks[0], {})
    if cfg.share_across_banks and "control" in first:   # one control arm serves every bank (StudyConfig)
        for bank in cfg.banks[1:]:
            if bank in table["banks"]:
                table["banks"][bank]["control"] = first["control"]
        table["control_from"] = cfg.banks[0]
    return table


def contact_sheet(run_dir: Path, png: Path, arm: str = "memory", frames: int = 6,
                  tasks: tuple[str, ...] = ()) -> Path:
    """One success and one failure of ``arm`` (the recorded videos of an eval run), ``frames`` frames each;
    ``tasks``: pick from these tasks only (empty: any)."""
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from dynamem.sim_eval.results import read_run

    recs = [r for _, r in read_run(run_dir) if r.get("arm") == arm and r.get("video")
            and (not tasks or r.get("task") in tasks)]
    picks = [next((r for r in recs if r["success"]), None), next((r for r in recs if not r["success"]), None)]
    picks = [r for r in picks if r is not None]
    if not picks:
        raise ValueError(f"{run_dir}: no recorded videos of arm {arm!r}")
    fig, axes = plt.subplots(len(picks), frames, figsize=(2.0 * frames, 2.3 * len(picks)), squeeze=False)
    for row, r in zip(axes, picks):
        reader = imageio.get_reader(run_dir / r["video"])
        try:
            video = [f for f in reader]
        finally:
            reader.close()
        for j, (ax, i) in enumerate(zip(row, np.linspace(0, len(video) - 1, frames).astype(int))):
            ax.imshow(video[i])
            ax.axis("off")
            ax.set_title(f"t={i}" if j else f"{r['task']} seed {r['seed']}, "
                         f"{'success' if r['success'] else 'failure'} (CSR {r['csr']:.0f}); t=0", fontsize=7,
                         loc="center" if j else "left")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png


def render_study(table: dict) -> str:
    lines = ["# memvla study", "",
             (f"Evaluation seeds {table['eval_seeds']}, {table['demos_per_task']} demos per task, "
              f"{table['steps']} training steps. TSR % [Wilson 95%] (successes/n)."), "",
             "| bank | arm | " + " | ".join(ALL_TASKS) + " |", "|" + " --- |" * (len(ALL_TASKS) + 2)]
    for bank, rows in table["banks"].items():
        for arm in ("memory", "zeroed", "control"):
            if arm not in rows:
                continue
            cells = []
            for t in ALL_TASKS:
                c = rows[arm].get(t)
                cells.append("—" if c is None else
                             f"{c['tsr']:.0f} [{c['tsr_ci'][0]:.0f}, {c['tsr_ci'][1]:.0f}] ({c['successes']}/{c['n']})")
            src = table.get("control_from")
            label = f"{arm} ({src}'s)" if arm == "control" and src not in (None, bank) else arm
            lines.append(f"| {bank} | {label} | " + " | ".join(cells) + " |")
    if table.get("control_from"):
        lines += ["", (f"One control arm, trained with the {table['control_from']} bank, serves every bank's "
                       "control row (share_across_banks: its memory is zeroed throughout training, so no bank "
                       "reaches its actions).")]
    lines += ["", "Targets: memory arm >= " + ", ".join(f"{t} {v:.0f}" for t, v in MEMORY_TARGET.items()) +
              "; zeroed and control arms <= memoryless ceiling + 10 (" +
              ", ".join(f"{t} {v + 10:.0f}" for t, v in MEMORYLESS_CEILING.items()) + ")."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- CLI
def register(sub) -> None:
    p = sub.add_parser("study", help="the memvla study: collect, cache, train memory+control, eval 3 arms, report",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TOML file with a [study] table (configs/study.toml)")
    for f in fields(StudyConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "task_options":     # a table of tables: the TOML file only
            continue
        if f.name in ("tasks", "banks", "stages", "collect_cameras"):
            p.add_argument(flag, nargs="+", default=None)
        elif f.type in ("int", int):
            p.add_argument(flag, type=int, default=None)
        elif f.type in ("float", float):
            p.add_argument(flag, type=float, default=None)
        elif f.type in ("bool", bool):
            p.add_argument(flag, choices=("true", "false"), default=None, type=str.lower)
        else:
            p.add_argument(flag, default=None)
    p.set_defaults(func=_cli, resumable=True)


def load_study_config(path: Path | None, args: argparse.Namespace | None = None) -> StudyConfig:
    from dynamem.config import load_toml, merge_into

    conf = load_toml(path, ("study",))
    table = dict(conf.get("study", {}))
    flags = {}
    for f in fields(StudyConfig):
        v = getattr(args, f.name, None) if args is not None else None
        if v is not None:
            flags[f.name] = (v == "true") if f.type in ("bool", bool) else v
    for k in ("tasks", "banks", "stages", "collect_cameras"):
        for src in (table, flags):
            if k in src and isinstance(src[k], str):
                src[k] = [src[k]]           # `collect_cameras = "agentview"`: one name, not its letters
            if k in src:
                src[k] = tuple(x for item in src[k] for x in str(item).replace(",", " ").split())
    return merge_into(StudyConfig, f"{path or 'flags'} [study]", table, flags)


def _stop(proc: subprocess.Popen, grace_s: float = 30.0) -> None:
    """SIGTERM a child (so it can stop its own workers and servers), SIGKILL it after ``grace_s``."""
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _cli(args) -> int:
    from dynamem.lifetime import sigterm_exits

    # SIGTERM (``kill``, a batch scheduler's preemption) as SystemExit, so that the running children are terminated
    # on the way out (:func:`_stop`, from :meth:`Study._parallel` and :meth:`Study._run`) instead of being left
    # orphaned by the default action; a second SIGTERM does not cut that short
    try:
        with sigterm_exits():
            cfg = load_study_config(args.config, args)
            Study(cfg).run()
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        print(f"dynamem study: {exc}", file=sys.stderr)
        return 2
    return 0
