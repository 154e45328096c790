"""``dynamem eval --ray [ADDRESS|auto|local]``: the plan's work items as Ray tasks, results streamed to the driver.

The same plan (``run.json``) and partition as local sharding (:mod:`~dynamem.sim_eval.plan`): the driver takes
the items of its share (``--shard i/N``, or all of them), skips those already recorded in any results file of
the run (``--resume`` is unchanged), and submits each remaining ``(task, seed, arm)`` as one Ray task. A task
returns its episode's record and, when the run wants that episode's video, the MP4's bytes; the driver alone
writes ``results/shard-<i>-of-<N>.jsonl`` (one fsynced line per episode, as a shard worker does) and
``videos/``, so the workers need no shared filesystem.

Nothing is lost or doubled: a task whose worker process dies (killed, OOM, node lost) is retried by Ray up to
``max_retries`` times and recorded only when one attempt returns; the driver records each item at most once.
An episode that raises is not retried (it is a policy/server error, like a shard's): it is noted in
``logs/errors-<i>-of-<N>.jsonl`` and left unrecorded for ``--resume``.

Each Ray worker process keeps one set of PolicyClients (one long-lived Zenoh session per endpoint set, so a
server sees one client process per worker, not one per episode: docs/operations.md, shared memory) and one env
per task, reused by the tasks it runs. The workers dial ``plan.connect`` (embedded ``--serve`` servers on the
driver's loopback ports: a local Ray instance only) or ``--ray-connect`` (e.g. a Zenoh router on the head node
for a multi-node cluster). Task arguments and results are plain data (JSON text and bytes).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import tempfile
import time
import uuid
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dynamem.atomic import write_bytes

from .plan import EvalPlan, ServeSpec, shard_file, shard_items, work_items, write_or_check_plan
from .results import ResultsWriter, episode_key, read_run
from .rollout import paired_seeds, video_dir

__all__ = ["FAULT_ENV", "RAY_DEFAULT", "run_ray_eval"]

log = logging.getLogger("dynamem.sim_eval")

# ``--ray`` without a value: ``ray.init()``'s own choice (RAY_ADDRESS, else a cluster started on this machine
# with ``ray start``, else a new local instance).
RAY_DEFAULT = "default"
# Test hook (tests/sim_eval/test_ray_eval.py): ``kill:TASK:SEED:ARM:STEP:MARKER`` makes the worker running that
# item SIGKILL itself at env step STEP of its first attempt (the one that creates the file MARKER).
FAULT_ENV = "DYNAMEM_RAY_FAULT"
_PASS_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS", FAULT_ENV)


# ------------------------------------------------------------------------------------------------ worker side
_WORKERS: dict[str, Any] = {}  # per Ray worker process: plan JSON -> _Worker (clients + envs kept between tasks)


class _Worker:
    """One Ray worker process's clients (every arm of the plan) and env runner."""

    def __init__(self, plan: EvalPlan):
        from dynamem.sim_eval.backbones import wants_privileged

        from .rollout import EpisodeRunner
        from .shard import _clients

        self.plan = plan
        self.arms = {a.name: a for a in plan.arms}
        self.clients, self.sessions = _clients(plan, plan.arms)
        self.privileged = {name: wants_privileged(c.spec) for name, c in self.clients.items()}
        self.runner = EpisodeRunner(plan.rollout)

    def close(self) -> None:
        from .shard import _close

        self.runner.close()
        _close(self.clients, self.sessions)


def _fault_step(task: str, seed: int, arm: str) -> int | None:
    """The env step at which this item's first attempt kills its worker (FAULT_ENV), or None."""
    spec = os.environ.get(FAULT_ENV, "")
    if not spec.startswith("kill:"):
        return None
    _, t, s, a, step, marker = spec.split(":", 5)
    if (t, int(s), a) != (task, int(seed), arm):
        return None
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return None  # a retry: run normally
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    return int(step)


