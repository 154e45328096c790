"""Real `dynamem serve` processes on 127.0.0.1 and clients for them (imported by tests and tests/conftest.py).

A module of its own, not conftest.py: several packages' test folders have a conftest.py, and
``from conftest import ...`` resolves to whichever was imported first.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class ServerProc:
    proc: subprocess.Popen
    endpoint: str
    namespace: str
    name: str
    args: list

    def stop(self, sig=None, timeout=15):
        if self.proc.poll() is None:
            if sig is None:
                self.proc.terminate()
            else:
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)

    def kill(self):
        self.proc.kill()
        self.proc.wait(5)

    def output(self) -> str:
        return self.proc.stdout.read() if self.proc.stdout else ""


def start_server(backbone="builtin", *extra, port=None, namespace=None, name=None, wait=True, env=None):
    """`dynamem serve` in a subprocess on a free loopback port; waits until a client can discover it."""
    port = port or free_port()
    ns = namespace or f"t{uuid.uuid4().hex[:8]}"
    name = name or backbone
    endpoint = f"tcp/127.0.0.1:{port}"
    args = [sys.executable, "-m", "dynamem.cli", "serve", backbone, "--listen", endpoint, "--namespace", ns,
            "--name", name, *extra]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, **(env or {})})
    sp = ServerProc(proc, endpoint, ns, name, args)
    if wait:
        wait_discoverable(sp)
    return sp


def wait_discoverable(sp: ServerProc, timeout=30.0):
    from dynamem.client import discover_servers
    from dynamem.protocol.transport import ZenohOptions, open_session

    deadline = time.monotonic() + timeout
    z = None
    try:
        while time.monotonic() < deadline:
            if sp.proc.poll() is not None:
                raise RuntimeError(f"server exited early ({sp.proc.returncode}):\n{sp.output()}")
            try:
                if z is None:
                    z = open_session(ZenohOptions(mode="client", connect=(sp.endpoint,)))
                if discover_servers(z, sp.namespace, sp.name, timeout_s=0.5):
                    return
            except RuntimeError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"server on {sp.endpoint} not discoverable within {timeout} s")
    finally:
        if z is not None:
            z.close()


def make_client(sp: ServerProc, **kw):
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("discover_timeout_s", 10.0)
    return PolicyClient(sp.name, namespace=sp.namespace,
                        zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)), **kw)
