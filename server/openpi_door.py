"""The openpi front door: a dynamem server that an unmodified openpi client can talk to.

``dynamem serve <backbone> --openpi-port 8000`` runs, next to the Zenoh queryables, a websocket server that
speaks the protocol of openpi's ``WebsocketPolicyServer`` / ``openpi_client.WebsocketClientPolicy``:

- on connect the server sends one binary frame: the server's meta (``Meta.to_wire()``, a msgpack map; openpi
  clients keep it as ``get_server_metadata()``);
- each binary frame from the client is one observation, an openpi ``msgpack_numpy`` map (our codec reads that
  layout, under the server's size limits); the answer is a binary frame ``{"actions": (H, D) float32,
  "server_timing": {"infer_ms", "queue_ms", "memory_ms", "total_ms", "prev_total_ms"}, "dynamem":
  {"episode_id", "step", "batch_size", "memory"}}``;
- an error is one text frame ``"dynamem <code>: <message>"`` (no traceback; openpi's client raises it as a
  ``RuntimeError``) and the connection stays open, so the client may send the next observation;
- ``GET /healthz`` answers ``200 OK``; a frame over the server's ``max_payload_bytes`` closes the connection
  (websocket code 1009, message too big), and past ``max_sessions`` open connections a new one gets HTTP 503.

Episodes: one websocket connection is one episode stream. Its first observation begins an episode (its
``prompt``, if a string, is the episode's task); each observation is the next step (0, 1, 2, ...: one step per
inference request, since an openpi client sends nothing between two of them); a reconnect begins a new episode.
A client that runs several episodes on one connection marks the boundary by sending ``{"__dynamem__":
"reset"}``: the current episode ends (the reply ``{"__dynamem__": "reset", "ended": {...}}`` carries its
summary) and the next observation begins a new one. Closing the connection ends its episode. An episode the
server evicted (idle past its TTL) answers the next observation with ``unknown_episode``; the one after begins a
new episode.

DreamZero-style session ids (RoboArena's ``needs_session_id``): an observation may carry ``session_id`` (a
string or an integer). The first one seen on a connection begins an episode whose id is ``session-<session_id>``
(the reply's ``dynamem.episode_id``); a *different* session id on the same connection ends the current episode
and begins the new one, and an observation without a session id continues the current one. A session id that
another open connection holds is refused (``bad_request``), so two clients never share an episode. DreamZero's
``endpoint`` key is understood too: ``"infer"`` is an observation, ``"reset"`` ends the episode (as the reset
message). The session's episode ends with its connection like any other (its state does not outlive it).

Memory switches: an observation may carry ``"__dynamem_options__": {...}``, the act request's options for that
observation only (``{"zero_memory": True}``: DynaMem answers with zeroed memory, the thesis' zeroed arm); a
connection may set defaults for all its observations with the control message ``{"__dynamem__": "options",
"options": {...}}`` (answered ``{"__dynamem__": "options", "options": <the connection's defaults>}``; an empty
map clears them); an observation's own options override the connection's key by key. The options are removed
from the observation before it reaches the backbone.

Requests go through :meth:`PolicyServer.handle`, exactly as Zenoh requests do: the same sessions, queue,
batching, memory middleware and typed errors. The door binds loopback unless told otherwise; a wildcard host
(``0.0.0.0``, ``::``) is refused without ``--allow-remote`` (openpi's protocol has no authentication).
"""

from __future__ import annotations

import contextlib
import http
import logging
import threading
import time
import uuid
from typing import Any

from dynamem.protocol import (
    ActReply,
    ActRequest,
    ErrorReply,
    RemoteError,
    ResetReply,
    ResetRequest,
    UnknownEpisode,
    packb,
)
from dynamem.protocol.codec import unpackb

__all__ = ["RESET_MESSAGE", "OpenpiDoor", "check_openpi_host"]

log = logging.getLogger("dynamem.server.openpi")

RESET_MESSAGE = {"__dynamem__": "reset"}
"""Sent by a client on an open connection: end this connection's episode; the next observation begins one."""

OPTIONS_KEY = "__dynamem_options__"
"""An observation's act options (e.g. ``{"zero_memory": True}``), removed before the observation is served."""

SESSION_KEY = "session_id"
"""DreamZero's session id: a new one on a connection begins a new episode (``session-<id>``)."""

_MAX_SESSION_ID = 200


def check_openpi_host(host: str, port: int, allow_remote: bool = False) -> None:
    """Refuse a wildcard ``host`` without ``allow_remote``; warn about a non-loopback one (as for --listen)."""
    from .daemon import check_listen_endpoints

    shown = f"[{host}]" if ":" in host and not host.startswith("[") else host
    try:
        check_listen_endpoints([f"tcp/{shown}:{port}"], allow_remote)
    except ValueError:
        raise ValueError(f"--openpi-host {host!r} accepts connections on every network interface and openpi's "
                         "protocol has no authentication; pass --allow-remote to mean it, or bind 127.0.0.1 "
                         "(the default) or one host address") from None


