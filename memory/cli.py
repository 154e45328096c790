"""Memory flags for ``dynamem serve`` and the ``dynamem memory cache|inspect`` verbs.

``dynamem serve`` calls :func:`add_serve_args` on its parser and :func:`wrap_from_args` on the backbone it built
(and :func:`merge_config` with the ``[memory]`` table of its TOML file); the main CLI calls :func:`register`.
Standalone: ``python -m dynamem.memory.cli memory cache EPISODES.h5 -o CACHE.h5``.
"""

from __future__ import annotations

import argparse
import json
import sys

from .config import EncoderConfig, MemoryConfig

__all__ = ["add_serve_args", "config_from_args", "main", "merge_config", "register", "wrap_from_args"]

MEMORY_CHOICES = ("dynamem", "multibank", "tokenmerge", "slot", "none")


def _add_memory_args(p: argparse.ArgumentParser, default_memory: str | None) -> None:
    g = p.add_argument_group("memory (DynaMem middleware)")
    g.add_argument("--memory", choices=MEMORY_CHOICES, default=default_memory,
                   help="memory bank behind the middleware (default: dynamem = append-only K=32; none: no "
                        "middleware)")
    g.add_argument("--encoder", default=None, metavar="builtin|cosmos:PATH",
                   help="frozen video encoder: the built-in one (default) or a local Cosmos encoder.jit")
    g.add_argument("--zero-memory", action="store_true", default=None,
                   help="mask all memory at inference for every request (the zeroing diagnostic)")
    g.add_argument("--memory-config", default=None, metavar="FILE",
                   help="JSON file with a MemoryConfig (bank sizes, anchor thresholds, encoder, ...); flags win")


def add_serve_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--memory --encoder --zero-memory --memory-config`` to ``dynamem serve``."""
    _add_memory_args(parser, default_memory=None)


def merge_config(args: argparse.Namespace, table: dict) -> None:
    """Fill flags not given on the command line from a ``[memory]`` TOML table (``type``/``memory``,
    ``encoder``, ``zero_memory``, and any MemoryConfig field)."""
    table = dict(table)
    if getattr(args, "memory", None) is None:
        args.memory = table.pop("memory", table.pop("type", None))
    else:
        table.pop("memory", None)
        table.pop("type", None)
    if getattr(args, "encoder", None) is None and isinstance(table.get("encoder"), str):
        args.encoder = table.pop("encoder")
    if getattr(args, "zero_memory", None) is None and "zero_memory" in table:
        args.zero_memory = bool(table.pop("zero_memory"))
    if table:
        args._memory_table = table


def config_from_args(args: argparse.Namespace) -> MemoryConfig:
    d: dict = {}
    path = getattr(args, "memory_config", None)
    if path:
        with open(path) as f:
            d = json.load(f)
    d.update(getattr(args, "_memory_table", {}) or {})
    cfg = MemoryConfig.from_dict(d)
    kw: dict = {}
    mem = getattr(args, "memory", None)
    if mem and mem != "none" and mem != cfg.bank.name:
        from .banks import BANK_CONFIGS
        kw["bank"] = BANK_CONFIGS[mem]()
    enc = getattr(args, "encoder", None)
    if enc:
        e = EncoderConfig.parse(enc)
        kw["encoder"] = EncoderConfig(path=e.path, dtype=e.dtype, device=cfg.encoder.device,
                                      threads=cfg.encoder.threads, width=cfg.encoder.width, seed=cfg.encoder.seed)
    if getattr(args, "zero_memory", None):
        kw["zero_memory"] = True
    return cfg.with_(**kw) if kw else cfg


def wrap_from_args(policy, args: argparse.Namespace):
    """The backbone wrapped in DynaMem as the flags say, or unchanged for ``--memory none`` / no memory flag."""
    mem = getattr(args, "memory", None)
    if mem in (None, "none") and not getattr(args, "memory_config", None) and \
            not getattr(args, "_memory_table", None):
        return policy
    if mem == "none":
        return policy
    from .middleware import DynaMem

    return DynaMem(policy, config_from_args(args))


# ------------------------------------------------------------------------------------------------ verbs
def _cmd_cache(args) -> int:
    from .cache import build_cache_file

    cfg = config_from_args(args)
    eps = [int(x) for x in args.episodes.split(",")] if args.episodes else None
    caches = build_cache_file(args.episodes_file, args.output, cfg, episodes=eps,
                              log=(lambda m: print(m, file=sys.stderr)) if not args.quiet else None)
    n = sum(int(c.anchor.sum()) for c in caches)
    print(json.dumps({"episodes": len(caches), "steps": int(sum(len(c.anchor) for c in caches)), "writes": n,
                      "bank": cfg.bank.name, "output": args.output}))
    return 0


def _cmd_inspect(args) -> int:
    from .cache import read_cache
    from .inspect import plot_episode

    _, caches = read_cache(args.cache)
    if not 0 <= args.episode < len(caches):
        raise SystemExit(f"--episode {args.episode}: {args.cache} has {len(caches)} episode(s)")
    c = caches[args.episode]
    out = args.output or f"{c.name}_anchors.png"
    plot_episode(c, out)
    print(json.dumps({"episode": c.name, "steps": len(c.anchor), "writes": [int(s) for s in c.write_steps],
                      "events": [[int(e), int(ch)] for e, ch in c.events], "output": out}))
    return 0


def register(subparsers) -> None:
    """Add ``memory cache`` and ``memory inspect`` to the main ``dynamem`` parser."""
    p = subparsers.add_parser("memory", help="DynaMem offline cache and inspection")
    sub = p.add_subparsers(dest="memory_verb", required=True)
    c = sub.add_parser("cache", help="anchors and bank contents at every step of every recorded episode",
                       description="Compute, with the same code as the server, the memory of every step of the "
                                   "episodes in a robomimic-style HDF5 file.")
    c.add_argument("episodes_file", metavar="EPISODES.h5")
    c.add_argument("-o", "--output", required=True, metavar="CACHE.h5")
    c.add_argument("--episodes", default=None, help="comma-separated episode positions (default: all)")
    c.add_argument("--quiet", action="store_true")
    _add_memory_args(c, default_memory=None)      # None: the bank of --memory-config (default dynamem)
    c.set_defaults(func=_cmd_cache)
    i = sub.add_parser("inspect", help="PNG of an episode's anchor timeline over proprio, and the stored frames")
    i.add_argument("cache", metavar="CACHE.h5")
    i.add_argument("--episode", type=int, default=0)
    i.add_argument("-o", "--output", default=None, metavar="out.png")
    i.set_defaults(func=_cmd_inspect)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dynamem.memory.cli")
    sub = parser.add_subparsers(dest="verb", required=True)
    register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, IndexError) as exc:
        raise SystemExit(f"dynamem memory: {exc}") from None


if __name__ == "__main__":
    sys.exit(main())
