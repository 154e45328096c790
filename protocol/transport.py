"""Zenoh session set-up shared by the server, the clients and the router, and the one place where Zenoh's
failures become dynamem exceptions.

Defaults are the safe ones (docs/design.md, security defaults): explicit endpoints, multicast
scouting off (nothing is announced on the LAN), the server listening on loopback only, requesters in client
mode (peer-mode requesters mesh with each other through gossip, which is pointless traffic for a thin client).
A Zenoh JSON5 config file, if given, is loaded first (TLS certificates, user/password, ...); the explicit
options are written on top of it, so ``--listen`` and ``--connect`` always mean what they say.

How Zenoh 1.10 (Python) reports each failure of ``session.get`` on one server's key, measured on 127.0.0.1
(tests/server/test_zenoh_errors.py replays every row against real sessions) and what it becomes here:

==============================================  ======================================  ===================
situation                                       what ``get`` yields                     exception
==============================================  ======================================  ===================
no queryable on the key                         no reply, at once                       * (token decides)
queryable drops the query without replying      no reply, at once                       RequestTimeout *
queryable holds the query past the timeout      ``reply_err(b"Timeout")`` **            RequestTimeout *
shutdown: queryable undeclared, query dropped   no reply, when the query is dropped     ServerGone *
queryable undeclared, its query object held     ``reply_err(b"Timeout")`` ** at timeout ServerGone *
server session closed / killed mid-request      no reply, when the link drops           ServerGone *
our own session closed (before or during)       ``ZError('session closed')`` or nothing TransportClosed
an error reply that is not a dynamem message    ``reply_err(<bytes>)``                  BadReply
a dynamem error reply ``{v, code, message}``    ``reply_err(<msgpack>)``                its RemoteError class
open: nothing listens / port taken / bad host   ``zenoh.open`` raises ``ZError``        TransportUnavailable
==============================================  ======================================  ===================

``**``: encoded ``zenoh/string`` (the requester's own timer) or ``zenoh/bytes`` (the replier's), sometimes
both; these exact 7 bytes cannot be a dynamem error reply (always a msgpack map).
``*``: "no reply" never means anything by itself (and how fast it came says nothing either): the caller's
liveliness check decides. The server's liveliness token gone: ``ServerGone``; still there: ``RequestTimeout``.
(A killed server's link drop ends the query a moment before its token is withdrawn, so ``ZenohTransport``
watches the token for a short grace period before it answers "still there".)
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from .codec import DEFAULT_LIMITS, Limits, unpackb
from .errors import (
    BadReply,
    DynamemError,
    RemoteError,
    RequestTimeout,
    ServerGone,
    TransportClosed,
    TransportError,
    TransportUnavailable,
)
from .messages import ErrorReply

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "DEFAULT_ENDPOINT",
    "NoReply",
    "Reply",
    "ZenohOptions",
    "map_zenoh_errors",
    "open_session",
    "raise_error_reply",
    "zenoh_reply_payload",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """How to open a Zenoh session.

    - ``mode``: ``peer`` (server default), ``client`` (requester default) or ``router``.
    - ``listen``: endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)``.
    - ``connect``: endpoints to connect to (a router, or a peer server).
    - ``config_file``: a Zenoh JSON5 config (TLS, authentication); loaded first.
    - ``multicast_scouting``: off by default; turn on only on a trusted LAN.
    - ``shared_memory``: Zenoh's same-host shared-memory transport. ``None`` (default): on in client mode,
      off in peer and router mode, so a server decides (a link uses shared memory only when both ends enable
      it) and ``dynamem serve --zenoh-shm`` alone turns it on. On, a same-host message over 3 KB travels
      through a shared segment instead of the socket (faster for large observations), but a long-lived
      server keeps every connecting process's 16 MiB segment mapped and locked until it exits
      (docs/operations.md has the measured trade-off).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False
    shared_memory: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ValueError(f"zenoh mode must be one of {_MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"zenoh config file {self.config_file!r} does not exist")

    def to_config(self) -> zenoh.Config:
        import zenoh

        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        # Zenoh 1.10 enables shared memory by default: a same-host peer puts every message over 3 KB into its
        # own 16 MiB pool, and the receiving process attaches that segment and keeps it mlocked until it exits,
        # with no setting that detaches it (eclipse-zenoh/zenoh#1700, #2787). For a server that sees a new
        # client process per shard, retry or worker, that is ~17 MB of locked RSS per client process ever seen.
        # So a server (peer/router) leaves it off unless asked; a client keeps it on, which costs it at most one
        # segment per SHM-enabled server it talks to. Always written: the option, not a config file, decides.
        shm = self.mode == "client" if self.shared_memory is None else bool(self.shared_memory)
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
        for key, value in self.extra.items():
            conf.insert_json5(key, json.dumps(value))
        return conf


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a Zenoh session; a failure is :class:`TransportUnavailable` naming the endpoint and the reason."""
    import zenoh

    where = ", ".join(opts.listen or opts.connect) or "default endpoints"
    what = f"could not open a Zenoh {opts.mode} session on {where}"
    with map_zenoh_errors(what, failure=TransportUnavailable):
        return zenoh.open(opts.to_config())
    raise AssertionError("unreachable")  # map_zenoh_errors re-raises every failure


class Reply(Protocol):
    """How a server handler answers one request, exactly once: ``ok`` with the reply message's bytes, or
    ``err`` with an encoded :class:`~dynamem.protocol.ErrorReply`. The Zenoh layer maps these onto ``query.reply`` /
    ``query.reply_err``; the in-process transport onto a waiting caller."""

    def ok(self, payload: bytes) -> None: ...

    def err(self, payload: bytes) -> None: ...


class NoReply(Exception):
    """Raised inside :func:`map_zenoh_errors` when a query ended without an answer; the context manager turns
    it into ``TransportClosed``, ``ServerGone`` or ``RequestTimeout``. Never escapes it."""


def raise_error_reply(raw: bytes, limits: Limits = DEFAULT_LIMITS) -> None:
    """Raise the typed exception an error reply's bytes carry (:class:`BadReply` if they are not one)."""
    try:
        err = ErrorReply.from_wire(unpackb(raw, limits))
    except RemoteError:
        raise BadReply(f"undecodable error reply ({len(raw)} bytes): {raw[:120]!r}") from None
    raise err.to_exception()


def zenoh_reply_payload(replies: Iterable[Any], limits: Limits = DEFAULT_LIMITS) -> bytes:
    """The ok payload of the first reply a Zenoh ``get`` yielded. An error reply raises its typed exception;
    Zenoh's own timeout reply, or no reply at all, raises :class:`NoReply` (for :func:`map_zenoh_errors`)."""
    import zenoh

    for reply in replies:
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
        raw = bytes(reply.err.payload.to_bytes())
        zenoh_own = (zenoh.Encoding.ZENOH_STRING, zenoh.Encoding.ZENOH_BYTES)
        if raw == b"Timeout" and reply.err.encoding in zenoh_own:
            raise NoReply("zenoh: the query timed out")
        raise_error_reply(raw, limits)
    raise NoReply("zenoh: the query ended without a reply")


@contextmanager
def map_zenoh_errors(what: str, *, closed: Callable[[], bool] | None = None,
                     gone: Callable[[], bool] | None = None,
                     failure: type[TransportError] = TransportError) -> Iterator[None]:
    """The one place where Zenoh's failures become dynamem exceptions (the table in this module's docstring).

    ``what`` starts every message (say what was being done and with whom). ``closed()`` tells whether our own
    session is closed, ``gone()`` whether the peer's liveliness token is gone; both are asked only after a
    failure. ``failure`` is the class for any other ``ZError`` (``TransportUnavailable`` when opening).
    Dynamem's own exceptions pass through unchanged.
    """
    import zenoh

    try:
        yield
    except DynamemError:
        raise
    except NoReply as exc:
        if closed is not None and closed():
            raise TransportClosed(f"{what}: the Zenoh session was closed during the request") from None
        if gone is not None and gone():
            raise ServerGone(f"{what}: no reply and the server's liveliness token is gone; the next begin "
                             "re-discovers a live server") from None
        raise RequestTimeout(f"{what}: no reply ({exc}) while the server is still live") from None
    except zenoh.ZError as exc:
        reason = _zenoh_reason(exc)
        if closed is not None and closed():
            raise TransportClosed(f"{what}: the Zenoh session is closed ({reason})") from None
        raise failure(f"{what}: {reason}") from None


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's message without the Rust source locations it appends (`` at /root/.cargo/...rs:447.``)."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip().rstrip("!").strip() or type(exc).__name__
