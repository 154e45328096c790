"""Embedded policy servers: ``python -m dynamem.cli serve ...`` subprocesses that live as long as one run.

``dynamem eval --serve BACKBONE`` and ``dynamem replay --serve BACKBONE`` start them the way a user starts a
server (peer-mode Zenoh on a free loopback port) and stop them when the run ends; the kernel also stops them
if the parent dies (see :func:`~dynamem.sim_eval.supervise.die_with_parent`).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from .plan import ServeSpec
from .supervise import die_with_parent

__all__ = ["EmbeddedServer", "free_port"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EmbeddedServer:
    """``python -m dynamem.cli serve ...`` in a subprocess on a free loopback port (peer-mode Zenoh)."""

    def __init__(self, spec: ServeSpec, namespace: str, log_path: Path, port: int | None = None):
        self.spec = spec
        self.namespace = namespace
        self.endpoint = f"tcp/127.0.0.1:{port or free_port()}"
        self.log_path = log_path
        args = [sys.executable, "-m", "dynamem.cli", "serve", spec.backbone, "--listen", self.endpoint,
                "--namespace", namespace, "--name", spec.policy]
        for k, v in spec.args.items():
            args += ["--arg", f"{k}={v}"]
        args += list(spec.flags)
        self.argv = args
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "ab")  # noqa: SIM115 - lives as long as the server
        env = {**os.environ, "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     preexec_fn=die_with_parent)  # noqa: PLW1509 - only prctl, async-signal-safe

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        from dynamem.client import discover_servers
        from dynamem.protocol.transport import ZenohOptions, open_session

        deadline = time.monotonic() + timeout_s
        z = None
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise SystemExit(f"embedded server {self.spec.policy!r} exited with {self.proc.returncode}; "
                                     f"its log: {self.log_path}\n{self._tail()}")
                try:
                    if z is None:
                        z = open_session(ZenohOptions(mode="client", connect=(self.endpoint,)))
                    if discover_servers(z, self.namespace, self.spec.policy, timeout_s=0.5):
                        return
                except RuntimeError:
                    pass
                time.sleep(0.2)
            raise SystemExit(f"embedded server {self.spec.policy!r} not discoverable within {timeout_s:g} s; "
                             f"log: {self.log_path}")
        finally:
            if z is not None:
                z.close()

    def _tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_bytes()[-n:].decode("utf-8", "replace")
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