def _encode_video(frames: list) -> bytes:
    from .rollout import write_video

    with tempfile.TemporaryDirectory(prefix="dynamem-video-") as d:
        return write_video(Path(d) / "v.mp4", frames).read_bytes()


def run_item(plan_json: str, task: str, seed: int, arm_name: str, record_frames: bool) -> dict:
    """One work item inside a Ray worker: ``{"record": ..., "video": bytes | None}``, or ``{"error": line}``
    (the episode raised), or ``{"unreachable": {...}}`` (a server cannot be reached at all), or
    ``{"fatal": line}`` (no item of the plan can run here, e.g. chunks too short for ``--lead``)."""
    from .shard import ServerUnreachable, ShardFatal

    w = _WORKERS.get(plan_json)
    if w is None:
        while _WORKERS:  # a long-lived cluster's worker moving on to another run keeps only the new one's state
            _WORKERS.popitem()[1].close()
        try:
            w = _WORKERS[plan_json] = _Worker(EvalPlan.from_json(json.loads(plan_json)))
        except ServerUnreachable as exc:
            return {"unreachable": {"policy": exc.policy, "endpoints": list(exc.endpoints), "cause": exc.cause}}
        except ShardFatal as exc:  # e.g. chunks too short for --lead: the same line for every item
            return {"fatal": str(exc)}
        except Exception as exc:  # noqa: BLE001 - one line to the driver, not a remote traceback
            return {"error": f"{type(exc).__name__}: {exc}"[:500]}
    eid = f"{arm_name}-{task}-{seed}-{uuid.uuid4().hex[:8]}"
    try:
        env = w.runner.env(task)
    except Exception as exc:  # noqa: BLE001 - e.g. robosuite missing on this node
        return {"error": f"{type(exc).__name__}: {exc}"[:500]}
    kill_at = _fault_step(task, seed, arm_name)
    if kill_at is not None:
        real_step, count = env.step, [0]

        def step(action):
            count[0] += 1
            if count[0] >= kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return real_step(action)

        env.step = step
    try:
        rec, frames = w.runner.run(w.clients[arm_name], w.arms[arm_name], task, seed, episode_id=eid,
                                   record_frames=record_frames, privileged=w.privileged[arm_name])
    except Exception as exc:  # noqa: BLE001 - reported to the driver as one line, left unrecorded
        return {"error": f"{type(exc).__name__}: {exc}"[:500]}
    finally:
        if kill_at is not None:
            del env.step  # the class's step again
    rec["worker"] = {"host": os.uname().nodename, "pid": os.getpid()}
    return {"record": rec, "video": _encode_video(frames) if frames else None}


