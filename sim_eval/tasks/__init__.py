"""dynamem.sim_eval.tasks — the memory tasks (importing this package registers all of them; needs robosuite).

    from dynamem.sim_eval.tasks import make_task, task_names
    env = make_task("PutBackBlock", image_size=128)
"""

from importlib import import_module
from pathlib import Path

from .base import MemoryTask, TaskConfig, TaskEnv, get_task_class, make_task, register_task, task_names

_TASK_MODULES = ("pick_place", "put_back_block", "press_button_n", "bin_fill", "reopen_drawer")

# A task module whose file is absent is skipped; one that exists but fails to import raises.
for _mod in _TASK_MODULES:
    if (Path(__file__).with_name(f"{_mod}.py")).exists():
        import_module(f"{__name__}.{_mod}")

__all__ = ["MemoryTask", "TaskConfig", "TaskEnv", "get_task_class", "make_task", "register_task", "task_names"]
