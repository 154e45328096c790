"""Embedded policy servers: ``dynamem serve ...`` subprocesses that live as long as one run.

``dynamem eval --serve BACKBONE`` and ``dynamem replay --serve BACKBONE`` start them the way a user starts a
server (peer-mode Zenoh on a free loopback port, :class:`dynamem.client.launch.ServerProcess`) and stop them when
the run ends; the kernel also stops them if the parent dies (see
:mod:`dynamem.lifetime`). Their output is kept in the run's log folder.
"""

from __future__ import annotations

import os
from pathlib import Path

from dynamem.client.launch import ServerProcess, free_port

from .plan import ServeSpec

__all__ = ["EmbeddedServer", "free_port"]


class EmbeddedServer:
    """One ``[[serve]]`` entry of a run: ``dynamem serve`` in a subprocess on a free loopback port."""

    def __init__(self, spec: ServeSpec, namespace: str, log_path: Path, port: int | None = None):
        self.spec = spec
        self.namespace = namespace
        self.log_path = Path(log_path)
        extra: list[str] = []
        for k, v in spec.args.items():
            extra += ["--arg", f"{k}={v}"]
        extra += list(spec.flags)
        if "--drain-timeout" not in extra:  # it lives as long as the run: when that is gone (the kernel's
            extra += ["--drain-timeout", "0"]  # SIGTERM), no episode is left worth finishing
        self._sp = ServerProcess(spec.backbone, *extra, port=port, namespace=namespace, name=spec.policy,
                                 env={"LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")},
                                 log_path=self.log_path, die_with_parent=True)
        self.endpoint = self._sp.endpoint
        self.argv = self._sp.args
        self._sp.start(wait=False)
        self.proc = self._sp.proc

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Return once the server answers its meta; a server that exits or never gets ready ends the run with
        one message that names its log."""
        try:
            self._sp.wait_ready(timeout_s)
        except RuntimeError:
            raise SystemExit(f"embedded server {self.spec.policy!r} exited with {self.proc.returncode}; "
                             f"its log: {self.log_path}\n{self._tail()}") from None
        except TimeoutError:
            raise SystemExit(f"embedded server {self.spec.policy!r} not ready within {timeout_s:g} s; "
                             f"log: {self.log_path}") from None

    def _tail(self, n: int = 4000) -> str:
        return self._sp.output()[-n:]

    def stop(self) -> None:
        self._sp.stop(timeout_s=20.0)