class ServerActor:
    """``--ray-serve [GPUS]``: one ``[[serve]]`` server as a Ray actor (``num_gpus`` GPUS): ``dynamem serve`` in a
    child of the actor's process on the node Ray places it (stopped by the kernel if the actor dies), listening on
    that node's loopback and, with ``--ray-connect``, joined to the router so workers on other nodes reach it."""

    def __init__(self, spec: dict, namespace: str, connect: Sequence[str] = ()):
        from dynamem.client.launch import ServerProcess


        extra: list[str] = []
        for k, v in spec["args"].items():
            extra += ["--arg", f"{k}={v}"]
        extra += list(spec["flags"])
        for ep in connect:
            extra += ["--connect", ep]
        self.log = Path(tempfile.mkdtemp(prefix="dynamem-ray-serve-")) / "server.log"
        self.sp = ServerProcess(spec["backbone"], *extra, namespace=namespace, name=spec["name"],
                                env={"LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}, log_path=self.log,
                                die_with_parent=True)
        self.sp.start(wait=False)

    def ready(self, timeout_s: float = 60.0) -> dict:
        """``{"endpoint", "host", "pid"}`` once the server answers its meta, else ``{"error", "log"}``."""
        try:
            self.sp.wait_ready(timeout_s)
        except (RuntimeError, TimeoutError) as exc:
            return {"error": f"{type(exc).__name__}: {str(exc)[:300]}", "log": self.sp.output()[-3000:]}
        return {"endpoint": self.sp.endpoint, "host": os.uname().nodename, "pid": self.sp.proc.pid}

    def stop(self) -> int | None:
        return self.sp.stop(timeout_s=20.0)


# ------------------------------------------------------------------------------------------------ driver side
def _ray():
    try:
        import ray
    except ImportError:
        raise SystemExit("dynamem eval --ray needs Ray: pip install 'dynamem[ray]'") from None
    return ray


def _init(ray, address: str, num_cpus: int | None) -> bool:
    """Connect to (or start) Ray; True when this call started it (and so shuts it down)."""
    if ray.is_initialized():
        return False
    kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address == "local":
        kw.update(address="local", num_cpus=num_cpus)
    elif address != RAY_DEFAULT:
        kw["address"] = address
    try:
        ray.init(**kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        cause = " ".join(str(exc).split())[:200]
        raise SystemExit(f"dynamem eval: cannot reach a Ray cluster at {address!r} ({cause}); start one with "
                         "`ray start --head` (then --ray auto) or use --ray local") from None
    return True


def _worker_plan(plan: EvalPlan, ray_connect: Sequence[str]) -> EvalPlan:
    """The plan the workers get: ``--ray-connect`` (e.g. the head node's Zenoh router) replaces every endpoint."""
    if not ray_connect:
        return plan
    return EvalPlan(plan.tasks, plan.seeds, plan.arms, plan.rollout, plan.namespace, {"*": tuple(ray_connect)},
                    plan.timeout_s)


def _start_actors(ray, plan: EvalPlan, serve: Sequence[ServeSpec], num_gpus: float, ray_connect: Sequence[str],
                  actors: list) -> EvalPlan:
    """Start one :class:`ServerActor` per spec (appended to ``actors`` as they start), wait until each answers,
    and return the plan with their endpoints (the router's, with ``--ray-connect``)."""
    cls = ray.remote(ServerActor)
    for spec in serve:
        actors.append(cls.options(num_gpus=num_gpus, num_cpus=0, max_restarts=0).remote(
            spec.to_json(), plan.namespace, tuple(ray_connect)))
    connect = dict(plan.connect)
    for spec, info in zip(serve, ray.get([a.ready.remote() for a in actors]), strict=True):
        if "error" in info:
            raise SystemExit(f"ray server {spec.policy!r} did not start ({info['error']}); its output:\n"
                             f"{info['log']}")
        print(f"ray server {spec.policy!r} ({spec.backbone}) on {info['endpoint']} (node {info['host']}, "
              f"pid {info['pid']}, {num_gpus:g} GPU)", flush=True)
        connect[spec.policy] = (info["endpoint"],)
    missing = sorted({a.policy for a in plan.arms} - {s.policy for s in serve})
    if missing and "*" not in plan.connect:
        raise SystemExit(f"arms use policies {missing} that no --serve starts and no --connect reaches")
    return EvalPlan(plan.tasks, plan.seeds, plan.arms, plan.rollout, plan.namespace, connect, plan.timeout_s)


def _stop_actors(ray, actors: list) -> None:
    for a in actors:
        try:
            ray.get(a.stop.remote(), timeout=30)
        except Exception as exc:  # noqa: BLE001 - killed below either way
            log.debug("stopping a server actor failed: %s", exc)
        ray.kill(a)


class _Videos:
    """The driver's side of ``--video``: which items' frames to ask for, and which returned videos to keep."""

    def __init__(self, plan: EvalPlan, run_dir: Path):
        self.mode, self.run_dir = plan.rollout.video, run_dir
        self.paired = paired_seeds(plan.seeds)

    def _have(self, arm: str, task: str) -> set[str]:
        d = video_dir(self.run_dir, arm, task)
        return {p.stem.rsplit("-", 1)[1] for p in d.glob("seed*-*.mp4")} if d.is_dir() else set()

    def every(self, seed: int) -> bool:
        return self.mode == "all" or (self.mode == "paired" and seed in self.paired)

    def want(self, task: str, seed: int, arm: str) -> bool:
        return self.every(seed) or (self.mode == "first" and not {"success", "failure"} <= self._have(arm, task))

    def keep(self, rec: dict, data: bytes | None) -> str | None:
        """Write the returned MP4 if the run still wants it; its path relative to the run directory."""
        outcome = "success" if rec["success"] else "failure"
        arm, task, seed = rec["arm"], rec["task"], int(rec["seed"])
        if not data or not (self.every(seed) or (self.mode == "first" and outcome not in self._have(arm, task))):
            return None
        path = video_dir(self.run_dir, arm, task) / f"seed{seed:06d}-{outcome}.mp4"
        write_bytes(path, data)
        return str(path.relative_to(self.run_dir))


class _Driver:
    """Submits the items (a bounded window in flight), records each returned one once, tallies the rest."""

    def __init__(self, ray, plan: EvalPlan, run_dir: Path, shard: tuple[int, int], max_retries: int,
                 progress: bool, embedded: bool):
        self.ray, self.plan, self.run_dir, self.shard = ray, plan, run_dir, shard
        self.plan_json = json.dumps(plan.to_json(), sort_keys=True)
        env = {k: os.environ[k] for k in _PASS_ENV if k in os.environ}
        env.setdefault("MUJOCO_GL", "egl")
        env.setdefault("LP_NUM_THREADS", "1")
        self.remote = ray.remote(run_item).options(num_cpus=1, max_retries=max_retries, retry_exceptions=False,
                                                   runtime_env={"env_vars": env})
        self.videos = _Videos(plan, run_dir)
        self.writer = ResultsWriter(run_dir / "results" / shard_file(*shard))
        self.embedded = embedded
        self.errors = self.ok = self.fails = 0
        self.fatal: list[str] = []
        self.recorded: set[tuple] = {episode_key(r) for _, r in read_run(run_dir)}
        self.pending: dict[Any, tuple[str, int, str]] = {}
        self._bar = None
        if progress:
            try:
                from tqdm import tqdm

                self._bar = tqdm(desc="eval ray", unit="ep", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                self._bar = None

    def _say(self, msg: str) -> None:
        (self._bar.write(msg, file=sys.stderr) if self._bar is not None else print(msg, file=sys.stderr))

    def run(self, todo: list[tuple[str, int, str]], window: int) -> None:
        if self._bar is not None:
            self._bar.total = len(todo)
        queue = deque(todo)
        while (queue or self.pending) and not self.fatal:
            while queue and len(self.pending) < window:
                task, seed, arm = queue.popleft()
                ref = self.remote.remote(self.plan_json, task, seed, arm, self.videos.want(task, seed, arm))
                self.pending[ref] = (task, seed, arm)
            ready, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=1.0)
            for ref in ready:
                self._done(self.pending.pop(ref), ref)

    def _done(self, item: tuple[str, int, str], ref) -> None:
        from .shard import ServerUnreachable, _note_error

        task, seed, arm = item
        try:
            out = self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:  # the worker died more than max_retries times
            # (a task's own exception is returned as data; should one escape, report its cause, not the trace)
            exc = getattr(exc, "cause", None) or exc
            out = {"error": f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:500]}
        if "unreachable" in out or "fatal" in out:
            u = out.get("unreachable")
            line = out["fatal"] if u is None else ServerUnreachable(u["policy"], tuple(u["endpoints"]),
                                                                    u["cause"]).line(embedded=self.embedded)
            if line not in self.fatal:
                self.fatal.append(line)
                self._say(f"dynamem eval: {line}")
            return
        if "error" in out:
            self.errors += 1
            _note_error(self.run_dir, *self.shard, task, seed, arm, out["error"])
            self._say(f"ray: {task} seed {seed} arm {arm}: {out['error']}")
            return
        rec = out["record"]
        key = episode_key(rec)
        if key in self.recorded:  # cannot happen through Ray's retries (one result per task); kept as a guard
            log.warning("item %s returned twice; kept the first", key)
            return
        rec["shard"] = f"{self.shard[0]}/{self.shard[1]}"
        rec["video"] = self.videos.keep(rec, out.get("video"))
        self.writer.append(rec)
        self.recorded.add(key)
        self.ok += bool(rec["success"])
        self.fails += not rec["success"]
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str(f"success {self.ok}/{self.ok + self.fails}")

    def close(self) -> None:
        for ref in self.pending:
            try:
                self.ray.cancel(ref, force=True)
            except Exception as exc:  # noqa: BLE001 - shutting down anyway
                log.debug("cancel failed: %s", exc)
        self.pending.clear()
        self.writer.close()
        if self._bar is not None:
            self._bar.close()


def run_ray_eval(plan: EvalPlan, run_dir: str | Path, *, address: str = RAY_DEFAULT, serve: Sequence[ServeSpec] = (),
                 resume: bool = False, progress: bool = True, shard: tuple[int, int] | None = None,
                 num_cpus: int | None = None, max_retries: int = 3, ray_connect: Sequence[str] = (),
                 max_episodes: int | None = None, serve_gpus: float | None = None) -> int:
    """The run (or its share ``shard``) on Ray: embedded servers, the tasks, the summary. Exit code as
    :func:`~dynamem.sim_eval.evaluate.run_eval` (0: every item of the share recorded).

    ``serve_gpus``: start the ``serve`` servers as Ray actors with that many GPUs each (:class:`ServerActor`)
    instead of as the driver's subprocesses."""
    from dynamem.lifetime import sigterm_exits

    from .embedded import EmbeddedServer
    from .evaluate import start_embedded
    from .summary import format_summary, summarize

    ray = _ray()
    run_dir = Path(run_dir)
    i, n = shard or (0, 1)
    servers: list[EmbeddedServer] = []
    actors: list = []
    drv: _Driver | None = None
    started = False
    t0 = time.perf_counter()
    with sigterm_exits():
        try:
            if serve and serve_gpus is None:
                plan = start_embedded(plan, serve, run_dir, servers)
            elif serve:
                started = _init(ray, address, num_cpus)
                plan = _start_actors(ray, plan, serve, serve_gpus, ray_connect, actors)
            plan = _worker_plan(plan, ray_connect)
            write_or_check_plan(run_dir, plan, resume, shard=shard)
            mine = shard_items(work_items(plan), i, n)
            done = {episode_key(r) for _, r in read_run(run_dir)}
            todo = [it for it in mine if (it[2], it[0], it[1]) not in done]
            if max_episodes is not None:
                todo = todo[:max_episodes]
            print(f"ray: {len(mine)} items in share {i}/{n}, {len(mine) - len(todo)} already recorded, "
                  f"{len(todo)} to run", flush=True)
            if todo:
                started = _init(ray, address, num_cpus) or started
                cpus = int(ray.cluster_resources().get("CPU", 1))
                drv = _Driver(ray, plan, run_dir, (i, n), max_retries, progress, embedded=shard is None)
                drv.run(todo, window=max(2, 2 * cpus))
        finally:
            if drv is not None:
                drv.close()
            if actors:
                _stop_actors(ray, actors)
            if started:
                ray.shutdown()
            for s in servers:
                s.stop()
    records = [r for _, r in read_run(run_dir)]
    fatal = drv.fatal if drv is not None else []
    if records or not fatal:
        print(format_summary(summarize(records), wall_s=time.perf_counter() - t0))
    mine_keys = {(a, t, s) for t, s, a in shard_items(work_items(plan), i, n)}
    missing = len(mine_keys - {episode_key(r) for r in records})
    if missing and not fatal:
        print(f"{missing} episode(s) of the plan are not recorded; rerun with --resume to finish them",
              file=sys.stderr)
    errors = drv.errors if drv is not None else 0
    return 3 if fatal else (1 if (errors or missing) else 0)
