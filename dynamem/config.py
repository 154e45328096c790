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
    """The parsed TOML file (``{}`` without one); top-level names outside ``tables`` are refused.

    A top-level ``base = "other.toml"`` (a path relative to the file that names it) reads that file first and
    lays this one over it: a key given here replaces the base's, tables merge key by key (nested tables too),
    arrays are replaced whole. Bases may chain; a file that reaches itself again is refused. So a variant of
    a recipe keeps only what differs::

        base = "study_banks.toml"
        [study]
        tasks = ["BinFill"]
    """
    if not path:
        return {}
    return _load_layered(Path(path), sorted(tables), ())


def _load_layered(path: Path, tables: list[str], chain: tuple[Path, ...]) -> dict[str, Any]:
    where = " (the base of " + " <- ".join(str(p) for p in reversed(chain)) + ")" if chain else ""
    try:
        conf = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist{where}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    base = conf.pop("base", None)
    for name, value in conf.items():
        if name not in tables:
            raise ConfigError(f"{path}: unknown table [{name}]{suggest(name, tables)} (known: "
                              f"{', '.join(f'[{t}]' for t in tables)}, and base = \"FILE.toml\")")
        if not isinstance(value, (dict, list)):
            raise ConfigError(f"{path}: {name!r} must be a table, got {type(value).__name__}")
    if base is None:
        return conf
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base must be the path of a TOML file (relative to {path.parent}), "
                          f"got {base!r}")
    base_path = (path.parent / base).resolve()
    seen = (*chain, path.resolve())
    if base_path in seen:
        raise ConfigError(f"{path}: base = {base!r} leads back to {base_path} (a cycle: "
                          + " -> ".join(str(p) for p in (*seen, base_path)) + ")")
    return _layer(_load_layered(base_path, tables, seen), conf)


def _layer(under: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``under`` with ``over`` laid on it: dicts merge key by key, anything else is replaced."""
    out = dict(under)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _layer(out[key], value)
        else:
            out[key] = value
    return out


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