class _Waiter:
    """The :class:`~dynamem.protocol.transport.Reply` a connection's thread waits on."""

    __slots__ = ("event", "failed", "payload")

    def __init__(self) -> None:
        self.event = threading.Event()
        self.payload = b""
        self.failed = False

    def ok(self, payload: bytes) -> None:
        self.payload = payload
        self.event.set()

    def err(self, payload: bytes) -> None:
        self.payload, self.failed = payload, True
        self.event.set()


class _DoorError(Exception):
    """An error to send to the client as one text frame."""


class OpenpiDoor:
    """openpi's websocket protocol in front of a :class:`~dynamem.server.PolicyServer` (see the module doc).

    ``start()`` binds ``host:port`` (port 0: any free port, then :attr:`port` tells which) and serves on a
    thread, one more thread per connection; ``stop()`` closes the listening socket and every connection.
    ``act_timeout_s`` bounds how long one observation waits for its chunk before the client gets an error.
    """

    def __init__(self, server: Any, host: str = "127.0.0.1", port: int = 8000, *, act_timeout_s: float = 60.0):
        self.server = server
        self.host = host
        self.port = int(port)
        self.act_timeout_s = float(act_timeout_s)
        self._meta = packb(server.meta.to_wire())
        self._ws: Any = None
        self._thread: threading.Thread | None = None
        self._held: set[str] = set()  # session ids held by open connections
        self._held_lock = threading.Lock()

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> OpenpiDoor:
        from websockets.sync.server import serve

        if self._ws is not None:
            raise RuntimeError("this OpenpiDoor is already started")
        self._ws = serve(self._connection, self.host, self.port, compression=None,
                         max_size=self.server.config.limits.max_payload_bytes,
                         process_request=self._process_request)
        self.port = int(self._ws.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._ws.serve_forever, name="dynamem-openpi-door", daemon=True)
        self._thread.start()
        log.info("openpi door open", extra={"event": "openpi_door", "host": self.host, "port": self.port})
        return self

    def stop(self) -> None:
        if self._ws is None:
            return
        self._ws.shutdown()
        if self._thread is not None:
            self._thread.join(10.0)
        self._ws = None

    # ---------------------------------------------------------------- one connection
    def _connection(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        episode: str | None = None
        session: str | None = None  # the session id this connection holds (DreamZero style)
        defaults: dict = {}  # the connection's act options
        step = 0
        prev_total_ms: float | None = None
        try:
            ws.send(self._meta)
            for frame in ws:
                t0 = time.perf_counter()
                try:
                    if isinstance(frame, str):
                        raise _DoorError("bad_request: send observations as binary msgpack frames (openpi "
                                         "msgpack_numpy), not text")
                    msg = unpackb(frame, self.server.config.limits)
                    if not isinstance(msg, dict):
                        raise _DoorError(f"bad_request: an observation must be a msgpack map, got "
                                         f"{type(msg).__name__}")
                    control = msg.get("__dynamem__")
                    if control == "options":
                        if set(msg) - {"__dynamem__", "options"}:
                            raise _DoorError("bad_request: the options message is {'__dynamem__': 'options', "
                                             "'options': {...}}")
                        defaults = _options(msg.get("options"), "the options message's 'options'")
                        ws.send(packb({"__dynamem__": "options", "options": defaults}))
                        continue
                    endpoint = msg.pop("endpoint", None)  # DreamZero's
                    if endpoint not in (None, "infer", "reset"):
                        raise _DoorError(f"bad_request: 'endpoint' is 'infer' or 'reset', got {endpoint!r:.80}")
                    new_session = self._session_of(msg, session)
                    if control is not None or endpoint == "reset":
                        if control is not None:
                            self._check_control(msg)
                        ws.send(packb(self._ended(episode)))
                        episode, step, prev_total_ms = None, 0, None
                        continue
                    if new_session != session:  # a new session id: the episode boundary
                        if episode is not None:
                            self._end(episode)
                            episode, step, prev_total_ms = None, 0, None
                        self._release_session(session)
                        session = None
                        self._hold_session(new_session)
                        session = new_session
                    opts = {**defaults, **_options(msg.pop(OPTIONS_KEY, None), f"{OPTIONS_KEY!r}")}
                    if episode is None:
                        episode = self._begin(msg, session)
                    out = self._act(episode, step, msg, opts)
                    step += 1
                except UnknownEpisode as exc:  # evicted (idle past the TTL): start over on this connection
                    episode, step, prev_total_ms = None, 0, None
                    ws.send(_text(exc.code, f"{exc.message} (this connection's next observation begins a new "
                                            "episode)"))
                    continue
                except RemoteError as exc:
                    ws.send(_text(exc.code, exc.message))
                    continue
                except _DoorError as exc:
                    ws.send(f"dynamem {exc}")
                    continue
                if prev_total_ms is not None:
                    out["server_timing"]["prev_total_ms"] = prev_total_ms
                ws.send(packb(out))
                prev_total_ms = (time.perf_counter() - t0) * 1e3
        except ConnectionClosed:
            pass
        except Exception:  # the traceback goes to our log, never to the client
            log.exception("openpi connection failed", extra={"event": "openpi_error", "episode_id": episode})
            with contextlib.suppress(Exception):
                ws.close(1011, "internal server error; see the dynamem server log")
        finally:
            if episode is not None:
                self._end(episode)
            self._release_session(session)

    @staticmethod
    def _check_control(msg: dict) -> None:
        if msg.get("__dynamem__") != "reset" or set(msg) - {"__dynamem__", SESSION_KEY}:
            raise _DoorError(f"bad_request: the control messages are {RESET_MESSAGE!r} and {{'__dynamem__': "
                             f"'options', 'options': {{...}}}}, got {msg!r:.200}")

    def _ended(self, episode: str | None) -> dict:
        ended = self._end(episode) if episode is not None else None
        return {"__dynamem__": "reset", "ended": ended or {}}

    @staticmethod
    def _session_of(msg: dict, current: str | None) -> str | None:
        """The message's session id as text (popped from ``msg``); ``current`` when it carries none."""
        sid = msg.pop(SESSION_KEY, None)
        if sid is None:
            return current
        if isinstance(sid, bool) or not isinstance(sid, (str, int)) or not str(sid) or \
                len(str(sid)) > _MAX_SESSION_ID:
            raise _DoorError(f"bad_request: {SESSION_KEY!r} must be a non-empty string (at most "
                             f"{_MAX_SESSION_ID} characters) or an integer, got {type(sid).__name__}")
        return str(sid)

    def _hold_session(self, session: str | None) -> None:
        if session is None:
            return
        with self._held_lock:
            if session in self._held:
                raise _DoorError(f"bad_request: session_id {session!r:.80} is in use by another open connection; "
                                 "use a new session id per episode")
            self._held.add(session)

    def _release_session(self, session: str | None) -> None:
        if session is not None:
            with self._held_lock:
                self._held.discard(session)

    def _request(self, endpoint: str, message: dict, timeout_s: float) -> bytes:
        waiter = _Waiter()
        self.server.handle(endpoint, packb(message), waiter)
        if endpoint == "act":
            self.server.wake()
        if not waiter.event.wait(timeout_s):
            raise _DoorError(f"timeout: no reply within {timeout_s:g} s; the server is busy, retry")
        if waiter.failed:
            raise ErrorReply.from_wire(unpackb(waiter.payload, self.server.config.limits)).to_exception()
        return waiter.payload

    def _begin(self, obs: dict, session: str | None = None) -> str:
        episode = f"session-{session}" if session is not None else f"openpi-{uuid.uuid4().hex[:12]}"
        task = obs.get("prompt")
        req = ResetRequest(episode, "begin", task if isinstance(task, str) else None)
        self._request("reset", req.to_wire(), self.act_timeout_s)
        return episode

    def _end(self, episode: str) -> dict | None:
        """End ``episode``; its summary, or None if the server no longer has it (evicted, shutting down)."""
        try:
            raw = self._request("reset", ResetRequest(episode, "end").to_wire(), self.act_timeout_s)
        except (_DoorError, RemoteError):
            return None
        return {"episode_id": episode, **dict(ResetReply.from_wire(unpackb(raw)).info)}

    def _act(self, episode: str, step: int, obs: dict, options: dict | None = None) -> dict:
        raw = self._request("act", ActRequest(episode, step, obs, options or {}).to_wire(), self.act_timeout_s)
        rep = ActReply.from_wire(unpackb(raw, self.server.config.limits))
        return {"actions": rep.actions, "server_timing": dict(rep.timing),
                "dynamem": {"episode_id": episode, "step": step, "batch_size": rep.batch_size,
                            "memory": dict(rep.memory)}}

    def _process_request(self, connection: Any, request: Any) -> Any:
        """``/healthz``: 200 OK. A connection past ``max_sessions`` open ones: 503 (each holds a thread)."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._ws is not None and len(self._ws.connections) >= self.server.config.max_sessions:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"{self.server.config.max_sessions} openpi connections are open; retry "
                                      "later or raise --max-sessions\n")
        return None


def _options(value: Any, what: str) -> dict:
    """Act options from a client: a map with string keys (``None``: none)."""
    if value is None:
        return {}
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise _DoorError(f"bad_request: {what} must be a map with string keys, e.g. {{'zero_memory': True}}, got "
                         f"{type(value).__name__}")
    return dict(value)


def _text(code: str, message: str) -> str:
    return f"dynamem {code}: {message}"
