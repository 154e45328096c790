"""Backbone registry: one file per backbone, each registering a factory by name.

Factories take keyword arguments (from ``--arg key=value`` flags or the ``[backbone]`` table of a config file)
and return a :class:`~dynamem.protocol.BasePolicy`. Backbone modules are imported lazily, so a server that
hosts the numpy built-in never imports torch, openpi or robosuite.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Callable

from dynamem.protocol import BasePolicy

__all__ = ["register_backbone", "make_backbone", "available_backbones"]

_FACTORIES: dict[str, Callable[..., BasePolicy]] = {}

# name -> module that registers it when imported, or "module:factory" for backbones defined in packages that
# must not import the server (sim_eval's scripted experts): the server reaches them by name only.
_LAZY: dict[str, str] = {
    "builtin": "dynamem.server.adapters.builtin",
    "noop": "dynamem.server.adapters.builtin",
    "mlp": "dynamem.server.adapters.torch_mlp",
    "memvla": "dynamem.server.adapters.memvla",
    "scripted": "dynamem.sim_eval.backbones:make_scripted",
    "scripted-memoryless": "dynamem.sim_eval.backbones:make_scripted_memoryless",
    "replay": "dynamem.sim_eval.backbones:make_replay",
}


def register_backbone(name: str, module: str | None = None):
    """Decorator: ``@register_backbone("builtin")`` on a factory ``(**kwargs) -> BasePolicy``."""

    def deco(fn):
        if name in _FACTORIES and _FACTORIES[name] is not fn:
            raise ValueError(f"backbone {name!r} is registered twice")
        _FACTORIES[name] = fn
        return fn

    return deco


def lazy_backbone(name: str, module: str) -> None:
    """Name a backbone by ``"module"`` (registers itself on import) or ``"module:factory"``."""
    _LAZY.setdefault(name, module)


def available_backbones() -> list[str]:
    return sorted(set(_FACTORIES) | set(_LAZY))


def make_backbone(name: str, **kwargs) -> BasePolicy:
    if name not in _FACTORIES and name in _LAZY:
        module, _, attr = _LAZY[name].partition(":")
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            raise ValueError(f"backbone {name!r} needs {module} which failed to import ({exc}); install the "
                             "extra it needs, e.g. pip install 'dynamem[sim]'") from None
        if attr:
            _FACTORIES[name] = getattr(mod, attr)
    if name not in _FACTORIES:
        close = difflib.get_close_matches(name, available_backbones(), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"backbone {name!r} does not exist.{hint} Available: {', '.join(available_backbones())}")
    try:
        return _FACTORIES[name](**kwargs)
    except TypeError as exc:
        raise ValueError(f"bad arguments for backbone {name!r}: {exc}") from None
