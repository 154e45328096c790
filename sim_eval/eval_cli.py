"""``dynamem eval``, ``dynamem replay``, ``dynamem report``.

Long flag sets live in a TOML file (``--config eval.toml``; examples: ``configs/eval_example.toml``,
``configs/main.toml``); a flag given on the command line wins over the file, the file over the defaults; unknown
keys are refused with a did-you-mean.
``[eval]`` keys are the flag names with ``_`` (``episodes_per_task``); embedded servers are ``[[serve]]``
tables::

    [eval]
    tasks = ["PickPlace", "PressButtonN"]
    episodes_per_task = 5
    seeds = "100-104"
    shards = 2
    output = "runs/demo"
    arms = ["memory", "zeroed", "control=scripted-memoryless"]
    report = true
    [eval.horizons]
    PickPlace = 200
    [eval.task_options.PressButtonN]
    n_presses = 2
    [[serve]]
    backbone = "scripted"
    flags = ["--memory", "dynamem"]
    [serve.args]
    task = "PickPlace"

Arms: ``memory`` (act options {}), ``zeroed`` (``{"zero_memory": true}``: the server's zeroing switch),
``NAME=POLICY`` (another policy, e.g. the ``control`` arm), ``NAME=POLICY+zeroed``; without ``--arms`` one
arm named after ``--policy``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynamem.config import ConfigError, check_keys, given, load_toml, suggest

from .plan import DEFAULT_ENDPOINT, EvalPlan, ServeSpec, parse_seeds, parse_shard, split_flags
from .rollout import PAIRED_SEEDS, RolloutConfig

__all__ = ["EvalConfig", "build_plan", "eval_config", "parse_arms", "register"]

_ROLLOUT = RolloutConfig()
_PLAN_TIMEOUT = EvalPlan.__dataclass_fields__["timeout_s"].default
_PLAN_RETRIES = EvalPlan.__dataclass_fields__["max_retries"].default
_PLAN_NAMESPACE = EvalPlan.__dataclass_fields__["namespace"].default


def _kv(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"want key=value, got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v.strip()


def _value(v: str):
    """--task-option values: int, float, bool or str."""
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    if v.lower() in ("true", "false"):
        return v.lower() == "true"
    return v


def _words(value, what: str) -> tuple[str, ...]:
    """``"A,B"``, ``["A", "B"]``, ``["A,B", "C"]`` -> ``("A", "B", ...)``: lists and commas both work."""
    if value is None:
        return ()
    items = [value] if isinstance(value, str) else list(value)
    out = []
    for item in items:
        if not isinstance(item, str):
            raise ConfigError(f"{what}: want names, got {item!r}")
        out.extend(w.strip() for w in item.split(","))
    return tuple(w for w in out if w)


def parse_arms(arms, policy: str | None):
    """``["memory", "zeroed", "control=scripted-memoryless"]`` (or a comma string) -> ArmSpecs."""
    from .rollout import ARM_OPTIONS, ArmSpec

    if not arms:
        if not policy:
            raise SystemExit("dynamem eval: give --policy NAME (or --arms NAME=POLICY,...)")
        return (ArmSpec(policy, policy, {}),)
    out = []
    for item in _words(arms, "arms"):
        name, _, rhs = item.partition("=")
        options: dict = {}
        pol = policy
        if rhs:
            pol, _, mod = rhs.partition("+")
            if mod:
                if mod not in ARM_OPTIONS:
                    raise SystemExit(f"arm {item!r}: unknown modifier {mod!r}{suggest(mod, ARM_OPTIONS)} (known: "
                                     f"{', '.join(sorted(ARM_OPTIONS))})")
                options = dict(ARM_OPTIONS[mod])
        elif name in ARM_OPTIONS:
            options = dict(ARM_OPTIONS[name])
        elif policy is None:
            raise SystemExit(f"arm {name!r}: give it a policy (NAME=POLICY) or pass --policy")
        if not pol:
            raise SystemExit(f"arm {name!r} has no policy: pass --policy or write {name}=POLICY")
        out.append(ArmSpec(name, pol, options))
    return tuple(out)


def _tasks(value) -> tuple[str, ...]:
    names = _words(value, "tasks")
    if not names:
        raise ConfigError("give --tasks (names separated by spaces or commas, or 'all')")
    try:
        from dynamem.sim_eval.tasks import task_names
    except ImportError:  # without the sim extra the worker says so when it builds an env
        return names
    known = tuple(task_names())
    if names == ("all",):
        return known
    for n in names:
        if n not in known:
            raise ConfigError(f"unknown task {n!r}{suggest(n, known)} (known: {', '.join(known)})")
    return names


def _horizons(value) -> tuple[int | None, dict]:
    if value is None:
        return None, {}
    if isinstance(value, int):
        return value, {}
    if isinstance(value, Mapping):
        return None, {k: int(v) for k, v in value.items()}
    glob, per = None, {}
    for part in str(value).split(","):
        if "=" in part:
            k, v = part.split("=", 1)
            per[k.strip()] = int(v)
        elif part.strip():
            glob = int(part)
    return glob, per


def _task_options(table, items) -> dict[str, dict]:
    """``[eval.task_options.TASK]`` tables, then ``--task-option TASK.key=value`` items (winning)."""
    topts: dict = {k: dict(v) for k, v in (table or {}).items()}
    for item in items or ():
        k, v = _kv(item) if isinstance(item, str) else item
        task, _, key = k.partition(".")
        if not key:
            raise ConfigError(f"--task-option wants TASK.key=value, got {item!r}")
        topts.setdefault(task, {})[key] = _value(v) if isinstance(v, str) else v
    return topts


@dataclass(frozen=True)
class EvalConfig:
    """One ``dynamem eval``, validated: the ``[eval]`` keys are these field names (the flags with ``_``),
    ``serve`` holds the embedded servers (``[[serve]]`` tables, then ``--serve`` flags)."""

    tasks: tuple[str, ...] = ()
    policy: str | None = None
    arms: tuple[str, ...] = ()
    episodes_per_task: int | None = None
    seeds: str | tuple[int, ...] | None = None
    shards: int = 1
    shard: str | None = None
    output: str | None = None
    resume: bool = False
    report: bool = False
    serve: tuple[ServeSpec, ...] = ()
    connect: tuple[str, ...] = ()
    namespace: str = _PLAN_NAMESPACE
    image_size: int = _ROLLOUT.image_size
    cameras: tuple[str, ...] = _ROLLOUT.cameras
    replan: int = _ROLLOUT.replan
    lead: int = _ROLLOUT.lead
    horizon: int | None = None
    horizons: Mapping[str, int] = field(default_factory=dict)
    task_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    video: str = _ROLLOUT.video
    timeout: float = _PLAN_TIMEOUT
    max_retries: int = _PLAN_RETRIES
    progress: str | None = None
    max_episodes: int | None = None
    # --ray [ADDRESS|auto|local]: the work items as Ray tasks (sim_eval/ray_eval.py); None: local processes
    ray: str | None = None
    ray_cpus: int | None = None
    ray_connect: tuple[str, ...] = ()
    ray_retries: int = 3
    ray_serve: float | None = None  # --ray-serve [GPUS]: the --serve servers as Ray actors

    def __post_init__(self):
        if self.shards < 1:
            raise ValueError(f"shards must be >= 1, got {self.shards}")
        if self.image_size < 1:
            raise ValueError(f"image_size must be >= 1, got {self.image_size}")
        if not self.timeout > 0:
            raise ValueError(f"timeout must be > 0 s, got {self.timeout}")
        if self.progress not in (None, "bar", "jsonl", "none"):
            raise ValueError(f"progress must be bar, jsonl or none, got {self.progress!r}")
        if self.shard is not None:
            parse_shard(self.shard)
        if self.shard is not None and self.serve:
            raise ValueError("--shard runs one share against running servers; start them with `dynamem serve` "
                             "(--serve is for the whole run: use --shards N)")
        if self.ray is not None and self.shards != 1:
            raise ValueError("--ray runs each work item as a Ray task (the cluster's CPUs set the parallelism); "
                             "--shards N is for local worker processes: give one of them")
        if self.ray is None and (self.ray_cpus is not None or self.ray_connect):
            raise ValueError("--ray-cpus and --ray-connect go with --ray")
        if self.ray_serve is not None and (self.ray is None or not self.serve):
            raise ValueError("--ray-serve starts the --serve servers as Ray actors: give --ray and --serve")
        if self.ray_serve is not None and self.ray_serve < 0:
            raise ValueError(f"ray_serve (GPUs per server) must be >= 0, got {self.ray_serve}")
        if self.ray_retries < 0:
            raise ValueError(f"ray_retries must be >= 0, got {self.ray_retries}")
        if self.ray_cpus is not None and self.ray_cpus < 1:
            raise ValueError(f"ray_cpus must be >= 1, got {self.ray_cpus}")
        RolloutConfig(image_size=self.image_size, cameras=self.cameras, replan=self.replan, lead=self.lead,
                      video=self.video)

    def rollout(self) -> RolloutConfig:
        return RolloutConfig(image_size=int(self.image_size), cameras=tuple(self.cameras), replan=int(self.replan),
                             lead=int(self.lead), horizon=self.horizon, horizons=dict(self.horizons),
                             task_options={k: dict(v) for k, v in self.task_options.items()}, video=self.video)


# [eval] key -> argparse dest (the flags with "_"; horizons and task_options are tables only)
_EVAL_KEYS = {k: k for k in ("policy", "tasks", "episodes_per_task", "seeds", "shards", "shard", "output",
                             "resume", "arms", "serve", "serve_arg", "serve_flags", "connect", "namespace",
                             "image_size", "cameras", "replan", "lead", "horizon", "task_option", "video",
                             "timeout",
                             "report", "progress", "max_episodes", "max_retries", "ray", "ray_cpus",
                             "ray_connect", "ray_retries", "ray_serve")}
_EVAL_TABLES = ("horizons", "task_options")
_SERVE_KEYS = ("backbone", "name", "args", "flags")


def _serve_specs(raw: Mapping[str, Any], tables: list, where: str) -> tuple[ServeSpec, ...]:
    specs = []
    common = {str(k): str(v) for k, v in dict(raw.get("serve_arg") or []).items()}
    common_flags = split_flags(raw.get("serve_flags"))
    for i, t in enumerate(tables):
        check_keys(f"{where} [[serve]] #{i + 1}", t, _SERVE_KEYS)
        if "backbone" not in t:
            raise ConfigError(f"{where} [[serve]] #{i + 1}: give backbone = \"NAME\"")
        specs.append(ServeSpec(str(t["backbone"]), t.get("name"), {**common, **{k: str(v) for k, v in
                               t.get("args", {}).items()}}, split_flags(t.get("flags")) + common_flags))
    for item in _words(raw.get("serve"), "serve"):
        name, _, backbone = item.rpartition("=")
        specs.append(ServeSpec(backbone, name or None, common, common_flags))
    return tuple(specs)


def eval_config(args: argparse.Namespace) -> EvalConfig:
    """The typed config of one ``dynamem eval``: flags over the ``--config`` file over the defaults."""
    path = getattr(args, "config", None)
    where = str(path) if path else "eval"
    conf = load_toml(path, ("eval", "serve"))
    table = dict(conf.get("eval", {}))
    check_keys(f"{where} [eval]", table, (*_EVAL_KEYS, *_EVAL_TABLES))
    raw = {**table, **given(args, _EVAL_KEYS)}
    horizon, per = _horizons(raw.get("horizon"))
    per.update({k: int(v) for k, v in (table.get("horizons") or {}).items()})
    values = {k: raw[k] for k in ("policy", "episodes_per_task", "seeds", "shards", "shard", "output", "resume",
                                  "report", "namespace", "image_size", "replan", "lead", "video", "timeout",
                                  "progress", "max_episodes", "max_retries", "ray", "ray_cpus", "ray_retries", "ray_serve")
              if raw.get(k) is not None}
    if isinstance(values.get("seeds"), list):
        values["seeds"] = tuple(values["seeds"])
    if "cameras" in raw:
        values["cameras"] = _words(raw["cameras"], "cameras")
    if raw.get("connect"):
        values["connect"] = _words(raw["connect"], "connect")
    if raw.get("ray_connect"):
        values["ray_connect"] = _words(raw["ray_connect"], "ray_connect")
    try:
        return EvalConfig(tasks=_tasks(raw.get("tasks")), arms=_words(raw.get("arms"), "arms"), horizon=horizon,
                          horizons=per, task_options=_task_options(table.get("task_options"),
                                                                   raw.get("task_option")),
                          serve=_serve_specs(raw, list(conf.get("serve", [])), where), **values)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where}: {exc}") from None


def build_plan(cfg: EvalConfig) -> EvalPlan:
    """The run's plan from its config (``connect``: the servers' endpoints for every policy)."""
    connect = {"*": tuple(cfg.connect or (DEFAULT_ENDPOINT,))}
    return EvalPlan(tasks=cfg.tasks, seeds=parse_seeds(cfg.seeds, cfg.episodes_per_task),
                    arms=parse_arms(cfg.arms, cfg.policy), rollout=cfg.rollout(), namespace=cfg.namespace,
                    connect=connect, timeout_s=float(cfg.timeout), max_retries=int(cfg.max_retries))


def _run_worker(args) -> int:
    """A worker started by a parent ``dynamem eval --shards N`` (``--plan run.json``)."""
    import json

    from .shard import ShardFatal, run_shard

    plan = EvalPlan.from_json(json.loads(Path(args.plan).read_text()))
    out = Path(args.output or Path(args.plan).parent)
    i, n = parse_shard(args.shard or "0/1")
    try:
        errors = run_shard(plan, out, i, n, progress=args.progress or "jsonl", max_episodes=args.max_episodes)
    except ShardFatal:
        return 3  # the parent prints the fatal event's line
    return 1 if errors else 0


def _run_one_shard(cfg: EvalConfig, plan: EvalPlan, out: Path) -> int:
    """``--shard i/N``: this process is one share, against servers started elsewhere."""
    from .plan import write_or_check_plan
    from .results import read_run
    from .shard import ShardFatal, run_shard
    from .summary import format_summary, summarize

    i, n = parse_shard(cfg.shard)
    if cfg.ray is not None:
        return _run_ray(cfg, plan, out, shard=(i, n))
    write_or_check_plan(out, plan, cfg.resume, shard=(i, n))
    try:
        errors = run_shard(plan, out, i, n, progress=cfg.progress or "bar", max_episodes=cfg.max_episodes)
    except ShardFatal as exc:  # --serve does not combine with --shard: only the first fix applies
        print(f"dynamem eval: {exc.line(embedded=False)}", file=sys.stderr)
        return 3
    print(format_summary(summarize([r for _, r in read_run(out)])))
    return 1 if errors else 0


def _run_ray(cfg: EvalConfig, plan: EvalPlan, out: Path, shard: tuple[int, int] | None = None) -> int:
    """``--ray``: the run (or share ``shard``) as Ray tasks; the driver writes results and videos."""
    from .ray_eval import run_ray_eval

    return run_ray_eval(plan, out, address=cfg.ray, serve=cfg.serve, resume=cfg.resume,
                        progress=(cfg.progress or "bar") == "bar", shard=shard, num_cpus=cfg.ray_cpus,
                        max_retries=cfg.ray_retries, ray_connect=cfg.ray_connect, max_episodes=cfg.max_episodes,
                        serve_gpus=cfg.ray_serve)


def run_eval_cmd(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.plan:
        return _run_worker(args)
    try:
        cfg = eval_config(args)
        if not cfg.output:
            raise ConfigError("give -o RUN_DIR")
        plan = build_plan(cfg)
    except ValueError as exc:
        raise SystemExit(f"dynamem eval: {exc}") from None
    out = Path(cfg.output)
    if cfg.shard:
        return _run_one_shard(cfg, plan, out)
    if cfg.ray is not None:
        rc = _run_ray(cfg, plan, out)
    else:
        from .evaluate import run_eval

        rc = run_eval(plan, out, cfg.shards, serve=cfg.serve, resume=cfg.resume,
                      progress=(cfg.progress or "bar") == "bar")
    if cfg.report:
        from .report import write_report

        path = write_report([out], out / "report")
        print(f"report: {path}")
    return rc


def add_eval_parser(sub) -> None:
    d = EvalConfig()
    p = sub.add_parser("eval", help="sharded closed-loop evaluation of a served policy on the sim tasks",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TOML file with an [eval] table and [[serve]] tables; see "
                   "configs/eval_example.toml and configs/main.toml")
    p.add_argument("--policy", help="policy name to evaluate (as served, `dynamem serve ... --name`)")
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="task names (space- or comma-separated), or 'all'")
    p.add_argument("--episodes-per-task", type=int, help="episodes per task (the first n seeds)")
    p.add_argument("--seeds", help="seeds, e.g. 100-109 or 1,5,9 (default 0..n-1)")
    p.add_argument("--shards", type=int, help=f"worker processes (default {d.shards})")
    p.add_argument("--shard", help="run only share i of N (i/N), against already running servers")
    p.add_argument("-o", "--output", help="run directory (results/, videos/, run.json)")
    p.add_argument("--resume", action="store_true", default=None,
                   help="continue a run: skip recorded episodes")
    p.add_argument("--arms", help="arms, e.g. memory,zeroed,control=scripted-memoryless")
    p.add_argument("--serve", action="append", metavar="[NAME=]BACKBONE",
                   help="start an embedded server for the run (repeatable)")
    p.add_argument("--serve-arg", action="append", type=_kv, metavar="KEY=VALUE",
                   help="backbone argument for the embedded servers (repeatable)")
    p.add_argument("--serve-flags", action="append", metavar="FLAGS",
                   help="extra `dynamem serve` flags for the embedded servers, e.g. '--memory dynamem' (a single "
                   "flag needs the = form: --serve-flags=--zero-memory)")
    p.add_argument("--connect", action="append", help=f"Zenoh endpoint of the servers (default {DEFAULT_ENDPOINT})")
    p.add_argument("--namespace", help=f"key namespace (default: {d.namespace})")
    p.add_argument("--image-size", type=int, help=f"camera image side (default {d.image_size})")
    p.add_argument("--cameras", nargs="+", metavar="CAMERA",
                   help=f"robosuite cameras, space- or comma-separated (default {','.join(d.cameras)})")
    p.add_argument("--replan", type=int, help=f"ActionChunkBroker replan period (default {d.replan})")
    p.add_argument("--lead", type=int, metavar="N", help=f"async broker: ask for the next chunk N steps before it "
                   f"is due, while the current one executes, so the sim need not wait for the server; 0 <= N < "
                   f"replan, needs chunks of >= replan + N actions (default {d.lead}: sync, the sim waits for each "
                   "chunk)")
    p.add_argument("--horizon", help="step budget: N for every task, or TASK=N,TASK=N (default: per task)")
    p.add_argument("--task-option", action="append", metavar="TASK.KEY=VALUE",
                   help="task option, e.g. PressButtonN.n_presses=1 (repeatable)")
    p.add_argument("--video", choices=("none", "first", "paired", "all"), help=f"record MP4s (default {d.video}; "
                   "first: the first success and first failure per task and arm; paired: every arm of each "
                   f"task's first {PAIRED_SEEDS} seeds, the ones report.html shows side by side)")
    p.add_argument("--timeout", type=float, help=f"per-request timeout in s (default {d.timeout:g})")
    p.add_argument("--max-retries", type=int, help=f"run an episode again from its start, on another replica, after "
                   f"an infrastructure failure (its server died, stopped answering or refused it) at most this many "
                   f"times (default {d.max_retries})")
    p.add_argument("--report", action="store_true", default=None, help="write the report at the end")
    p.add_argument("--ray", nargs="?", const="default", metavar="ADDRESS|auto|local",
                   help="run each work item as a Ray task; the driver writes results and videos (no shared "
                   "filesystem). ADDRESS: a cluster (host:6379, ray://host:10001); auto: the cluster started "
                   "here with `ray start`; local: a new local instance; no value: ray.init()'s choice "
                   "(RAY_ADDRESS, else a running cluster, else local). Needs the ray extra")
    p.add_argument("--ray-cpus", type=int, metavar="N", help="CPUs of a --ray local instance (default: all)")
    p.add_argument("--ray-connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint the Ray workers dial instead of --connect / the embedded servers' "
                   "loopback ports, e.g. the head node's `dynamem router` (tcp/HEAD:7447) on a multi-node cluster")
    p.add_argument("--ray-retries", type=int, metavar="N",
                   help=f"retries of a work item whose Ray worker died (default {d.ray_retries})")
    p.add_argument("--ray-serve", nargs="?", type=float, const=0.0, metavar="GPUS",
                   help="with --ray and --serve: start the servers as Ray actors (GPUS GPUs each, default 0) on "
                   "the node Ray picks, instead of on the driver; on several nodes give --ray-connect ROUTER too "
                   "(the servers join it)")
    p.add_argument("--progress", choices=("bar", "jsonl", "none"), help=argparse.SUPPRESS)
    p.add_argument("--plan", help=argparse.SUPPRESS)
    p.add_argument("--max-episodes", type=int, help=argparse.SUPPRESS)
    p.set_defaults(func=run_eval_cmd, resumable=True)


# --------------------------------------------------------------------------------------------- report
def run_report_cmd(args) -> int:
    from .report import write_report
    from .results import MergeConflict

    try:
        path = write_report([Path(d) for d in args.runs], Path(args.output) if args.output else None,
                            videos=not args.no_videos, html=not args.no_html)
    except MergeConflict as exc:
        print(f"dynamem report: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"dynamem report: {exc}", file=sys.stderr)
        return 2
    print(path.read_text())
    print(f"report written to {path}")
    if not args.no_html:
        print(f"open {path.with_name('report.html')}")
    return 0


def add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="merge run directories into tables, plots and videos")
    p.add_argument("runs", nargs="+", help="run directories (their results/*.jsonl are merged)")
    p.add_argument("-o", "--output", help="report directory (default RUN/report of the first run)")
    p.add_argument("--no-videos", action="store_true", help="do not copy the chosen episodes' MP4s")
    p.add_argument("--no-html", action="store_true", help="leave report.html (the page) out")
    p.set_defaults(func=run_report_cmd)


# --------------------------------------------------------------------------------------------- replay
def run_replay_cmd(args) -> int:
    from .replay import ReplayConfig, run_replay

    cfg = ReplayConfig(policy=args.policy, namespace=args.namespace or "default",
                       connect=tuple(args.connect or ("tcp/127.0.0.1:7447",)), episodes=args.episodes,
                       check_memory=args.check_memory, cache=args.cache, timeout_s=args.timeout)
    out = Path(args.output) if args.output else Path(args.demos).with_suffix("").parent / (
        Path(args.demos).stem + "-replay")
    serve_args = dict(args.serve_arg or [])
    if args.serve == "replay":  # the replay backbone replays the command's own demo file unless told otherwise
        serve_args.setdefault("path", str(Path(args.demos).resolve()))
    return run_replay(Path(args.demos), out, cfg, serve=args.serve, serve_args=serve_args,
                      serve_flags=args.serve_flags)


def add_replay_parser(sub) -> None:
    p = sub.add_parser("replay", help="drive recorded episodes through a server open-loop: action error, "
                       "memory bank vs the offline cache")
    p.add_argument("demos", help="demo file from `dynamem collect`")
    p.add_argument("--policy", required=True, help="policy name (as served)")
    p.add_argument("--episodes", help="demos to replay: names or indices, comma-separated (default all)")
    p.add_argument("-o", "--output", help="output directory (default DEMOS-replay/)")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the server")
    p.add_argument("--namespace", help="key namespace")
    p.add_argument("--check-memory", choices=("auto", "on", "off"), default="auto",
                   help="compare the server's bank with the offline cache (auto: when the server runs DynaMem)")
    p.add_argument("--cache", help="offline cache file (default: computed from the demos with the same code)")
    p.add_argument("--serve", metavar="BACKBONE", help="start an embedded server hosting BACKBONE as --policy")
    p.add_argument("--serve-arg", action="append", type=_kv, metavar="KEY=VALUE")
    p.add_argument("--serve-flags", help="extra `dynamem serve` flags, e.g. '--memory dynamem'")
    p.add_argument("--timeout", type=float, default=30.0)
    p.set_defaults(func=run_replay_cmd)


def register(sub) -> None:
    add_eval_parser(sub)
    add_replay_parser(sub)
    add_report_parser(sub)
