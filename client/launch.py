"""Run ``dynamem serve`` as a real subprocess on a free loopback port, and know when it is ready.

Used by the tests, the benchmarks and anything that embeds a server next to a client::

    with ServerProcess("builtin", "--workers", "2") as sp:      # returns once the server answers meta
        client = PolicyClient(sp.name, namespace=sp.namespace,
                              zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)))

Ready means observable, not "some time has passed": the server's liveliness token is visible from a client
session on its endpoint and its ``meta`` queryable answers (the token is declared after the queryables).
Stopping sends SIGINT (shut down now: the requests already received are answered), then SIGKILL past a
deadline; :meth:`ServerProcess.drain` sends SIGTERM (finish the live episodes, take no new ones, then exit). The server's output goes to a temporary
file (a pipe nobody reads would block a chatty server), read back by :meth:`ServerProcess.output`.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import weakref
from pathlib import Path
from typing import Any, Self

from dynamem.protocol import DEFAULT_LIMITS, Meta, ServerKeys, TransportError, decode_message
from dynamem.protocol.transport import ZenohOptions, map_zenoh_errors, open_session, zenoh_reply_payload

from dynamem.lifetime import die_with_parent_env

__all__ = ["RouterProcess", "ServerProcess", "free_port", "process_memory_mb"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def process_memory_mb(pid: int) -> dict[str, float]:
    """``{"VmRSS": MB, "VmLck": MB}`` of a live process (Linux ``/proc``): what a soak or leak check samples."""
    out: dict[str, float] = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmLck"):
                out[key] = int(value.split()[0]) / 1024.0
    return out


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _read_log(path: str | Path | None) -> str:
    if path is None:
        return ""
    with open(path, errors="replace") as f:
        return f.read()


def _signal_then_kill(proc: subprocess.Popen[str] | None, sig: int, timeout_s: float) -> int | None:
    """Send ``sig`` to a running ``proc``, wait up to ``timeout_s``, then SIGKILL; the exit code (None: no proc)."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.returncode


