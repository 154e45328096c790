"""Sharded rollout evaluation: a plan, a deterministic partition, shard workers, resume, embedded servers.

Layout of a run directory ``runs/X``::

    run.json                       the plan (tasks, seeds, arms, rollout config) — shards must agree on it
    results/shard-<i>-of-<N>.jsonl one record per finished episode, appended durably (sim_eval.results)
    videos/<arm>/<task>/seed<S>-<success|failure>.mp4
    logs/                          embedded servers' and shard workers' output

Work items are ``(task, seed, arm)`` in a canonical order (tasks as given, seeds ascending, arms as given);
shard ``i`` of ``N`` takes items ``i, i + N, i + 2N, ...`` — a partition for every N (each item in exactly
one shard), balanced to within one item, and mixing tasks so shards finish together. A shard skips items
already recorded in *any* results file of the run directory, so ``--resume`` after a kill (of one shard or
of everything) neither loses nor redoes an episode, even with a different N.

``dynamem eval --shards N`` starts N worker processes (``dynamem eval --plan run.json --shard i/N``, each a
thin client: PolicyClient + ActionChunkBroker) and, with ``--serve BACKBONE``, the policy servers they talk
to (``python -m dynamem.cli serve ...``, started the way a user starts one: peer-mode Zenoh on loopback).
"""

from __future__ import annotations

import json
import os
import queue
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .results import ResultsWriter, episode_key, read_results, read_run
from .rollout import ArmSpec, EpisodeRunner, RolloutConfig, video_dir, write_video

__all__ = [
    "PLAN_FILE",
    "EmbeddedServer",
    "EvalPlan",
    "ServeSpec",
    "format_summary",
    "parse_seeds",
    "parse_shard",
    "run_eval",
    "run_shard",
    "shard_items",
    "summarize",
    "work_items",
]

PLAN_FILE = "run.json"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


# --------------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class ServeSpec:
    """An embedded server: ``dynamem serve BACKBONE --name NAME --arg k=v ... FLAGS``."""

    backbone: str
    name: str | None = None
    args: Mapping[str, str] = field(default_factory=dict)
    flags: tuple[str, ...] = ()

    @property
    def policy(self) -> str:
        return self.name or self.backbone

    def to_json(self) -> dict:
        return {"backbone": self.backbone, "name": self.policy, "args": dict(self.args), "flags": list(self.flags)}


@dataclass(frozen=True)
class EvalPlan:
    """Everything that defines *what* a run evaluates (its identity) plus *where* to reach the servers.

    ``connect`` maps a policy name to the Zenoh endpoints its server listens on (``"*"``: any policy);
    it is not part of the identity, so shards on other machines may reach the same servers differently.
    """

    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    arms: tuple[ArmSpec, ...]
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    namespace: str = "default"
    connect: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: {"*": (DEFAULT_ENDPOINT,)})
    timeout_s: float = 30.0

    def __post_init__(self):
        if not self.tasks:
            raise ValueError("no tasks to evaluate: give --tasks")
        if not self.seeds:
            raise ValueError("no seeds: give --seeds or --episodes-per-task")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds must be distinct")
        names = [a.name for a in self.arms]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"arms must be a non-empty list of distinct names, got {names}")

    def identity(self) -> dict:
        return {"tasks": list(self.tasks), "seeds": list(self.seeds), "arms": [a.to_json() for a in self.arms],
                "rollout": self.rollout.to_json()}

    def to_json(self) -> dict:
        return {**self.identity(), "namespace": self.namespace,
                "connect": {k: list(v) for k, v in self.connect.items()}, "timeout_s": self.timeout_s}

    @classmethod
    def from_json(cls, m: Mapping) -> EvalPlan:
        return cls(tasks=tuple(m["tasks"]), seeds=tuple(int(s) for s in m["seeds"]),
                   arms=tuple(ArmSpec.from_json(a) for a in m["arms"]),
                   rollout=RolloutConfig.from_json(m["rollout"]), namespace=str(m.get("namespace", "default")),
                   connect={k: tuple(v) for k, v in m.get("connect", {"*": [DEFAULT_ENDPOINT]}).items()},
                   timeout_s=float(m.get("timeout_s", 30.0)))

    def endpoints_for(self, policy: str) -> tuple[str, ...]:
        return tuple(self.connect.get(policy) or self.connect.get("*") or (DEFAULT_ENDPOINT,))


