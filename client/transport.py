"""How a client reaches servers: the :class:`Transport` seam, over Zenoh or in-process.

A transport knows four things and nothing about policies::

    request(keys, endpoint, payload, timeout_s) -> reply bytes   (raises the tree of protocol/errors.py)
    discover(namespace, policy, timeout_s)      -> [ServerKeys]     servers taking new episodes (their token)
    watch(namespace, policy); alive(keys)       -> bool             serving or not (its live token), polled
    close()

:class:`ZenohTransport` is what :class:`~dynamem.client.PolicyClient` uses by default (one Zenoh session, its
failures mapped by :func:`~dynamem.protocol.transport.map_zenoh_errors`). :class:`InProcessTransport` calls a
started ``PolicyServer``'s request handler directly (``PolicyServer(policy, config).start(zenoh=False)``): the
same decoding, sessions, queue, batching workers and error replies, no network, so server logic can be tested
and embedded without Zenoh.

The module lives in ``client/`` (not ``protocol/``) because it is the requester's side; the server never
imports it, and it never imports the server (the in-process transport is typed against
:class:`InProcessServer`).
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import TYPE_CHECKING, Any, Protocol

from dynamem.protocol import (
    DEFAULT_LIMITS,
    Limits,
    RequestTimeout,
    ServerGone,
    ServerKeys,
    TransportClosed,
    policy_selector,
)
from dynamem.protocol.transport import (
    Reply,
    ZenohOptions,
    map_zenoh_errors,
    open_session,
    raise_error_reply,
    zenoh_reply_payload,
)

if TYPE_CHECKING:
    import zenoh

__all__ = ["InProcessServer", "InProcessTransport", "Transport", "ZenohTransport"]


class Transport(Protocol):
    """The requester's view of the network. Every method may raise ``TransportError`` subclasses; ``request``
    also raises the ``RemoteError`` an error reply carries."""

    def request(self, keys: ServerKeys, endpoint: str, payload: bytes, timeout_s: float) -> bytes:
        """Send ``payload`` to ``endpoint`` of server ``keys``; the ok reply's bytes."""
        ...

    def discover(self, namespace: str, policy: str | None, timeout_s: float) -> list[ServerKeys]:
        """Servers of ``policy`` (all policies if None) in ``namespace`` that take new episodes (a draining
        server is left out), sorted by token."""
        ...

    def watch(self, namespace: str, policy: str | None) -> None:
        """Start following the liveliness of those servers (so :meth:`alive` sees them leave)."""
        ...

    def alive(self, keys: ServerKeys) -> bool:
        """False once the server is known to be gone (its live token withdrawn: shut down or dead); a
        draining server is still alive for its live episodes."""
        ...

    def close(self) -> None:
        ...


