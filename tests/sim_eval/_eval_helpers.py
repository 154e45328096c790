"""Shared helpers of the eval/replay tests: the root conftest's real-server launcher, loaded by path (two
conftest.py files in one session share the module name ``conftest``, so importing it by name is ambiguous)."""

import importlib.util
import json
import queue
import sys
import threading
import time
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



class StdoutLines:
    """A child's stdout lines, read by a thread, so a test waits for the next one with a deadline instead of
    blocking on ``for line in proc.stdout`` forever."""

    def __init__(self, proc):
        self._q: queue.Queue = queue.Queue()

        def pump():
            for line in proc.stdout:
                self._q.put(line)
            self._q.put(None)  # end of output

        threading.Thread(target=pump, daemon=True).start()

    def get(self, timeout: float) -> str:
        """The next line; AssertionError if none comes within ``timeout`` s or the output ends."""
        try:
            line = self._q.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no output line within {timeout} s") from None
        assert line is not None, "the process ended before the line"
        return line


class JsonLines:
    """The JSON-lines events a child prints (``dynamem eval --progress jsonl``), awaited with a deadline."""

    def __init__(self, proc):
        self._lines = StdoutLines(proc)

    def wait_for(self, pred, timeout_s: float) -> dict:
        """The first event for which ``pred(event)`` holds; AssertionError at the deadline or at EOF."""
        deadline = time.monotonic() + timeout_s
        while True:
            line = self._lines.get(timeout=max(deadline - time.monotonic(), 0.001))
            if line.startswith("{"):
                try:
                    ev = json.loads(line)
                except ValueError:
                    continue
                if pred(ev):
                    return ev