def parse_seeds(text: str | Sequence[int] | None, episodes: int | None = None) -> tuple[int, ...]:
    """``"100-109"``, ``"1,5,9"``, ``"100-104,200"`` or a list; ``episodes`` takes the first n.

    Without seeds, ``episodes`` n gives seeds ``0..n-1``.
    """
    if text is None or text == "":
        if not episodes:
            raise ValueError("give --seeds or --episodes-per-task")
        return tuple(range(int(episodes)))
    if isinstance(text, (list, tuple)):
        seeds = [int(s) for s in text]
    else:
        seeds = []
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError(f"seed range {part!r} is empty (end before start)")
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    if episodes is not None:
        if episodes > len(seeds):
            raise ValueError(f"--episodes-per-task {episodes} needs at least that many seeds; --seeds gives "
                             f"{len(seeds)}")
        seeds = seeds[: int(episodes)]
    return tuple(seeds)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` -> (i, N) with 0 <= i < N."""
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"--shard wants i/N (e.g. 0/2), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text}: need 0 <= i < N")
    return i, n


def work_items(plan: EvalPlan) -> list[tuple[str, int, str]]:
    """Every (task, seed, arm) of the plan, in the canonical order the partition is defined on."""
    return [(t, s, a.name) for t in plan.tasks for s in sorted(plan.seeds) for a in plan.arms]


def shard_items(items: Sequence, shard: int, num_shards: int) -> list:
    """Shard ``shard`` of ``num_shards``: items ``shard, shard + N, ...`` (a partition for every N)."""
    if num_shards < 1 or not 0 <= shard < num_shards:
        raise ValueError(f"shard {shard} of {num_shards}: need 0 <= shard < num_shards")
    return list(items[shard::num_shards])


def write_or_check_plan(run_dir: Path, plan: EvalPlan, resume: bool, shard: tuple[int, int] | None = None) -> None:
    """Write ``run.json``; an existing one must describe the same experiment (same identity).

    Without ``resume``, finished episodes already in the directory are refused (in ``--shard i/N`` mode only
    that shard's own file counts, so shards of one run may share a directory).
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / PLAN_FILE
    if path.exists():
        old = json.loads(path.read_text())
        have = EvalPlan.from_json(old).identity()
        if have != plan.identity():
            diff = sorted(k for k in have if have[k] != plan.identity()[k])
            raise SystemExit(f"{path} describes a different run (differs in {', '.join(diff)}); use a new -o "
                             "directory or the same flags")
        if shard is None:
            done = sum(1 for _ in read_run(run_dir))
        else:
            done = len(read_results(run_dir / "results" / shard_file(*shard)))
        if done and not resume:
            raise SystemExit(f"{run_dir} already holds {done} finished episodes; pass --resume to continue the "
                             "run (nothing is redone), or use a new -o directory")
    # (re)write atomically: the connect endpoints may change between a run and its resume
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(plan.to_json(), indent=2))
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------- worker
class _Progress:
    """Progress for one shard: a tqdm bar (interactive) or JSON lines on stdout (under a parent)."""

    def __init__(self, mode: str, total: int, desc: str):
        self.mode, self.bar = mode, None
        if mode == "bar":
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                self.mode = "none"

    def event(self, **ev) -> None:
        if self.mode == "jsonl":
            sys.stdout.write(json.dumps(ev) + "\n")
            sys.stdout.flush()
        elif self.bar is not None and ev.get("event") == "episode":
            self.bar.update(1)
            self.bar.set_postfix_str(f"{ev['task']} s{ev['seed']} {ev['arm']}: "
                                     f"{'ok' if ev['success'] else 'fail'} {ev['steps']} st")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _clients(plan: EvalPlan, arms: Iterable[ArmSpec]):
    """One PolicyClient per arm; arms reaching the same endpoints share one Zenoh session."""
    from dynamem.client import ClientConfig, PolicyClient
    from dynamem.protocol.transport import ZenohOptions, open_session

    sessions: dict[tuple, Any] = {}
    clients: dict[str, Any] = {}
    for arm in arms:
        eps = plan.endpoints_for(arm.policy)
        if eps not in sessions:
            sessions[eps] = open_session(ZenohOptions(mode="client", connect=eps))
        cfg = ClientConfig(policy=arm.policy, namespace=plan.namespace,
                           zenoh=ZenohOptions(mode="client", connect=eps), timeout_s=plan.timeout_s,
                           discover_timeout_s=max(plan.timeout_s, 20.0), request_options=dict(arm.options))
        c = PolicyClient(cfg, session=sessions[eps])
        c.connect()
        clients[arm.name] = c
    return clients, list(sessions.values())


def _existing_videos(run_dir: Path, arm: str, task: str) -> set[str]:
    d = video_dir(run_dir, arm, task)
    out = set()
    if d.is_dir():
        for p in d.glob("seed*-*.mp4"):
            out.add(p.stem.rsplit("-", 1)[1])
    return out


def shard_file(shard: int, num_shards: int) -> str:
    return f"shard-{shard}-of-{num_shards}.jsonl"


def run_shard(plan: EvalPlan, run_dir: str | Path, shard: int = 0, num_shards: int = 1, *,
              progress: str = "bar", max_episodes: int | None = None) -> int:
    """Run this shard's items that are not yet recorded. Returns the number of episodes that errored.

    ``max_episodes``: stop after that many (benchmarks, tests). Errored episodes are not recorded (so a
    ``--resume`` retries them) and are reported; the shard goes on with its next item.
    """
    from dynamem.sim_eval.backbones import wants_privileged

    run_dir = Path(run_dir)
    mine = shard_items(work_items(plan), shard, num_shards)
    done = {episode_key(r) for _, r in read_run(run_dir)}
    todo = [it for it in mine if (it[2], it[0], it[1]) not in done]
    if max_episodes is not None:
        todo = todo[:max_episodes]
    prog = _Progress(progress, len(todo), f"shard {shard}/{num_shards}")
    prog.event(event="start", shard=shard, num_shards=num_shards, items=len(mine), done=len(mine) - len(todo),
               todo=len(todo), pid=os.getpid())
    if not todo:
        prog.event(event="end", shard=shard, errors=0, episodes=0)
        prog.close()
        return 0
    arms = {a.name: a for a in plan.arms}
    used = [arms[n] for n in dict.fromkeys(it[2] for it in todo)]
    clients, sessions = _clients(plan, used)
    privileged = {name: wants_privileged(c.spec) for name, c in clients.items()}
    runner = EpisodeRunner(plan.rollout)
    writer = ResultsWriter(run_dir / "results" / shard_file(shard, num_shards))
    video = plan.rollout.video
    errors = 0
    ran = 0
    parent = os.getppid()
    try:
        for task, seed, arm_name in todo:
            if progress == "jsonl" and os.getppid() != parent:
                break  # our eval parent is gone: stop rather than race a resumed run
            arm = arms[arm_name]
            have = _existing_videos(run_dir, arm_name, task) if video == "first" else set()
            record = video == "all" or (video == "first" and not {"success", "failure"} <= have)
            eid = f"{arm_name}-{task}-{seed}-{uuid.uuid4().hex[:8]}"
            try:
                rec, frames = runner.run(clients[arm_name], arm, task, seed, episode_id=eid,
                                         record_frames=record, privileged=privileged[arm_name])
            except Exception as exc:  # noqa: BLE001 - report, leave unrecorded, go on
                errors += 1
                prog.event(event="error", shard=shard, task=task, seed=seed, arm=arm_name,
                           error=f"{type(exc).__name__}: {exc}")
                if progress != "jsonl":
                    print(f"episode {task} seed {seed} arm {arm_name} failed: {type(exc).__name__}: {exc}",
                          file=sys.stderr)
                continue
            rec["shard"] = f"{shard}/{num_shards}"
            outcome = "success" if rec["success"] else "failure"
            rec["video"] = None
            if frames and (video == "all" or outcome not in have):
                path = video_dir(run_dir, arm_name, task) / f"seed{seed:06d}-{outcome}.mp4"
                write_video(path, frames)
                rec["video"] = str(path.relative_to(run_dir))
            writer.append(rec)
            ran += 1
            prog.event(event="episode", shard=shard, task=task, seed=seed, arm=arm_name, success=rec["success"],
                       csr=rec["csr"], steps=rec["steps"], wall_s=rec["wall_s"])
    finally:
        writer.close()
        runner.close()
        for c in clients.values():
            c.close()
        for s in sessions:
            s.close()
    prog.event(event="end", shard=shard, errors=errors, episodes=ran)
    prog.close()
    return errors


# --------------------------------------------------------------------------------------------- servers
def _die_with_parent() -> None:
    """preexec_fn: have the kernel SIGTERM this child when the eval parent dies (even by kill -9), so no
    orphaned worker keeps recording episodes that a resumed run also does, and no embedded server lingers."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:  # not Linux: the workers' own parent check still stops them between episodes
        pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EmbeddedServer:
    """``python -m dynamem.cli serve ...`` in a subprocess on a free loopback port (peer-mode Zenoh)."""

    def __init__(self, spec: ServeSpec, namespace: str, log_path: Path, port: int | None = None):
        self.spec = spec
        self.namespace = namespace
        self.endpoint = f"tcp/127.0.0.1:{port or free_port()}"
        self.log_path = log_path
        args = [sys.executable, "-m", "dynamem.cli", "serve", spec.backbone, "--listen", self.endpoint,
                "--namespace", namespace, "--name", spec.policy]
        for k, v in spec.args.items():
            args += ["--arg", f"{k}={v}"]
        args += list(spec.flags)
        self.argv = args
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "ab")
        env = {**os.environ, "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     preexec_fn=_die_with_parent)

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        from dynamem.client import discover_servers
        from dynamem.protocol.transport import ZenohOptions, open_session

        deadline = time.monotonic() + timeout_s
        z = None
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise SystemExit(f"embedded server {self.spec.policy!r} exited with {self.proc.returncode}; "
                                     f"its log: {self.log_path}\n{self._tail()}")
                try:
                    if z is None:
                        z = open_session(ZenohOptions(mode="client", connect=(self.endpoint,)))
                    if discover_servers(z, self.namespace, self.spec.policy, timeout_s=0.5):
                        return
                except RuntimeError:
                    pass
                time.sleep(0.2)
            raise SystemExit(f"embedded server {self.spec.policy!r} not discoverable within {timeout_s:g} s; "
                             f"log: {self.log_path}")
        finally:
            if z is not None:
                z.close()

    def _tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_bytes()[-n:].decode("utf-8", "replace")
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


# --------------------------------------------------------------------------------------------- parent
def _spawn_worker(plan_path: Path, run_dir: Path, shard: int, n: int, log_dir: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "dynamem.cli", "eval", "--plan", str(plan_path), "-o", str(run_dir),
            "--shard", f"{shard}/{n}", "--progress", "jsonl", "--resume"]
    log_dir.mkdir(parents=True, exist_ok=True)
    err = open(log_dir / f"shard-{shard}-of-{n}.log", "ab")
    env = {**os.environ, "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1"),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, env=env, text=True, bufsize=1,
                         preexec_fn=_die_with_parent)
    p._dynamem_log = err  # closed by the parent when the worker ends
    return p


def run_eval(plan: EvalPlan, run_dir: str | Path, num_shards: int, *, serve: Sequence[ServeSpec] = (),
             resume: bool = False, progress: bool = True) -> int:
    """Start the embedded servers (if any), N shard workers, follow them, print the summary. Exit code."""
    run_dir = Path(run_dir)
    servers: list[EmbeddedServer] = []
    workers: list[subprocess.Popen] = []
    t0 = time.perf_counter()

    def _terminate(signum, frame):  # SIGTERM: stop workers and servers too (the finally below)
        raise SystemExit(128 + signum)

    main = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, _terminate) if main else None
    try:
        if serve:
            connect = dict(plan.connect)
            for spec in serve:
                s = EmbeddedServer(spec, plan.namespace, run_dir / "logs" / f"server-{spec.policy}.log")
                servers.append(s)
                connect[spec.policy] = (s.endpoint,)
            for s in servers:
                s.wait_ready()
                print(f"embedded server {s.spec.policy!r} ({s.spec.backbone}) on {s.endpoint}", flush=True)
            plan = EvalPlan(plan.tasks, plan.seeds, plan.arms, plan.rollout, plan.namespace, connect,
                            plan.timeout_s)
            missing = sorted({a.policy for a in plan.arms} - {s.policy for s in serve})
            if missing and "*" not in plan.connect:
                raise SystemExit(f"arms use policies {missing} that no --serve starts and no --connect reaches")
        write_or_check_plan(run_dir, plan, resume)
        plan_path = run_dir / PLAN_FILE
        items = work_items(plan)
        done_before = {episode_key(r) for _, r in read_run(run_dir)}
        total = len(items)
        events: queue.Queue = queue.Queue()
        for i in range(num_shards):
            w = _spawn_worker(plan_path, run_dir, i, num_shards, run_dir / "logs")
            workers.append(w)
            threading.Thread(target=_pump, args=(i, w, events), daemon=True).start()
        bar = None
        if progress:
            try:
                from tqdm import tqdm

                bar = tqdm(total=total, initial=len(done_before & {(a, t, s) for t, s, a in items}),
                           desc=f"eval {num_shards} shard(s)", unit="ep", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                bar = None
        ended, errors, ok, fails = 0, 0, 0, 0
        while ended < num_shards:
            try:
                shard, ev = events.get(timeout=1.0)
            except queue.Empty:
                continue
            kind = ev.get("event")
            if kind == "episode":
                ok += bool(ev["success"])
                fails += not ev["success"]
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"success {ok}/{ok + fails}")
            elif kind == "error":
                errors += 1
                msg = f"shard {shard}: {ev['task']} seed {ev['seed']} arm {ev['arm']}: {ev['error']}"
                (bar.write(msg) if bar is not None else print(msg, file=sys.stderr))
            elif kind == "exit":
                ended += 1
                if ev["rc"] != 0:
                    errors += 1
                    msg = (f"shard {shard} exited with {ev['rc']}; its log: "
                           f"{run_dir / 'logs' / f'shard-{shard}-of-{num_shards}.log'}")
                    (bar.write(msg) if bar is not None else print(msg, file=sys.stderr))
        if bar is not None:
            bar.close()
    finally:
        for w in workers:
            if w.poll() is None:
                w.terminate()
                try:
                    w.wait(10)
                except subprocess.TimeoutExpired:
                    w.kill()
            w._dynamem_log.close()
        for s in servers:
            s.stop()
        if main:
            signal.signal(signal.SIGTERM, old_term)
    records = [r for _, r in read_run(run_dir)]
    print(format_summary(summarize(records), wall_s=time.perf_counter() - t0, num_shards=num_shards))
    missing = len(items) - len({episode_key(r) for r in records} & {(a, t, s) for t, s, a in items})
    if missing:
        print(f"{missing} episode(s) of the plan are not recorded; rerun with --resume to finish them",
              file=sys.stderr)
    return 1 if (errors or missing) else 0


def _pump(shard: int, proc: subprocess.Popen, events: queue.Queue) -> None:
    for line in proc.stdout:
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            events.put((shard, json.loads(line)))
        except ValueError:
            continue
    events.put((shard, {"event": "exit", "rc": proc.wait()}))


# --------------------------------------------------------------------------------------------- summary
def summarize(records: Sequence[Mapping]) -> dict:
    """{arm: {task: {n, csr, tsr, steps, wall_s, rtt_ms}}} means over episodes."""
    import numpy as np

    out: dict[str, dict[str, dict]] = {}
    for r in records:
        out.setdefault(r["arm"], {}).setdefault(r["task"], []).append(r)
    res: dict[str, dict[str, dict]] = {}
    for arm, tasks in out.items():
        res[arm] = {}
        for task, rs in tasks.items():
            rtts = [r["server"]["rtt_ms"] for r in rs if r.get("server", {}).get("rtt_ms") is not None]
            res[arm][task] = {"n": len(rs), "csr": float(np.mean([r["csr"] for r in rs])),
                              "tsr": float(np.mean([r["tsr"] for r in rs])),
                              "steps": float(np.mean([r["steps"] for r in rs])),
                              "wall_s": float(np.sum([r["wall_s"] for r in rs])),
                              "rtt_ms": float(np.mean(rtts)) if rtts else None}
    return res


def format_summary(summary: Mapping, wall_s: float | None = None, num_shards: int | None = None) -> str:
    lines = ["", f"{'arm':<14} {'task':<14} {'n':>3} {'CSR %':>7} {'TSR %':>7} {'steps':>7} {'rtt ms':>7}"]
    n_total = 0
    for arm in summary:
        for task, s in summary[arm].items():
            n_total += s["n"]
            rtt = f"{s['rtt_ms']:.2f}" if s["rtt_ms"] is not None else "-"
            lines.append(f"{arm:<14} {task:<14} {s['n']:>3} {s['csr']:>7.1f} {s['tsr']:>7.1f} "
                         f"{s['steps']:>7.1f} {rtt:>7}")
    if wall_s is not None:
        lines.append(f"{n_total} episodes recorded; this invocation took {wall_s:.1f} s"
                     + (f" with {num_shards} shard(s)" if num_shards else ""))
    return "\n".join(lines)


def split_flags(text: str | Sequence[str] | None) -> tuple[str, ...]:
    if not text:
        return ()
    if isinstance(text, str):
        return tuple(shlex.split(text))
    out: list[str] = []
    for t in text:
        out.extend(shlex.split(t))
    return tuple(out)