class ZenohTransport:
    """A :class:`Transport` over one Zenoh session.

    ``ZenohTransport(session)`` wraps a session the caller owns (``close()`` leaves it open);
    :meth:`open` opens one from :class:`~dynamem.protocol.transport.ZenohOptions` and closes it on
    ``close()``. Liveliness is followed through FIFO-channel subscribers polled on demand: a callback
    subscriber would run a non-daemon Python thread that keeps the interpreter alive until undeclared.
    ``gone_grace_s``: after a request got no reply, how long to watch for the server's token to leave before
    calling it a ``RequestTimeout`` rather than ``ServerGone`` (only on that failure path).

    A server has two tokens (``ServerKeys.token``: takes new episodes, what :meth:`discover` lists;
    ``ServerKeys.live_token``: serving, withdrawn only at shutdown or death): :meth:`alive` and the
    gone check follow the live token, so a draining replica's live episodes go on normally.
    """

    def __init__(self, session: zenoh.Session, *, limits: Limits = DEFAULT_LIMITS, own_session: bool = False,
                 gone_grace_s: float = 1.0):
        import zenoh

        self.gone_grace_s = gone_grace_s
        self.session = session
        self.limits = limits
        self._own = own_session
        self._put = zenoh.SampleKind.PUT
        self._subs: dict[str, Any] = {}
        self._alive: dict[str, bool] = {}
        self._watched: set[str] = set()  # tokens whose state came from a watch subscriber (kept current)
        self._closed = False

    @classmethod
    def open(cls, options: ZenohOptions, *, limits: Limits = DEFAULT_LIMITS) -> ZenohTransport:
        """Open a session owned by the transport (``TransportUnavailable`` naming the endpoint if refused)."""
        return cls(open_session(options), limits=limits, own_session=True)

    def _is_closed(self) -> bool:
        return self._closed or bool(self.session.is_closed())

    def request(self, keys: ServerKeys, endpoint: str, payload: bytes, timeout_s: float) -> bytes:
        what = f"{endpoint} request to server {keys.server_id!r}"
        with map_zenoh_errors(what, closed=self._is_closed, gone=lambda: self._gone(keys)):
            if self._closed:
                raise TransportClosed(f"{what}: this transport is closed")
            replies = self.session.get(keys.endpoint(endpoint), payload=payload, timeout=timeout_s)
            return zenoh_reply_payload(replies, self.limits)
        raise AssertionError("unreachable")  # map_zenoh_errors re-raises every failure

    def discover(self, namespace: str, policy: str | None, timeout_s: float) -> list[ServerKeys]:
        found: set[ServerKeys] = set()
        self._poll()
        with map_zenoh_errors(f"discovering servers in namespace {namespace!r}", closed=self._is_closed):
            if self._closed:
                raise TransportClosed("this transport is closed")
            for r in self.session.liveliness().get(policy_selector(namespace, policy), timeout=timeout_s):
                if r.ok is not None:
                    try:
                        found.add(ServerKeys.from_token(str(r.ok.key_expr)))
                    except ValueError:
                        continue
        self._poll()
        for k in found:
            # A token the watch has reported on is the watch's to say: a drain's DELETE can reach this session
            # straight from the server (peer link) while the router still lists the token, and a get answered
            # by the router then would mark the withdrawn server live again, for good (no later sample comes).
            if k.token in self._watched:
                continue
            self._alive[k.token] = True
        found = {k for k in found if self._alive.get(k.token, True)}
        # Zenoh 1.10: a liveliness get on a session that also holds a matching liveliness subscriber sometimes
        # yields no token at all (measured through a router: every other call right after an episode ended),
        # so the watch's current tokens count too (kept current by its PUT/DELETE samples).
        for token in self._watched:
            if self._alive.get(token):
                try:
                    k = ServerKeys.from_token(token)
                except ValueError:
                    continue  # a live token, not a discovery token
                if k.ns == namespace and policy in (None, k.policy):
                    found.add(k)
        return sorted(found, key=lambda k: k.token)

    def watch(self, namespace: str, policy: str | None) -> None:
        import zenoh

        base = policy_selector(namespace, policy)
        for sel in (base, f"{base}/live"):  # the discovery tokens and the live tokens
            if sel in self._subs:
                continue
            with map_zenoh_errors(f"watching liveliness of {sel}", closed=self._is_closed):
                self._subs[sel] = self.session.liveliness().declare_subscriber(
                    sel, zenoh.handlers.FifoChannel(1024), history=True)

    def _poll(self) -> set[str]:
        """Apply the watch subscribers' samples; the tokens they changed."""
        changed: set[str] = set()
        for sub in list(self._subs.values()):
            while (sample := sub.try_recv()) is not None:
                key = str(sample.key_expr)
                self._alive[key] = sample.kind == self._put
                changed.add(key)
        self._watched |= changed
        return changed

    def _known(self, keys: ServerKeys) -> bool | None:
        """What the watch says of the server: its live token's state, else (never seen) its discovery token's."""
        live = self._alive.get(keys.live_token)
        return live if live is not None else self._alive.get(keys.token)

    def alive(self, keys: ServerKeys) -> bool:
        if self._closed:
            return False
        self._poll()
        return self._known(keys) is not False

    def _gone(self, keys: ServerKeys) -> bool:
        """After a request got no reply: is the server's token gone? A crashed server's link drop ends the query
        and withdraws its token as two separate events, so the token is watched for up to ``gone_grace_s``
        (the watch channel and a liveliness query of the network) before the answer is "still live"."""
        deadline = time.monotonic() + self.gone_grace_s
        tick = threading.Event()
        while True:
            self._poll()
            if self._known(keys) is False:
                return True
            if not {keys.token, keys.live_token} & self._watched:  # not watched: ask the network (either token: a draining server lists its live one)
                # (a watched server is not asked: Zenoh 1.10's liveliness get sometimes yields nothing on a
                # session holding a matching liveliness subscriber, which would make a hung server "gone")
                try:
                    listed = any(r.ok is not None for r in self.session.liveliness().get(f"{keys.token}/**",
                                                                                          timeout=1.0))
                except Exception:  # noqa: BLE001 - cannot tell: not known to be gone
                    return False
                if not listed:
                    self._alive[keys.token] = self._alive[keys.live_token] = False
                    return True
            if time.monotonic() >= deadline:
                return False
            tick.wait(0.05)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sub in self._subs.values():
            with contextlib.suppress(Exception):  # the session may be closed already
                sub.undeclare()
        self._subs.clear()
        if self._own:
            self.session.close()  # type: ignore[no-untyped-call]  # zenoh's stub leaves close() unannotated


