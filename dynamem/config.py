"""Typed configuration for the ``dynamem`` verbs: a TOML file plus flags, flags winning, defaults in one place.

Every verb that takes ``--config FILE.toml`` describes its settings as one frozen dataclass (``ServeConfig`` in
``dynamem.server.cli``, ``EvalConfig`` in ``dynamem.sim_eval.eval_cli``, ``MemoryFlags`` in
``dynamem.memory.cli``). The dataclass fields hold the defaults and ``__post_init__`` validates them; the
argparse flags default to ``None`` ("not given"), so a value comes from the command line if given, else from
the file, else from the dataclass. A key the dataclass does not know is refused with a did-you-mean::

    configs/server.toml [batching]: unknown key 'max_batchs'; did you mean 'max_batch'? (known: ...)

Why a small loader over argparse and not ``tyro``: the verbs' flags are a compatibility contract
(``--arg k=v`` and ``--listen`` repeated, ``-o``, ``--serve-flags=--zero-memory``, ``--tasks A,B``), and
tyro derives its own flag spellings and repeat rules from the types; reproducing the existing ones through
its annotations would be more code than this module, and it would add three packages (tyro, typeguard,
docstring_parser) to the base install that a robot-side ``dynamem serve`` image does not otherwise need.
argparse stays the parser; this module adds only what it lacks: the file, the precedence and the refusals.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["ConfigError", "check_keys", "field_defaults", "given", "load_toml", "merge_into", "suggest"]


class ConfigError(ValueError):
    """A configuration file or flag value that cannot be used; the message says what to change."""


def suggest(key: str, known: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest known name, or ``""``."""
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_keys(where: str, table: Mapping[str, Any], known: Iterable[str]) -> None:
    """Refuse keys of ``table`` that are not in ``known``, naming the closest known key."""
    known = sorted(known)
    for key in table:
        if key not in known:
            raise ConfigError(f"{where}: unknown key {key!r}{suggest(key, known)} (known: {', '.join(known)})")


def load_toml(path: str | Path | None, tables: Iterable[str]) -> dict[str, Any]:
    """The parsed TOML file (``{}`` without one); top-level names outside ``tables`` are refused."""
    if not path:
        return {}
    path = Path(path)
    try:
        conf = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    tables = sorted(tables)
    for name, value in conf.items():
        if name not in tables:
            raise ConfigError(f"{path}: unknown table [{name}]{suggest(name, tables)} (known: "
                              f"{', '.join(f'[{t}]' for t in tables)})")
        if not isinstance(value, (dict, list)):
            raise ConfigError(f"{path}: {name!r} must be a table, got {type(value).__name__}")
    return conf


def field_defaults(cls: type) -> dict[str, Any]:
    """``{field: default}`` of a dataclass (default factories called), for help texts."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def given(args: argparse.Namespace, keymap: Mapping[str, str]) -> dict[str, Any]:
    """``{config key: flag value}`` for the flags given on the command line (``keymap``: key -> dest)."""
    out = {}
    for key, dest in keymap.items():
        v = getattr(args, dest, None)
        if v is not None:
            out[key] = v
    return out


def merge_into(cls: type, where: str, file_table: Mapping[str, Any], flags: Mapping[str, Any],
               extra: Mapping[str, Any] | None = None) -> Any:
    """``cls(**{**file_table, **flags, **extra})`` after refusing unknown file keys; a ValueError or TypeError
    from the dataclass's validation comes back as a ConfigError naming ``where``."""
    names = {f.name for f in dataclasses.fields(cls)}
    check_keys(where, file_table, names)
    values = {**dict(file_table), **dict(flags), **dict(extra or {})}
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where}: {exc}") from None