class ServerProcess:
    """``dynamem serve BACKBONE EXTRA...`` listening on ``<scheme>/127.0.0.1:<port>`` in namespace ``namespace``.

    ``port``/``namespace``/``name`` default to a free port, a fresh random namespace and the backbone name;
    ``backbone=None`` leaves it to a ``--config`` file among ``extra`` (then ``name`` is needed).
    ``client_config``: a Zenoh JSON5 file the readiness check's session loads (e.g. user/password when the
    server demands authentication, or the CA certificate of a TLS server). ``scheme``: the Zenoh link
    protocol of the listen endpoint, ``tcp`` by default; ``tls`` needs a ``--zenoh-config`` among ``extra``
    naming the server's key and certificate, and a ``client_config`` naming the CA. ``env``: extra
    environment variables for the server process.
    ``log_path``: append the server's output to this file (kept) instead of a temporary one.
    ``die_with_parent``: the kernel SIGTERMs the server when the process that started it dies, even by
    ``kill -9`` (:mod:`dynamem.lifetime`; the server arms it itself after exec).
    """

    def __init__(self, backbone: str | None = "builtin", *extra: str, port: int | None = None,
                 namespace: str | None = None, name: str | None = None, env: dict[str, str] | None = None,
                 client_config: str | None = None, log_path: str | Path | None = None,
                 die_with_parent: bool = False, scheme: str = "tcp"):
        self.port = port or free_port()
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        self.namespace = namespace or f"t{uuid.uuid4().hex[:8]}"
        if not (name or backbone):
            raise ValueError("ServerProcess needs a backbone or, when a --config file names it, name=")
        self.name = name or backbone or ""
        self.client_config = client_config
        if "--server-id" in extra:
            self.server_id = extra[list(extra).index("--server-id") + 1]
            own_id: tuple[str, ...] = ()
        else:  # known in advance, so readiness waits for this server's token and no other's
            self.server_id = f"{self.name}-{uuid.uuid4().hex[:10]}"
            own_id = ("--server-id", self.server_id)
        self.keys = ServerKeys(self.namespace, self.name, self.server_id)
        self.args = [sys.executable, "-m", "dynamem.cli", "serve", *([backbone] if backbone else []),
                     "--listen", self.endpoint,
                     "--namespace", self.namespace, "--name", self.name, *own_id, *extra]
        self._env = {**os.environ, **(env or {}), **(die_with_parent_env() if die_with_parent else {})}
        self._log: str | None = str(log_path) if log_path is not None else None
        self.proc: subprocess.Popen[str] | None = None
        self.meta: Meta | None = None

    # ---------------------------------------------------------------- lifecycle
    def start(self, *, wait: bool = True, timeout_s: float = 60.0) -> Self:
        """Spawn the process; with ``wait``, return only once it is ready (see :meth:`wait_ready`)."""
        if self.proc is not None:
            raise RuntimeError("this ServerProcess was already started")
        if self._log is None:
            fd, self._log = tempfile.mkstemp(prefix="dynamem-serve-", suffix=".log")
            os.close(fd)
            weakref.finalize(self, _unlink, self._log)
        else:
            Path(self._log).parent.mkdir(parents=True, exist_ok=True)
        with open(self._log, "a") as out:  # O_APPEND: our reads never move the server's write position
            self.proc = subprocess.Popen(self.args, stdout=out, stderr=subprocess.STDOUT, text=True,
                                         env=self._env)
        if wait:
            self.wait_ready(timeout_s)
        return self

    def wait_ready(self, timeout_s: float = 60.0) -> Meta:
        """Block until the server's token is visible and its meta answers, or raise: ``RuntimeError`` (with
        the server's output) if it exits first, ``TimeoutError`` past ``timeout_s``. Returns its meta."""
        deadline = time.monotonic() + timeout_s
        opts = ZenohOptions(mode="client", connect=(self.endpoint,), config_file=self.client_config)
        session: Any = None
        last: Exception | None = None
        try:
            while time.monotonic() < deadline:
                self._check_running()
                try:
                    if session is None:
                        session = open_session(opts)  # refused until the server listens
                    meta = self._probe(session, min(1.0, max(0.1, deadline - time.monotonic())))
                    if meta is not None:
                        return meta
                except TransportError as exc:
                    last = exc
                time.sleep(0.05)
            self._check_running()
            raise TimeoutError(f"server on {self.endpoint} not ready within {timeout_s:g} s (last: {last}); "
                               f"its output:\n{self.output()}")
        finally:
            if session is not None:
                session.close()

    def _probe(self, session: Any, timeout_s: float) -> Meta | None:
        with map_zenoh_errors(f"readiness check of {self.endpoint}", closed=session.is_closed):
            tokens = session.liveliness().get(self.keys.token, timeout=timeout_s)
            if not any(r.ok is not None for r in tokens):
                return None
            raw = zenoh_reply_payload(session.get(self.keys.endpoint("meta"), timeout=timeout_s))
        self.meta = decode_message(raw, Meta, DEFAULT_LIMITS)
        return self.meta

    def _check_running(self) -> None:
        if self.proc is None:
            raise RuntimeError("this ServerProcess was not started")
        if self.proc.poll() is not None:
            raise RuntimeError(f"server exited early ({self.proc.returncode}):\n{self.output()}")

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` to the server process (e.g. ``signal.SIGTERM`` to watch a graceful drain)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int | None:
        """Send ``sig`` (SIGINT: shut down now, answering what was received; SIGTERM: drain the live episodes
        first), wait up to ``timeout_s``, then SIGKILL; the exit code."""
        return _signal_then_kill(self.proc, sig, timeout_s)

    def drain(self) -> None:
        """SIGTERM without waiting: the server withdraws from discovery, finishes its live episodes (up to its
        ``--drain-timeout``), then exits; see :meth:`running` / ``proc.wait``."""
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL: the server vanishes without withdrawing anything (a crash)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def output(self) -> str:
        """Everything the server printed so far."""
        return _read_log(self._log)

    def __enter__(self) -> Self:
        return self if self.proc is not None else self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class RouterProcess:
    """``dynamem router --listen tcp/127.0.0.1:<port> EXTRA...``: a Zenoh router in a subprocess (replicas and
    clients ``--connect`` to :attr:`endpoint`). Ready when a client session on its endpoint opens. The port is
    kept across :meth:`restart`, so sessions that knew the old router reconnect to the new one.
    ``wrap``: argv words put before the command (e.g. ``nsenter -t PID -n`` to run it in a network namespace;
    then give ``endpoint``, and readiness is the router's own start-up line)."""

    def __init__(self, *extra: str, port: int | None = None, endpoint: str | None = None,
                 wrap: tuple[str, ...] = (), log_path: str | Path | None = None):
        self.port = port or free_port()
        self.endpoint = endpoint or f"tcp/127.0.0.1:{self.port}"
        self.args = [*wrap, sys.executable, "-m", "dynamem.cli", "router", "--listen", self.endpoint, *extra]
        self._wrapped = bool(wrap)
        self._log: str | None = str(log_path) if log_path is not None else None
        self.proc: subprocess.Popen[str] | None = None
        self.starts = 0

    def start(self, *, timeout_s: float = 60.0) -> Self:
        if self.proc is not None and self.proc.poll() is None:
            raise RuntimeError("this RouterProcess is running")
        if self._log is None:
            fd, self._log = tempfile.mkstemp(prefix="dynamem-router-", suffix=".log")
            os.close(fd)
            weakref.finalize(self, _unlink, self._log)
        mark = len(self.output())
        with open(self._log, "a") as out:
            self.proc = subprocess.Popen(self.args, stdout=out, stderr=subprocess.STDOUT, text=True)
        self.starts += 1
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"router exited early ({self.proc.returncode}):\n{self.output()[mark:]}")
            if "zenoh router on" in self.output()[mark:]:
                if self._wrapped:
                    return self
                try:  # the line is printed once the session is open; a client session proves it listens
                    open_session(ZenohOptions(mode="client", connect=(self.endpoint,))).close()  # type: ignore[no-untyped-call]
                    return self
                except TransportError:
                    pass
            time.sleep(0.05)
        raise TimeoutError(f"router on {self.endpoint} not ready within {timeout_s:g} s:\n{self.output()[mark:]}")

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """SIGTERM (the router closes its session), SIGKILL past ``timeout_s``; the exit code."""
        return _signal_then_kill(self.proc, signal.SIGTERM, timeout_s)

    def kill(self) -> None:
        """SIGKILL: the router vanishes (every link through it drops at once)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def restart(self, *, timeout_s: float = 60.0) -> Self:
        """Start it again on the same endpoint (after :meth:`kill` or :meth:`stop`)."""
        self.kill()
        return self.start(timeout_s=timeout_s)

    def output(self) -> str:
        """Everything the router printed so far."""
        return _read_log(self._log)

    def __enter__(self) -> Self:
        return self if self.running() else self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
