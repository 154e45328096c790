"""``dynamem <verb>``: one CLI for the whole system.

Each package adds its verbs through ``register(subparsers)`` in its own ``cli.py``; handlers import their heavy
dependencies (torch, robosuite) only when run, so ``dynamem --help`` is fast and needs neither.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from dynamem.config import ConfigError
from dynamem.lifetime import EXIT_INTERRUPTED, arm_parent_death

# (module, required): an optional verb module that fails to import (a missing extra) is skipped; the core
# verbs work without it.
_VERBS = (
    ("dynamem.server.cli", True),
    ("dynamem.client.cli", True),
    ("dynamem.memory.cli", False),
    ("dynamem.sim_eval.cli", False),
    ("dynamem.sim_eval.eval_cli", False),
    ("dynamem.memvla.cli", False),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dynamem", description="Policy serving for memory-augmented robot "
                                     "policies: Zenoh + msgpack server, DynaMem memory, thin clients.")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for module, required in _VERBS:
        try:
            mod = importlib.import_module(module)
        except ImportError:
            if required:
                raise
            continue
        if hasattr(mod, "register"):
            mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    arm_parent_death()  # a child of `dynamem eval --shards N` (or a Ray actor) goes when its parent does
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:  # a config file or flag value to fix: one line, no traceback
        print(f"dynamem {args.verb}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the verb's own cleanup (servers, shards, part files) has run; no traceback
        # a verb whose work is appended as it finishes says so in its parser (set_defaults(resumable=True))
        hint = "; re-running the same command resumes it" if getattr(args, "resumable", False) else ""
        print(f"dynamem {args.verb}: interrupted{hint}", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
