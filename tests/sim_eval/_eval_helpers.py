"""Shared helpers of the eval/replay tests: the suite's real-server launcher (tests/serverprocs.py) and readers of a
child's output that wait with a deadline."""

import json
import os
import queue
import threading
import time
from pathlib import Path

from dynamem.client.launch import free_port
from serverprocs import make_client, start_server

__all__ = ["JsonLines", "StdoutLines", "free_port", "make_client", "start_server"]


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


def procs_mentioning(text: str) -> list[int]:
    """Pids of the other processes whose command line contains ``text``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")
            except OSError:
                continue
            if text in cmd:
                out.append(int(d.name))
    return out


def describe_procs(pids: list[int]) -> str:
    """One line per pid: its state, parent and command line (what a failed "nothing outlived" check prints)."""
    lines = []
    for pid in sorted(set(pids)):
        d = Path("/proc") / str(pid)
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")[:300]
            status = dict(ln.split(":\t", 1) for ln in (d / "status").read_text().splitlines() if ":\t" in ln)
        except OSError:
            continue
        lines.append(f"pid {pid} state {status.get('State', '?').strip()} ppid {status.get('PPid', '?').strip()} "
                     f"threads {status.get('Threads', '?').strip()}: {cmd}")
    return "\n".join(lines)
