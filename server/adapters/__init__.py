"""Backbone registry: one file per backbone, each registering a factory by name.

Factories take keyword arguments (from ``--arg key=value`` flags or the ``[backbone]`` table of a config file)
and return a :class:`~dynamem.protocol.BasePolicy`. Backbone modules are imported lazily, so a server that
hosts the numpy built-in never imports torch, openpi or robosuite.

- ``builtin``, ``noop`` (builtin.py): numpy, CPU; ``mlp`` (torch_mlp.py): torch
- ``scripted``, ``scripted-memoryless`` (scripted.py): sim_eval's scripted experts (robosuite, at first episode)
- ``replay`` (replay.py): the recorded actions of a demo file (h5py)
- ``pi05`` (pi05.py): LeRobot's π0.5 in process, DynaMem tokens in its prefix (LeRobot 0.4.4, installed with
  ``--no-deps``: scripts/lerobot-nodeps.txt)
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable

from dynamem.protocol import BasePolicy

__all__ = ["available_backbones", "make_backbone", "register_backbone"]

_FACTORIES: dict[str, Callable[..., BasePolicy]] = {}

# name -> the module that registers it when imported
_LAZY: dict[str, str] = {
    "builtin": "dynamem.server.adapters.builtin",
    "noop": "dynamem.server.adapters.builtin",
    "mlp": "dynamem.server.adapters.torch_mlp",
    "memvla": "dynamem.server.adapters.memvla",
    "pi05": "dynamem.server.adapters.pi05",
    "scripted": "dynamem.server.adapters.scripted",
    "scripted-memoryless": "dynamem.server.adapters.scripted",
    "replay": "dynamem.server.adapters.replay",
    "openpi-remote": "dynamem.server.adapters.openpi_remote",
    "cosmos-http": "dynamem.server.adapters.cosmos_http",
    "dreamzero-ws": "dynamem.server.adapters.dreamzero_ws",
    "gr00t-zmq": "dynamem.server.adapters.gr00t_zmq",
}


def flag_arg(v, name: str = "flag") -> bool:
    """A backbone's boolean ``--arg NAME=VALUE``: a bool as is, or 1/true/yes/on, 0/false/no/off (any case);
    any other value is refused with a message that names the argument."""
    if isinstance(v, bool):
        return v
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    t = str(v).strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{name}={v!r}: use true or false (1/0, yes/no, on/off)")


def register_backbone(name: str, module: str | None = None):
    """Decorator: ``@register_backbone("builtin")`` on a factory ``(**kwargs) -> BasePolicy``."""

    def deco(fn):
        if name in _FACTORIES and _FACTORIES[name] is not fn:
            raise ValueError(f"backbone {name!r} is registered twice")
        _FACTORIES[name] = fn
        return fn

    return deco


def lazy_backbone(name: str, module: str) -> None:
    """Name a backbone by the module that registers it (with :func:`register_backbone`) when imported."""
    _LAZY.setdefault(name, module)


def available_backbones() -> list[str]:
    return sorted(set(_FACTORIES) | set(_LAZY))


def make_backbone(name: str, **kwargs) -> BasePolicy:
    if name not in _FACTORIES and name in _LAZY:
        module = _LAZY[name]
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ValueError(f"backbone {name!r} needs {module} which failed to import ({exc}); install the "
                             "extra it needs, e.g. pip install 'dynamem[sim]'") from None
    if name not in _FACTORIES:
        close = difflib.get_close_matches(name, available_backbones(), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"backbone {name!r} does not exist.{hint} Available: {', '.join(available_backbones())}")
    try:
        return _FACTORIES[name](**kwargs)
    except TypeError as exc:
        raise ValueError(f"bad arguments for backbone {name!r}: {exc}") from None
