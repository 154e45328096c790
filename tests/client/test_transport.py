"""The client's transport choices against a real server process: a shared Zenoh session (``session=``), a
transport given by the caller (``transport=``), discovery through either; and the launcher's own contract."""

from __future__ import annotations

import numpy as np
import pytest
from dynamem.client import PolicyClient, ZenohTransport, discover_servers
from dynamem.client.launch import ServerProcess
from dynamem.protocol import TransportClosed
from dynamem.protocol.transport import ZenohOptions, open_session

OBS = {"observation/state": np.zeros(8, np.float32)}


def test_clients_share_a_session_and_leave_it_open(builtin_server):
    z = open_session(ZenohOptions(mode="client", connect=(builtin_server.endpoint,)))
    try:
        found = discover_servers(z, builtin_server.namespace, builtin_server.name, timeout_s=5.0)
        assert [k.server_id for k in found] == [builtin_server.server_id]
        a = PolicyClient(builtin_server.name, namespace=builtin_server.namespace, session=z)
        b = PolicyClient(builtin_server.name, namespace=builtin_server.namespace, session=z)
        for c in (a, b):
            c.begin()
            assert c.act(OBS).actions.shape == (10, 7)
        a.close()
        assert not z.is_closed()  # the caller's session
        assert b.act(OBS).actions.shape == (10, 7)
        b.close()
    finally:
        z.close()


def test_a_given_transport_is_the_callers_to_close(builtin_server):
    t = ZenohTransport.open(ZenohOptions(mode="client", connect=(builtin_server.endpoint,)))
    try:
        assert discover_servers(t, builtin_server.namespace, builtin_server.name, 5.0)[0].server_id == \
            builtin_server.server_id
        with PolicyClient(builtin_server.name, namespace=builtin_server.namespace, transport=t) as c:
            c.begin()
            c.act(OBS)
        with PolicyClient(builtin_server.name, namespace=builtin_server.namespace, transport=t) as c:
            c.begin()  # still open after the first client closed
            c.act(OBS)
            t.close()
            with pytest.raises(TransportClosed):
                c.act(OBS)
    finally:
        t.close()
    with pytest.raises(ValueError, match="not both"):
        PolicyClient("x", session=t.session, transport=t)


def test_launcher_reports_an_early_exit_with_the_servers_output():
    sp = ServerProcess("bulitin")
    with pytest.raises(RuntimeError, match="Did you mean 'builtin'"):
        sp.start(timeout_s=60)
    assert not sp.running()


def test_launcher_stops_with_sigterm_and_the_server_exits_cleanly():
    sp = ServerProcess("builtin").start()
    assert sp.meta is not None and sp.meta.server_id == sp.server_id
    assert sp.stop() == 0
    assert "serving 'builtin'" in sp.output()
