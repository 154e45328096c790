"""Shared helpers of the eval/replay tests: the root conftest's real-server launcher, loaded by path (two
conftest.py files in one session share the module name ``conftest``, so importing it by name is ambiguous)."""

import importlib.util
import sys
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_dynamem_root_conftest", Path(__file__).parents[1] / "conftest.py")
_root = sys.modules.get(_spec.name)
if _root is None:
    _root = importlib.util.module_from_spec(_spec)
    sys.modules[_spec.name] = _root  # dataclasses look their module up while the file executes
    _spec.loader.exec_module(_root)

start_server = _root.start_server
make_client = _root.make_client
free_port = _root.free_port
