"""The parent of ``dynamem eval --shards N``: N shard worker processes, their JSON-lines progress, their end.

Each worker is ``python -m dynamem.cli eval --plan run.json --shard i/N --progress jsonl --resume``; a thread
per worker turns its stdout lines into events on one queue, which :class:`Supervisor` folds into a progress bar
and a tally. A worker that cannot reach its policy server says so in a ``fatal`` event, which the parent
prints as one line with the fix.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path

from dynamem.lifetime import die_with_parent_env

__all__ = ["Supervisor", "spawn_worker"]


def spawn_worker(plan_path: Path, run_dir: Path, shard: int, n: int, log_dir: Path) -> subprocess.Popen:
    """Start shard ``shard`` of ``n`` as a child process; its stderr goes to ``log_dir/shard-i-of-n.log``."""
    args = [sys.executable, "-m", "dynamem.cli", "eval", "--plan", str(plan_path), "-o", str(run_dir),
            "--shard", f"{shard}/{n}", "--progress", "jsonl", "--resume"]
    log_dir.mkdir(parents=True, exist_ok=True)
    err = open(log_dir / worker_log_name(shard, n), "ab")  # noqa: SIM115 - closed by stop()
    env = {**os.environ, "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1"),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           **die_with_parent_env()}  # no orphan keeps recording behind a resumed run's back
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, env=env, text=True, bufsize=1)
    p._dynamem_log = err  # closed by the parent when the worker ends
    return p


def worker_log_name(shard: int, n: int) -> str:
    return f"shard-{shard}-of-{n}.log"


def _pump(shard: int, proc: subprocess.Popen, events: queue.Queue) -> None:
    for line in proc.stdout:
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            events.put((shard, json.loads(line)))
        except ValueError:
            continue
    events.put((shard, {"event": "exit", "rc": proc.wait()}))


class Supervisor:
    """N shard workers of one run: start them, follow their events until every one has exited, stop them.

    ``done``: episodes of the plan already recorded when the run started (the bar starts there).
    After :meth:`follow`: ``errors`` (errored episodes + failed workers), ``fatal`` (one-line reasons a
    worker could not run at all, e.g. no server at its endpoint), ``ok``/``fails`` episode outcomes.
    """

    def __init__(self, plan_path: Path, run_dir: Path, num_shards: int):
        self.plan_path, self.run_dir, self.num_shards = plan_path, run_dir, num_shards
        self.workers: list[subprocess.Popen] = []
        self.events: queue.Queue = queue.Queue()
        self.errors = self.ok = self.fails = 0
        self.fatal: list[str] = []
        self._bar = None

    def start(self) -> None:
        for i in range(self.num_shards):
            w = spawn_worker(self.plan_path, self.run_dir, i, self.num_shards, self.run_dir / "logs")
            self.workers.append(w)
            threading.Thread(target=_pump, args=(i, w, self.events), daemon=True).start()

    def _say(self, msg: str) -> None:
        (self._bar.write(msg, file=sys.stderr) if self._bar is not None else print(msg, file=sys.stderr))

    def _open_bar(self, total: int, done: int) -> None:
        try:
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, desc=f"eval {self.num_shards} shard(s)", unit="ep",
                             dynamic_ncols=True)
        except ImportError:  # pragma: no cover
            self._bar = None

    def _on_event(self, shard: int, ev: dict) -> bool:
        """Fold one event into the tally; True when it says the worker has exited."""
        kind = ev.get("event")
        if kind == "episode":
            self.ok += bool(ev["success"])
            self.fails += not ev["success"]
            if self._bar is not None:
                self._bar.update(1)
                self._bar.set_postfix_str(f"success {self.ok}/{self.ok + self.fails}")
        elif kind == "error":
            self.errors += 1
            self._say(f"shard {shard}: {ev['task']} seed {ev['seed']} arm {ev['arm']}: {ev['error']}")
        elif kind == "fatal":
            if ev["error"] not in self.fatal:
                self.fatal.append(ev["error"])
                self._say(f"dynamem eval: {ev['error']}")
        elif kind == "exit":
            if ev["rc"] != 0:
                self.errors += 1
                if not self.fatal:  # a fatal event already said why, with the fix
                    self._say(f"shard {shard} exited with {ev['rc']}; its log: "
                              f"{self.run_dir / 'logs' / worker_log_name(shard, self.num_shards)}")
            return True
        return False

    def follow(self, total: int, done: int, progress: bool = True) -> None:
        """Until every worker has exited: update the bar, print errors. Each wait is bounded (1 s) and ends
        early if the workers are gone; a worker's exit is always reported by its pump thread."""
        if progress:
            self._open_bar(total, done)
        ended = 0
        try:
            while ended < len(self.workers):
                try:
                    shard, ev = self.events.get(timeout=1.0)
                except queue.Empty:
                    continue
                ended += self._on_event(shard, ev)
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None

    def stop(self) -> None:
        """Terminate workers still running (SIGTERM, then SIGKILL after 10 s) and close their logs."""
        for w in self.workers:
            if w.poll() is None:
                w.terminate()
                try:
                    w.wait(10)
                except subprocess.TimeoutExpired:
                    w.kill()
                    w.wait(5)
            w._dynamem_log.close()
