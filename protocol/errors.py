"""One exception tree for the wire, shared by server and client.

::

    DynamemError
    ├── RemoteError                  an error reply: it crossed the wire as {code, message}
    │   ├── BadRequest               bad_request       the request is malformed or does not match the spec
    │   │   └── SpecMismatch         (client side)     the server's spec does not fit what the client expects
    │   ├── UnknownEpisode           unknown_episode   act/end for an episode that never began, ended or was evicted
    │   │   └── EpisodeLost          (client side)     the server that held the episode went away mid-episode
    │   ├── VersionMismatch          version_mismatch  client and server speak different protocol versions
    │   ├── TooLarge                 too_large         payload bytes, array elements or nesting over the limits
    │   ├── Overloaded               overloaded        queue full or server shutting down: retry later
    │   └── InternalError            internal          the backbone raised; the server logged the traceback
    └── TransportError               nothing came back, or nothing to talk to (never crosses the wire)
        ├── NoServerFound            discovery found no live server of that policy within the timeout
        ├── RequestTimeout           a request got no reply within its timeout while the server is still live
        ├── ServerGone               the request got no reply and the server's liveliness token is gone
        ├── TransportClosed          the Zenoh session (or in-process transport) was closed under the call
        ├── TransportUnavailable     a Zenoh session could not be opened (endpoint refused, port taken, ...)
        └── BadReply                 a reply came back that is not a dynamem message (a foreign queryable)

Every ``RemoteError`` carries a stable ``code`` string; :func:`error_from_code` maps a code that arrived in an
error reply back to its class, so ``except UnknownEpisode`` works on the client exactly as on the server.
Messages say what to fix. Tracebacks are logged on the server and never put on the wire.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "ERROR_CODES",
    "BadReply",
    "BadRequest",
    "DynamemError",
    "EpisodeLost",
    "InternalError",
    "NoServerFound",
    "Overloaded",
    "RemoteError",
    "RequestTimeout",
    "ServerGone",
    "SpecMismatch",
    "TooLarge",
    "TransportClosed",
    "TransportError",
    "TransportUnavailable",
    "UnknownEpisode",
    "VersionMismatch",
    "error_from_code",
]


class DynamemError(Exception):
    """Root of every error dynamem raises on purpose."""


class RemoteError(DynamemError):
    """An error that travels as an error reply ``{v, code, message}``."""

    code: str = "internal"

    def __init__(self, message: str, *, details: dict[str, Any] | None = None):
        super().__init__(message)
        self.message = message
        self.details = dict(details or {})


class BadRequest(RemoteError):
    code = "bad_request"


class SpecMismatch(BadRequest):
    """Client side: the server's observation/action spec does not fit what the caller declared."""


class UnknownEpisode(RemoteError):
    code = "unknown_episode"


class EpisodeLost(UnknownEpisode):
    """Client side: the server holding this episode died or restarted; its memory is gone. Begin a new episode."""


class VersionMismatch(RemoteError):
    code = "version_mismatch"


class TooLarge(RemoteError):
    code = "too_large"


class Overloaded(RemoteError):
    code = "overloaded"


class InternalError(RemoteError):
    code = "internal"


class TransportError(DynamemError):
    """Nothing came back, or there is nothing to talk to. Raised on the client only."""


class NoServerFound(TransportError):
    pass


class RequestTimeout(TransportError):
    pass


class ServerGone(TransportError):
    pass


class TransportClosed(TransportError):
    """The session this call needs was closed (by ``close()`` or from another thread). Open a new client."""


class TransportUnavailable(TransportError, RuntimeError):
    """A Zenoh session could not be opened; the message names the endpoint and Zenoh's reason.

    Also a ``RuntimeError``: callers written against earlier releases catch that."""


class BadReply(TransportError):
    """Something answered on a dynamem key with bytes that are not a dynamem reply (wrong program on the key,
    or a corrupted payload). The message shows the first bytes."""


ERROR_CODES: dict[str, type[RemoteError]] = {
    cls.code: cls for cls in (BadRequest, UnknownEpisode, VersionMismatch, TooLarge, Overloaded, InternalError)
}


def error_from_code(code: str, message: str, details: dict[str, Any] | None = None) -> RemoteError:
    """The exception instance for an error reply; unknown codes become ``InternalError`` naming the code."""
    cls = ERROR_CODES.get(code)
    if cls is None:
        return InternalError(f"server replied with unknown error code {code!r}: {message}", details=details)
    return cls(message, details=details)
