"""The one way sim_eval imports robosuite: quietly, with the EGL renderer by default.

Importing robosuite 1.5 prints warnings that say nothing about our tasks: no private macro file, no
``robosuite_models`` package, no mink-based whole-body IK (the last two concern robots and controllers we do not
use). :func:`import_robosuite` drops exactly those three messages while robosuite is imported, then sets robosuite's
logger to ERROR so that per-env INFO/WARNING chatter stays off the terminal too; errors still show.

Every robosuite import in the package goes through here: ``dynamem.sim_eval.tasks`` calls it before its first
``from robosuite ...``, and everything else that touches robosuite imports the tasks package first.
"""

from __future__ import annotations

import logging
import os
from types import ModuleType

__all__ = ["ROBOSUITE_LOGGER", "import_robosuite"]

ROBOSUITE_LOGGER = "robosuite_logs"
"""The name of robosuite's own logger."""

_IMPORT_NOISE = (
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run:",
    "Could not import robosuite_models",
    "Could not load the mink-based whole-body IK",
)


class _DropImportNoise(logging.Filter):
    """Drops the import-time messages listed in ``_IMPORT_NOISE``; lets every other record through."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith(_IMPORT_NOISE)


def missing_sim_message(exc: ImportError, what: str) -> str:
    """The message for an ImportError met while importing the simulator: "install the extra" only when a
    package of the extra itself is missing, else the real cause (e.g. a system library that mujoco or opencv
    cannot load), so a user does not reinstall what is already there."""
    missing = getattr(exc, "name", None) or ""
    if missing.split(".")[0] in ("robosuite", "mujoco", "gymnasium"):
        return f"{what} needs {missing.split('.')[0]}: pip install 'dynamem[sim]'"
    return (f"{what}: importing robosuite failed ({type(exc).__name__}: {exc}); the sim extra is installed but "
            "something it loads is not (a system library such as libGL/libEGL/libgthread, or a Python package)")


def import_robosuite() -> ModuleType:
    """Import robosuite without its import-time warnings; returns the module.

    ``MUJOCO_GL`` defaults to ``egl`` (headless rendering) unless already set: it must be set before mujoco is
    first imported, which robosuite does. Raises ImportError naming the extra to install when robosuite is absent.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if not any(isinstance(f, _DropImportNoise) for f in logger.filters):
        logger.addFilter(_DropImportNoise())   # robosuite adds its handler on import but keeps our filter
    try:
        robosuite = _import_on_own_stack("robosuite")
    except ImportError as exc:
        raise ImportError(missing_sim_message(exc, "dynamem.sim_eval")) from exc
    logger.setLevel(logging.ERROR)             # robosuite set INFO while importing
    return robosuite


def _import_on_own_stack(module: str) -> ModuleType:
    """``importlib.import_module`` on a short-lived thread, so that no frame of the caller is on the importing
    stack. A library that keeps an exception it caught while importing keeps that exception's traceback, and with
    it every frame below: PyOpenGL (under robosuite) keeps its ``ImportError`` for ``OpenGL_accelerate``
    (``OpenGL._dispatch._IMPORT_ERROR``). Imported from the memvla training loader, that kept the loader's frame
    and its locals alive for the life of the process (on 160 PressButtonN demos, 628 MiB of cached bank states)."""
    import importlib
    import sys
    import threading

    if module in sys.modules:
        return sys.modules[module]
    out: dict = {}

    def run():
        try:
            out["module"] = importlib.import_module(module)
        except BaseException as e:  # noqa: BLE001 - re-raised on the caller's thread
            out["error"] = e

    t = threading.Thread(target=run, name=f"import {module}", daemon=True)
    t.start()
    t.join()
    if "error" in out:
        raise out.pop("error")
    return out["module"]
