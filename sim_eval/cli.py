"""CLI verbs of sim_eval: ``dynamem collect`` and ``dynamem sim {show,list}``.

``register(subparsers)`` is called by ``dynamem/cli.py``; handlers import robosuite only when they run (through
:func:`dynamem.sim_eval._robosuite.import_robosuite`, which keeps robosuite's import-time warnings off the
terminal), so building the parser stays cheap. ``python -m dynamem.sim_eval.cli collect ...`` runs the same verbs.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ._robosuite import import_robosuite

CAMERA_CHOICES = ("agentview", "robot0_eye_in_hand")


def parse_task_kwargs(items: list[str]) -> tuple[tuple[str, Any], ...]:
    """``--task-arg KEY=VALUE`` items -> ((key, value), ...): the value parsed as JSON, else kept as a string."""
    out = []
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"--task-arg expects KEY=VALUE (JSON value), got {it!r}")
        k, v = it.split("=", 1)
        try:
            val = json.loads(v)
        except json.JSONDecodeError:
            val = v
        out.append((k, val))
    return tuple(out)


def cmd_collect(args: argparse.Namespace) -> int:
    import_robosuite()
    from .collect import CollectConfig, collect

    cfg = CollectConfig(
        task=args.task, episodes=args.episodes, out=args.out, workers=args.workers, seed_start=args.seed_start,
        image_size=args.image_size, cameras=tuple(args.cameras), task_kwargs=parse_task_kwargs(args.task_arg),
        progress=not args.no_progress,
    )
    try:
        summary = collect(cfg)
    except ValueError as exc:
        print(f"dynamem collect: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    import_robosuite()
    from .show import show_task

    try:
        paths = show_task(args.task, args.out, seed=args.seed, image_size=args.image_size,
                          task_kwargs=dict(parse_task_kwargs(args.task_arg)))
    except ValueError as exc:
        print(f"dynamem sim show: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(paths))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    import_robosuite()
    from .tasks import get_task_class, task_names

    for name in task_names():
        cls = get_task_class(name)
        doc = (cls.__module__ and sys.modules[cls.__module__].__doc__ or "").strip().splitlines()
        print(f"{name:<14} horizon {cls.default_horizon:<4} {doc[0] if doc else ''}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("collect", help="record scripted-expert demonstrations to HDF5 (resumable)")
    p.add_argument("task", help="task name (dynamem sim list)")
    p.add_argument("--episodes", "-n", type=int, required=True, help="successful demos wanted in the file")
    p.add_argument("--workers", "-w", type=int, default=1, help="worker processes (one env each)")
    p.add_argument("-o", "--out", required=True, help="HDF5 file (appended to / resumed if it exists)")
    p.add_argument("--seed-start", type=int, default=0, help="first seed; seeds are handed out in order")
    p.add_argument("--image-size", type=int, default=128, help="square image side (128 default, 256 option)")
    p.add_argument("--cameras", nargs="*", default=list(CAMERA_CHOICES), choices=CAMERA_CHOICES)
    p.add_argument("--task-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="task option, e.g. n_presses=3 (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect, resumable=True)

    sim = subparsers.add_parser("sim", help="simulation tasks: show, list")
    sub = sim.add_subparsers(dest="sim_verb", required=True)
    s = sub.add_parser("show", help="PNG contact sheet + MP4 of one expert episode")
    s.add_argument("task")
    s.add_argument("-o", "--out", required=True, help="output directory")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--image-size", type=int, default=256)
    s.add_argument("--task-arg", action="append", default=[], metavar="KEY=VALUE")
    s.set_defaults(func=cmd_show)
    ls = sub.add_parser("list", help="registered tasks")
    ls.set_defaults(func=cmd_list)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dynamem")
    register(parser.add_subparsers(dest="verb", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
