"""Memory flags for ``dynamem serve`` and the ``dynamem memory cache|inspect`` verbs.

``dynamem serve`` calls :func:`add_serve_args` on its parser and builds a :class:`MemoryFlags` (the typed memory
settings: flags over its TOML file's ``[memory]`` table, see ``dynamem.config``) to wrap its backbone; the main
CLI calls :func:`register`.
Standalone: ``python -m dynamem.memory.cli memory cache EPISODES.h5 -o CACHE.h5``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from dynamem.config import check_keys, suggest

from .config import EncoderConfig, MemoryConfig

__all__ = ["MemoryFlags", "add_serve_args", "config_from_args", "main", "merge_config", "register",
           "wrap_from_args"]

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


# The [memory] table's own keys; every other key is a MemoryConfig field.
_TABLE_KEYS = ("memory", "type", "encoder", "zero_memory")


@dataclass(frozen=True)
class MemoryFlags:
    """The memory settings of one ``dynamem serve`` / ``dynamem memory cache``: flags over the ``[memory]``
    TOML table over the JSON ``memory_config`` file over :class:`MemoryConfig`'s defaults.

    ``memory``: a bank name (``MEMORY_CHOICES``) or None (the config's bank; for serve: no middleware unless
    some memory setting is given). ``overrides``: MemoryConfig fields from the TOML table.
    """

    memory: str | None = None
    encoder: str | None = None
    zero_memory: bool = False
    memory_config: str | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.memory is not None and self.memory not in MEMORY_CHOICES:
            raise ValueError(f"memory {self.memory!r}{suggest(self.memory, MEMORY_CHOICES)} (one of "
                             f"{', '.join(MEMORY_CHOICES)})")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], flags: Mapping[str, Any] | None = None) -> MemoryFlags:
        """From a ``[memory]`` table (``memory``/``type``, ``encoder``, ``zero_memory``, MemoryConfig fields)
        and the flags given on the command line (``memory``, ``encoder``, ``zero_memory``, ``memory_config``:
        None means not given)."""
        table = dict(table)
        check_keys("[memory]", table, {*_TABLE_KEYS, *(f.name for f in fields(MemoryConfig))})
        flags = {k: v for k, v in (flags or {}).items() if v is not None}
        file_memory = table.pop("memory", table.pop("type", None))
        encoder = table.pop("encoder") if isinstance(table.get("encoder"), str) else None
        zero = table.pop("zero_memory", None)
        return cls(memory=flags.get("memory", file_memory), encoder=flags.get("encoder", encoder),
                   zero_memory=bool(flags.get("zero_memory", zero) or False),
                   memory_config=flags.get("memory_config"), overrides=table)

    @classmethod
    def from_args(cls, args: argparse.Namespace, table: Mapping[str, Any] | None = None) -> MemoryFlags:
        return cls.from_table(table or getattr(args, "_memory_table", None) or {},
                              {k: getattr(args, k, None) for k in ("memory", "encoder", "zero_memory",
                                                                   "memory_config")})

    @property
    def wraps(self) -> bool:
        """Whether ``dynamem serve`` puts DynaMem in front of the backbone: a bank, a config file or config
        fields are given (``--encoder``/``--zero-memory`` alone tune a memory, they do not ask for one)."""
        if self.memory == "none":
            return False
        return bool(self.memory or self.memory_config or self.overrides)

    def config(self) -> MemoryConfig:
        d: dict = {}
        if self.memory_config:
            with open(self.memory_config) as f:
                d = json.load(f)
        d.update(self.overrides)
        cfg = MemoryConfig.from_dict(d)
        kw: dict = {}
        if self.memory and self.memory != "none" and self.memory != cfg.bank.name:
            from .banks import BANK_CONFIGS
            kw["bank"] = BANK_CONFIGS[self.memory]()
        if self.encoder:
            e = EncoderConfig.parse(self.encoder)
            kw["encoder"] = EncoderConfig(path=e.path, dtype=e.dtype, device=cfg.encoder.device,
                                          threads=cfg.encoder.threads, width=cfg.encoder.width,
                                          seed=cfg.encoder.seed)
        if self.zero_memory:
            kw["zero_memory"] = True
        return cfg.with_(**kw) if kw else cfg

    def wrap(self, policy):
        """The backbone wrapped in DynaMem as configured, or unchanged (``memory = "none"`` / nothing set)."""
        if not self.wraps:
            return policy
        from .middleware import DynaMem

        return DynaMem(policy, self.config())


def merge_config(args: argparse.Namespace, table: dict) -> None:
    """Fill flags not given on the command line from a ``[memory]`` TOML table (``type``/``memory``,
    ``encoder``, ``zero_memory``, and any MemoryConfig field)."""
    m = MemoryFlags.from_args(args, table)
    args.memory, args.encoder, args.zero_memory = m.memory, m.encoder, m.zero_memory or None
    args._memory_table = dict(m.overrides)


def config_from_args(args: argparse.Namespace) -> MemoryConfig:
    return MemoryFlags.from_args(args).config()


def wrap_from_args(policy, args: argparse.Namespace):
    """The backbone wrapped in DynaMem as the flags say, or unchanged for ``--memory none`` / no memory flag."""
    return MemoryFlags.from_args(args).wrap(policy)


# ------------------------------------------------------------------------------------------------ verbs
def _cmd_cache(args) -> int:
    from .cache import build_cache_file

    cfg = config_from_args(args)
    eps = [int(x) for x in args.episodes.split(",")] if args.episodes else None
    caches = build_cache_file(args.episodes_file, args.output, cfg, episodes=eps,
                              log=(lambda m: print(m, file=sys.stderr)) if not args.quiet else None)
    n = sum(len(c.write_steps) for c in caches)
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
