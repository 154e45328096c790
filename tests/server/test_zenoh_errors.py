"""Every Zenoh failure we know, on real Zenoh sessions over 127.0.0.1, and the exception it maps to.

Each row arranges the "server" side with plain Zenoh (queryables and a liveliness token on a peer session that
listens on a free port), then sends one request through :class:`ZenohTransport` from a client session
connected to it. Mid-request failures are triggered when the query has reached the server (an event), not
after a sleep. The table is the one in dynamem/protocol/transport.py's docstring.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import zenoh
from dynamem.client import ZenohTransport
from dynamem.client.launch import free_port
from dynamem.protocol import (
    BadReply,
    DynamemError,
    ErrorReply,
    RequestTimeout,
    ServerGone,
    ServerKeys,
    TransportClosed,
    TransportUnavailable,
    UnknownEpisode,
)
from dynamem.protocol.transport import ZenohOptions, open_session

KEYS = ServerKeys("zerr", "pol", "srv")
KEY = KEYS.endpoint("act")
TIMEOUT = 0.5  # the request's own timeout; rows that need Zenoh's timeout wait this long, no row is timed


@dataclass
class Pair:
    server: zenoh.Session
    client: zenoh.Session
    transport: ZenohTransport
    arrived: threading.Event
    held: list

    def token(self):
        return self.server.liveliness().declare_token(KEYS.token)

    def queryable(self, on_query: Callable):
        def cb(q):
            on_query(q)
            self.arrived.set()
        return self.server.declare_queryable(KEY, cb)

    def hold(self, q):
        self.held.append(q)  # never answered: Zenoh ends the query at its timeout

    def when_arrived(self, action: Callable[[], None]) -> threading.Thread:
        def run():
            if self.arrived.wait(10):
                action()
        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t


@pytest.fixture
def pair():
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = open_session(ZenohOptions(mode="peer", listen=(ep,)))
    client = open_session(ZenohOptions(mode="client", connect=(ep,)))
    t = ZenohTransport(client, gone_grace_s=0.5)
    p = Pair(server, client, t, threading.Event(), [])
    yield p
    t.close()
    for s in (client, server):
        if not s.is_closed():
            s.close()


def _no_queryable_gone(p):
    pass


def _no_queryable_live(p):
    p.keep = [p.token()]


def _dropped_live(p):
    p.keep = [p.token(), p.queryable(lambda q: q.drop())]


def _held_live(p):
    p.keep = [p.token(), p.queryable(p.hold)]


def _held_gone(p):
    p.keep = [p.queryable(p.hold)]


def _undeclared_mid_request(p):
    tok, q = p.token(), p.queryable(p.hold)
    p.when_arrived(lambda: (tok.undeclare(), q.undeclare()))


def _channel_queryable_undeclared_mid_request(p):
    """The daemon's shape: a FIFO-channel queryable; its receiver takes the query, the server shuts down
    (token, then queryable undeclared) and the query is dropped unanswered."""
    tok = p.token()
    q = p.server.declare_queryable(KEY, zenoh.handlers.FifoChannel(4), complete=True)

    def receiver():
        query = q.handler.recv()
        tok.undeclare()
        q.undeclare()
        query.drop()

    threading.Thread(target=receiver, daemon=True).start()


def _server_session_closed_mid_request(p):
    p.keep = [p.token(), p.queryable(p.hold)]
    p.when_arrived(p.server.close)


def _own_session_closed_before(p):
    p.keep = [p.token(), p.queryable(lambda q: q.reply(KEY, b"ok"))]
    p.client.close()


def _own_session_closed_mid_request(p):
    p.keep = [p.token(), p.queryable(p.hold)]
    p.when_arrived(p.client.close)


def _transport_closed(p):
    p.keep = [p.token(), p.queryable(lambda q: q.reply(KEY, b"ok"))]
    p.transport.close()


def _foreign_error_reply(p):
    p.keep = [p.token(), p.queryable(lambda q: q.reply_err(b"\xc1\xffnot msgpack"))]


def _foreign_text_error_reply(p):
    p.keep = [p.token(), p.queryable(lambda q: q.reply_err("Timeout?", encoding=zenoh.Encoding.TEXT_PLAIN))]


def _dynamem_error_reply(p):
    err = ErrorReply("unknown_episode", "episode 'e' was never begun").encode()
    p.keep = [p.token(), p.queryable(lambda q: q.reply_err(err))]


ROWS = {
    "no queryable, token gone": (_no_queryable_gone, ServerGone),
    "no queryable, token live": (_no_queryable_live, RequestTimeout),
    "query dropped without reply": (_dropped_live, RequestTimeout),
    "held past the timeout, token live": (_held_live, RequestTimeout),
    "held past the timeout, token gone": (_held_gone, ServerGone),
    "queryable and token undeclared mid-request": (_undeclared_mid_request, ServerGone),
    "channel queryable undeclared mid-request": (_channel_queryable_undeclared_mid_request, ServerGone),
    "server session closed mid-request": (_server_session_closed_mid_request, ServerGone),
    "own session closed before the request": (_own_session_closed_before, TransportClosed),
    "own session closed mid-request": (_own_session_closed_mid_request, TransportClosed),
    "transport closed": (_transport_closed, TransportClosed),
    "error reply that is not msgpack": (_foreign_error_reply, BadReply),
    "text error reply from another program": (_foreign_text_error_reply, BadReply),
    "dynamem error reply": (_dynamem_error_reply, UnknownEpisode),
}


@pytest.mark.parametrize("row", list(ROWS))
def test_zenoh_failure_maps_to_its_exception(pair, row):
    arrange, expected = ROWS[row]
    arrange(pair)
    with pytest.raises(DynamemError) as info:
        pair.transport.request(KEYS, "act", b"payload", TIMEOUT)
    assert type(info.value) is expected, (row, repr(info.value))
    assert "act request to server 'srv'" in str(info.value) or expected in (UnknownEpisode, BadReply)


def test_ok_reply_is_returned_and_the_rows_share_this_path(pair):
    pair.keep = [pair.token(), pair.queryable(lambda q: q.reply(KEY, b"answer"))]
    assert pair.transport.request(KEYS, "act", b"payload", TIMEOUT) == b"answer"


def _until(cond: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    """Wait for an observable condition, polling, with a deadline."""
    tick = threading.Event()
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"{what} within {timeout_s} s"
        tick.wait(0.02)


def test_liveliness_watch_sees_the_token_leave(pair):
    pair.transport.watch(KEYS.ns, KEYS.policy)
    tok = pair.token()
    _until(lambda: pair.transport.discover(KEYS.ns, KEYS.policy, TIMEOUT) == [KEYS], "token discoverable")
    assert pair.transport.alive(KEYS)
    tok.undeclare()
    _until(lambda: not pair.transport.alive(KEYS), "alive() sees the token leave")
    assert pair.transport.discover(KEYS.ns, KEYS.policy, TIMEOUT) == []


@pytest.mark.parametrize("what", ["nothing listens", "port taken", "unresolvable host"])
def test_open_failures_are_transport_unavailable(what):
    if what == "nothing listens":
        opts = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",))
    elif what == "port taken":
        ep = f"tcp/127.0.0.1:{free_port()}"
        holder = open_session(ZenohOptions(mode="peer", listen=(ep,)))
        opts = ZenohOptions(mode="peer", listen=(ep,))
    else:
        opts = ZenohOptions(mode="client", connect=("tcp/no-such-host.invalid:7447",))
    try:
        with pytest.raises(TransportUnavailable) as info:
            ZenohTransport.open(opts)
        assert opts.mode in str(info.value) and (opts.listen or opts.connect)[0] in str(info.value)
        assert isinstance(info.value, RuntimeError)  # what callers of earlier releases catch
    finally:
        if what == "port taken":
            holder.close()
