"""Deployment shapes: a Zenoh router between clients and servers; user/password auth through --zenoh-config."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from dynamem.client import PolicyClient
from dynamem.client.launch import free_port
from dynamem.protocol import TransportUnavailable
from dynamem.protocol.transport import ZenohOptions

OBS = {"observation/state": np.zeros(8, np.float32)}


def _wait_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> str:
    """The first stdout line of ``proc`` containing ``needle``, read by a thread so a silent or dead process
    fails the test at the deadline instead of blocking it."""
    got: queue.Queue = queue.Queue()

    def pump():
        for line in proc.stdout:
            if needle in line:
                got.put(line)
                return
        got.put(None)

    threading.Thread(target=pump, daemon=True).start()
    try:
        line = got.get(timeout=timeout_s)
    except queue.Empty:
        raise AssertionError(f"no {needle!r} line from {proc.args[3:5]} within {timeout_s} s") from None
    assert line is not None, f"{proc.args[3:5]} ended without printing {needle!r}"
    return line


def test_clients_reach_servers_through_a_router(server_factory):
    rport = free_port()
    router = subprocess.Popen([sys.executable, "-m", "dynamem.cli", "router", "--listen", f"tcp/127.0.0.1:{rport}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_line(router, "zenoh router", timeout_s=30)
        ns = "routed"
        # two servers that know only the router; the client knows only the router
        s1 = server_factory("builtin", "--connect", f"tcp/127.0.0.1:{rport}", namespace=ns)
        s2 = server_factory("builtin", "--connect", f"tcp/127.0.0.1:{rport}", namespace=ns)
        seen = set()
        deadline = time.monotonic() + 30
        for _ in range(200):  # each client picks one server at random; bounded in count and time
            if len(seen) == 2 or time.monotonic() > deadline:
                break
            c = PolicyClient("builtin", namespace=ns, zenoh=ZenohOptions(mode="client",
                             connect=(f"tcp/127.0.0.1:{rport}",)), discover_timeout_s=10)
            try:
                c.begin()
                assert c.act(OBS).actions.shape == (10, 7)
                seen.add(c.server_id)
            finally:
                c.close()
        assert len(seen) == 2, "clients spread over both servers behind the router"
        assert s1.proc.poll() is None and s2.proc.poll() is None
    finally:
        router.terminate()
        router.wait(10)


def test_user_password_auth_via_zenoh_config(server_factory, tmp_path):
    (tmp_path / "creds.txt").write_text("robot:s3cret\nserver:srvpass\n")

    def conf(name, user, pw, dictionary=False):
        usrpwd = {"user": user, "password": pw}
        if dictionary:
            usrpwd["dictionary_file"] = str(tmp_path / "creds.txt")
        path = tmp_path / f"{name}.json5"
        path.write_text(json.dumps({"transport": {"auth": {"usrpwd": usrpwd}}}))
        return str(path)

    good_conf = conf("good", "robot", "s3cret")
    # ready = the token is visible to a client holding good credentials and meta answers it
    sp = server_factory("builtin", "--zenoh-config", conf("srv", "server", "srvpass", True),
                        client_config=good_conf)
    good = PolicyClient(sp.name, namespace=sp.namespace, discover_timeout_s=15, zenoh=ZenohOptions(
        mode="client", connect=(sp.endpoint,), config_file=good_conf))
    try:
        good.begin()
        assert good.act(OBS).actions.shape == (10, 7)
    finally:
        good.close()
    with pytest.raises(TransportUnavailable, match="client session on"):  # the server refuses the handshake
        PolicyClient(sp.name, namespace=sp.namespace, discover_timeout_s=2, zenoh=ZenohOptions(
            mode="client", connect=(sp.endpoint,), config_file=conf("bad", "robot", "wrong")))