class InProcessServer(Protocol):
    """What :class:`InProcessTransport` needs of a server (``dynamem.server.PolicyServer`` has it)."""

    @property
    def keys(self) -> ServerKeys: ...

    @property
    def accepting(self) -> bool: ...

    @property
    def advertised(self) -> bool: ...

    def handle(self, endpoint: str, payload: bytes, reply: Reply, t_recv: float | None = None) -> None: ...


class _Waiter:
    """A :class:`Reply` the caller blocks on."""

    __slots__ = ("_event", "failed", "payload")

    def __init__(self) -> None:
        self._event = threading.Event()
        self.payload = b""
        self.failed = False

    def ok(self, payload: bytes) -> None:
        self.payload = payload
        self._event.set()

    def err(self, payload: bytes) -> None:
        self.payload, self.failed = payload, True
        self._event.set()

    def wait(self, timeout_s: float) -> bool:
        return self._event.wait(timeout_s)


class InProcessTransport:
    """A :class:`Transport` that hands each request to a started server's ``handle`` in this process.

    The server runs its real receivers' logic, queue and workers (``start(zenoh=False)``). ``act`` replies
    come from a worker and ``timeout_s`` bounds the wait for them; meta, health and reset are answered on the
    calling thread (as a Zenoh receiver thread would answer them), so their ``timeout_s`` is not a bound:
    ending an episode waits for that episode's act in flight. A server that has begun shutting down is gone:
    ``discover`` no longer lists it and a request to it raises ``ServerGone``, as its withdrawn token would over Zenoh.
    """

    def __init__(self, *servers: InProcessServer, limits: Limits = DEFAULT_LIMITS):
        self._servers = list(servers)
        self.limits = limits
        self._closed = False

    def add(self, server: InProcessServer) -> None:
        """Make another server discoverable (e.g. a replacement after a shutdown)."""
        self._servers.append(server)

    def _find(self, keys: ServerKeys) -> InProcessServer | None:
        for s in self._servers:
            if s.keys == keys and s.accepting:
                return s
        return None

    def request(self, keys: ServerKeys, endpoint: str, payload: bytes, timeout_s: float) -> bytes:
        what = f"{endpoint} request to server {keys.server_id!r}"
        if self._closed:
            raise TransportClosed(f"{what}: this transport is closed")
        server = self._find(keys)
        if server is None:
            raise ServerGone(f"{what}: the server has shut down; the next begin re-discovers a live server")
        waiter = _Waiter()
        server.handle(endpoint, bytes(payload), waiter)
        if not waiter.wait(timeout_s):
            if self._find(keys) is None:
                raise ServerGone(f"{what}: no reply and the server has shut down")
            raise RequestTimeout(f"{what}: no reply within {timeout_s:g} s while the server is still live")
        if waiter.failed:
            raise_error_reply(waiter.payload, self.limits)
        return waiter.payload

    def discover(self, namespace: str, policy: str | None, timeout_s: float) -> list[ServerKeys]:
        if self._closed:
            raise TransportClosed("discovery: this transport is closed")
        found = {s.keys for s in self._servers if s.advertised and s.keys.ns == namespace
                 and policy in (None, s.keys.policy)}
        return sorted(found, key=lambda k: k.token)

    def watch(self, namespace: str, policy: str | None) -> None:
        return None

    def alive(self, keys: ServerKeys) -> bool:
        return not self._closed and self._find(keys) is not None

    def close(self) -> None:
        self._closed = True
