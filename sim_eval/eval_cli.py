"""``dynamem eval``, ``dynamem replay``, ``dynamem report``.

Long flag sets live in a TOML file (``--config eval.toml``); a flag given on the command line wins over the
file, the file over the defaults. ``[eval]`` keys are the flag names with ``_`` (``episodes_per_task``);
embedded servers are ``[[serve]]`` tables::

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
import tomllib
from pathlib import Path

__all__ = ["build_plan", "parse_arms", "register"]

_EVAL_DEFAULTS = {"shards": 1, "image_size": 128, "replan": 5, "video": "first", "namespace": "default",
                  "timeout": 30.0, "progress": None}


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


def parse_arms(arms, policy: str | None):
    """``["memory", "zeroed", "control=scripted-memoryless"]`` (or a comma string) -> ArmSpecs."""
    from .rollout import ARM_OPTIONS, ArmSpec

    if not arms:
        if not policy:
            raise SystemExit("dynamem eval: give --policy NAME (or --arms NAME=POLICY,...)")
        return (ArmSpec(policy, policy, {}),)
    items = arms.split(",") if isinstance(arms, str) else list(arms)
    out = []
    for item in (i.strip() for i in items):
        if not item:
            continue
        name, _, rhs = item.partition("=")
        options: dict = {}
        pol = policy
        if rhs:
            pol, _, mod = rhs.partition("+")
            if mod:
                if mod not in ARM_OPTIONS:
                    raise SystemExit(f"arm {item!r}: unknown modifier {mod!r}; known: {sorted(ARM_OPTIONS)}")
                options = dict(ARM_OPTIONS[mod])
        elif name in ARM_OPTIONS:
            options = dict(ARM_OPTIONS[name])
        elif policy is None:
            raise SystemExit(f"arm {name!r}: give it a policy (NAME=POLICY) or pass --policy")
        if not pol:
            raise SystemExit(f"arm {name!r} has no policy: pass --policy or write {name}=POLICY")
        out.append(ArmSpec(name, pol, options))
    return tuple(out)


def _load_config(args) -> tuple[dict, list]:
    if not getattr(args, "config", None):
        return {}, []
    conf = tomllib.loads(Path(args.config).read_text())
    unknown = sorted(set(conf) - {"eval", "serve"})
    if unknown:
        raise SystemExit(f"{args.config}: unknown table(s) {unknown}; use [eval] and [[serve]]")
    return dict(conf.get("eval", {})), list(conf.get("serve", []))


def _merge(args, table: dict) -> None:
    for k, v in table.items():
        if not hasattr(args, k):
            raise SystemExit(f"config [eval]: unknown key {k!r} (keys are the flag names with '_')")
        if getattr(args, k) in (None, False, []):
            setattr(args, k, v)


def _tasks(value) -> tuple[str, ...]:
    if not value:
        raise SystemExit("dynamem eval: give --tasks (comma-separated, or 'all')")
    names = value.split(",") if isinstance(value, str) else list(value)
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        from dynamem.sim_eval.tasks import task_names

        return tuple(task_names())
    return tuple(names)


def _horizons(value) -> tuple[int | None, dict]:
    if value is None:
        return None, {}
    if isinstance(value, int):
        return value, {}
    if isinstance(value, dict):
        return None, {k: int(v) for k, v in value.items()}
    glob, per = None, {}
    for part in str(value).split(","):
        if "=" in part:
            k, v = part.split("=", 1)
            per[k.strip()] = int(v)
        elif part.strip():
            glob = int(part)
    return glob, per


def build_plan(args):
    from .evaluate import DEFAULT_ENDPOINT, EvalPlan, parse_seeds
    from .rollout import RolloutConfig

    horizon, per = _horizons(args.horizon)
    per.update({k: int(v) for k, v in (args.horizons or {}).items()})
    topts: dict = {k: dict(v) for k, v in (args.task_options or {}).items()} if isinstance(
        args.task_options, dict) else {}
    for item in args.task_option or []:
        k, v = _kv(item)
        task, _, key = k.partition(".")
        if not key:
            raise SystemExit(f"--task-option wants TASK.key=value, got {item!r}")
        topts.setdefault(task, {})[key] = _value(v)
    cams = args.cameras
    if isinstance(cams, str):
        cams = [c for c in cams.split(",") if c]
    rollout = RolloutConfig(image_size=int(args.image_size), cameras=tuple(cams or ("agentview",
                            "robot0_eye_in_hand")), replan=int(args.replan), horizon=horizon, horizons=per,
                            task_options=topts, video=str(args.video))
    connect = {"*": tuple(args.connect or (DEFAULT_ENDPOINT,))}
    try:
        return EvalPlan(tasks=_tasks(args.tasks), seeds=parse_seeds(args.seeds, args.episodes_per_task),
                        arms=parse_arms(args.arms, args.policy), rollout=rollout, namespace=args.namespace,
                        connect=connect, timeout_s=float(args.timeout))
    except ValueError as exc:
        raise SystemExit(f"dynamem eval: {exc}") from None


def _serve_specs(args, tables: list):
    from .evaluate import ServeSpec, split_flags

    specs = []
    common = dict(args.serve_arg or [])
    common_flags = split_flags(args.serve_flags)
    for t in tables:
        unknown = sorted(set(t) - {"backbone", "name", "args", "flags"})
        if unknown:
            raise SystemExit(f"config [[serve]]: unknown key(s) {unknown}; use backbone, name, args, flags")
        specs.append(ServeSpec(str(t["backbone"]), t.get("name"), {**common, **{k: str(v) for k, v in
                               t.get("args", {}).items()}}, tuple(t.get("flags", ())) + common_flags))
    for item in args.serve or []:
        name, _, backbone = item.rpartition("=")
        specs.append(ServeSpec(backbone, name or None, common, common_flags))
    return specs


def run_eval_cmd(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from .evaluate import EvalPlan, parse_shard, run_eval, run_shard, write_or_check_plan

    if args.plan:  # a worker started by a parent `dynamem eval --shards N`
        import json

        plan = EvalPlan.from_json(json.loads(Path(args.plan).read_text()))
        out = Path(args.output or Path(args.plan).parent)
        i, n = parse_shard(args.shard or "0/1")
        errors = run_shard(plan, out, i, n, progress=args.progress or "jsonl", max_episodes=args.max_episodes)
        return 1 if errors else 0
    table, serve_tables = _load_config(args)
    _merge(args, table)
    for k, v in _EVAL_DEFAULTS.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if not args.output:
        raise SystemExit("dynamem eval: give -o RUN_DIR")
    plan = build_plan(args)
    serve = _serve_specs(args, serve_tables)
    out = Path(args.output)
    if args.shard:
        if serve:
            raise SystemExit("--shard runs one share against running servers; start them with `dynamem serve` "
                             "(--serve is for the whole run: use --shards N)")
        i, n = parse_shard(args.shard)
        write_or_check_plan(out, plan, args.resume, shard=(i, n))
        from .evaluate import format_summary, summarize
        from .results import read_run

        errors = run_shard(plan, out, i, n, progress=args.progress or "bar", max_episodes=args.max_episodes)
        print(format_summary(summarize([r for _, r in read_run(out)])))
        return 1 if errors else 0
    rc = run_eval(plan, out, int(args.shards), serve=serve, resume=bool(args.resume),
                  progress=(args.progress or "bar") == "bar")
    if args.report:
        from .report import write_report

        path = write_report([out], out / "report")
        print(f"report: {path}")
    return rc


def add_eval_parser(sub) -> None:
    p = sub.add_parser("eval", help="sharded closed-loop evaluation of a served policy on the sim tasks",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TOML file with an [eval] table and [[serve]] tables")
    p.add_argument("--policy", help="policy name to evaluate (as served, `dynamem serve ... --name`)")
    p.add_argument("--tasks", help="comma-separated task names, or 'all'")
    p.add_argument("--episodes-per-task", type=int, help="episodes per task (the first n seeds)")
    p.add_argument("--seeds", help="seeds, e.g. 100-109 or 1,5,9 (default 0..n-1)")
    p.add_argument("--shards", type=int, help="worker processes (default 1)")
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
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the servers (default "
                   "tcp/127.0.0.1:7447)")
    p.add_argument("--namespace", help="key namespace (default: default)")
    p.add_argument("--image-size", type=int, help="camera image side (default 128)")
    p.add_argument("--cameras", help="comma-separated robosuite cameras (default agentview,robot0_eye_in_hand)")
    p.add_argument("--replan", type=int, help="ActionChunkBroker replan period (default 5)")
    p.add_argument("--horizon", help="step budget: N for every task, or TASK=N,TASK=N (default: per task)")
    p.add_argument("--task-option", action="append", metavar="TASK.KEY=VALUE",
                   help="task option, e.g. PressButtonN.n_presses=1 (repeatable)")
    p.add_argument("--video", choices=("none", "first", "all"), help="record MP4s (default first: the first "
                   "success and first failure per task and arm)")
    p.add_argument("--timeout", type=float, help="per-request timeout in s (default 30)")
    p.add_argument("--report", action="store_true", default=None, help="write the report at the end")
    p.add_argument("--progress", choices=("bar", "jsonl", "none"), help=argparse.SUPPRESS)
    p.add_argument("--plan", help=argparse.SUPPRESS)
    p.add_argument("--max-episodes", type=int, help=argparse.SUPPRESS)
    p.set_defaults(func=run_eval_cmd, horizons=None, task_options=None)


# --------------------------------------------------------------------------------------------- report
def run_report_cmd(args) -> int:
    from .report import write_report
    from .results import MergeConflict

    try:
        path = write_report([Path(d) for d in args.runs], Path(args.output) if args.output else None,
                            videos=not args.no_videos)
    except MergeConflict as exc:
        print(f"dynamem report: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"dynamem report: {exc}", file=sys.stderr)
        return 2
    print(path.read_text())
    print(f"report written to {path}")
    return 0


def add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="merge run directories into tables, plots and videos")
    p.add_argument("runs", nargs="+", help="run directories (their results/*.jsonl are merged)")
    p.add_argument("-o", "--output", help="report directory (default RUN/report of the first run)")
    p.add_argument("--no-videos", action="store_true", help="do not copy the chosen episodes' MP4s")
    p.set_defaults(func=run_report_cmd)


# --------------------------------------------------------------------------------------------- replay
def run_replay_cmd(args) -> int:
    from .replay import ReplayConfig, run_replay

    cfg = ReplayConfig(policy=args.policy, namespace=args.namespace or "default",
                       connect=tuple(args.connect or ("tcp/127.0.0.1:7447",)), episodes=args.episodes,
                       check_memory=args.check_memory, cache=args.cache, timeout_s=args.timeout)
    out = Path(args.output) if args.output else Path(args.demos).with_suffix("").parent / (
        Path(args.demos).stem + "-replay")
    return run_replay(Path(args.demos), out, cfg, serve=args.serve, serve_args=dict(args.serve_arg or []),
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
