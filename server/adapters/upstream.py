"""What the remote adapters share: the upstream error, the two numpy wire codecs, and :class:`RemotePolicy`.

A remote adapter makes our server the client of a backbone's own server. Each episode holds its own upstream
connection (in ``ctx.state[<adapter name>]``), opened at its first act and closed on ``release``; every
upstream call has a timeout; a connection that failed or timed out is closed and dropped, so the episode's
next act connects afresh. A remote adapter declares ``describe()["batching"] = {"max_batch": 1}``, which the
server honours (a batch is answered when its slowest reply is in, so one slow upstream reply would hold its
batch-mates); ``act_batch``, for other callers, sends the batch's requests concurrently (one thread per request,
from a bounded pool). Several upstream addresses
(``url=a,b``) spread episodes over several backbone servers: each new episode takes the one with the fewest
open episodes.

Every upstream failure becomes :class:`UpstreamError` (code ``internal``; ``details`` name the upstream and the
reason: ``unreachable``, ``timeout``, ``closed``, ``upstream_error``, ``bad_reply``); the upstream's own
message or traceback is logged on this server, never put on our wire.

Codecs (our own, written to the published formats; neither ever unpickles):

- openpi's msgpack_numpy: an array is ``{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": list}``,
  a numpy scalar ``{b"__npgeneric__": True, b"data": value, b"dtype": str}``;
- json_numpy: ``{"__numpy__": base64, "dtype": str, "shape": list}`` (shape ``[]``: a scalar).
"""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import logging
import math
import threading
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import msgpack
import numpy as np
from dynamem.protocol import ActionChunk, BasePolicy, EpisodeContext, InternalError, PolicySpec, RemoteError

from .obsmap import ObsMap

__all__ = ["RemotePolicy", "UpstreamError", "json_numpy_dumps", "json_numpy_loads", "msgpack_numpy_packb",
           "msgpack_numpy_packed", "msgpack_numpy_unpackb", "split_urls"]

log = logging.getLogger("dynamem.server.adapters")

MAX_ELEMENTS = 1 << 28
"""Largest array (in elements) a decoder accepts from an upstream."""


NO_BATCH_REASON = ("a batch of upstream requests is answered when its slowest reply is in; one request per "
                   "backbone call keeps a slow upstream reply from holding other episodes (raise --workers for "
                   "more concurrent episodes)")
"""Why a remote adapter declares ``describe()["batching"] = {"max_batch": 1}``, which the server honours."""


class UpstreamError(InternalError):
    """The backbone's own server failed, timed out, went away or answered something unusable."""

    def __init__(self, message: str, *, upstream: str, reason: str):
        super().__init__(message, details={"upstream": upstream, "reason": reason})
        self.upstream = upstream
        self.reason = reason


# ---------------------------------------------------------------------------------------------- codecs
@functools.lru_cache(maxsize=256)
def _safe_dtype(descr: Any) -> np.dtype:
    dt = np.dtype(descr.decode() if isinstance(descr, bytes) else str(descr))
    if dt.kind in ("O", "V", "c") or dt.hasobject:
        raise ValueError(f"refusing array dtype {dt} (only plain numeric and bool arrays cross this wire)")
    return dt


def _array_from(buf: bytes, descr: Any, shape: Any) -> np.ndarray:
    dt = _safe_dtype(descr if isinstance(descr, (str, bytes)) else str(descr))
    shape = tuple(map(int, shape))
    n = math.prod(shape)
    if n > MAX_ELEMENTS or len(buf) != n * dt.itemsize or (shape and min(shape) < 0):
        raise ValueError(f"array of shape {shape} dtype {dt} does not match its {len(buf)} data bytes")
    return np.ndarray(shape, dt, buf)  # a read-only view of ``buf`` (one call: frombuffer + reshape is two)


def _np_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in ("O", "V", "c"):
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        # msgpack packs a (C-contiguous) memoryview as bin straight from the array: no tobytes() copy
        return {b"__ndarray__": True, b"data": memoryview(np.ascontiguousarray(obj)), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _np_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return _array_from(obj[b"data"], obj[b"dtype"], obj[b"shape"])
    if b"__npgeneric__" in obj:
        return _safe_dtype(obj[b"dtype"]).type(obj[b"data"])
    if "__ndarray__" in obj:  # an encoder that wrote the keys as str
        return _array_from(obj["data"], obj["dtype"], obj["shape"])
    if "__npgeneric__" in obj:
        return _safe_dtype(obj["dtype"]).type(obj["data"])
    return obj


_packers = threading.local()


def msgpack_numpy_packb(obj: Any) -> bytes:
    """openpi's msgpack_numpy encoding of ``obj`` (dicts, lists, str, numbers, numpy arrays and scalars). One
    ``Packer`` per thread is reused: a fresh one per call regrows its buffer for every image (measured ~0.3 ms
    per 224x224 two-camera observation)."""
    packer = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(default=_np_default)
    return packer.pack(obj)


@contextlib.contextmanager
def msgpack_numpy_packed(obj: Any) -> Iterator[memoryview]:
    """openpi's msgpack_numpy encoding of ``obj`` as a view of this thread's packer buffer, valid inside the
    ``with`` block: for a sender that copies it anyway (a ZMQ or websocket send), one 2 x 224x224 observation's
    worth of copying less than :func:`msgpack_numpy_packb` (which returns the buffer as new bytes)."""
    packer = getattr(_packers, "view_packer", None)
    if packer is None:
        packer = _packers.view_packer = msgpack.Packer(default=_np_default, autoreset=False)
    try:
        packer.pack(obj)
        view = packer.getbuffer()
        try:
            yield view
        finally:
            view.release()
    finally:
        packer.reset()


def msgpack_numpy_unpackb(data: bytes, max_bytes: int) -> Any:
    """Decode openpi's msgpack_numpy (arrays are read-only views of ``data``)."""
    if len(data) > max_bytes:
        raise ValueError(f"reply of {len(data)} bytes is over the {max_bytes}-byte limit")
    return msgpack.unpackb(data, object_hook=_np_hook, strict_map_key=False, max_bin_len=max_bytes,
                           max_str_len=max_bytes, max_array_len=MAX_ELEMENTS, max_map_len=1 << 20)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)):
        if obj.dtype.kind in ("O", "V", "c"):
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        a = np.ascontiguousarray(obj)
        return {"__numpy__": base64.b64encode(a.tobytes()).decode(), "dtype": np.lib.format.dtype_to_descr(a.dtype),
                "shape": list(a.shape)}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _json_hook(obj: dict) -> Any:
    if "__numpy__" in obj:
        a = _array_from(base64.b64decode(obj["__numpy__"]), obj["dtype"], obj["shape"])
        return a if a.shape else a.reshape(())[()]
    return obj


def json_numpy_dumps(obj: Any) -> str:
    """json_numpy's encoding of ``obj``."""
    return json.dumps(obj, default=_json_default)


def json_numpy_loads(text: str | bytes, max_bytes: int) -> Any:
    if len(text) > max_bytes:
        raise ValueError(f"reply of {len(text)} bytes is over the {max_bytes}-byte limit")
    return json.loads(text, object_hook=_json_hook)


def split_urls(url: Any, *schemes: str) -> tuple[str, ...]:
    """``"a,b"`` or a list -> a tuple of addresses; each must use one of ``schemes``."""
    urls = tuple(u.strip() for u in (url.split(",") if isinstance(url, str) else url) if u.strip())
    if not urls:
        raise ValueError("url is required: the upstream server's address, e.g. --arg url=" + schemes[0] +
                         "://127.0.0.1:8000")
    bad = [u for u in urls if not u.startswith(tuple(s + "://" for s in schemes))]
    if bad:
        raise ValueError(f"upstream address(es) {bad} must start with {' or '.join(s + '://' for s in schemes)}")
    return urls


# ---------------------------------------------------------------------------------------------- base class
class RemotePolicy(BasePolicy):
    """An adapter whose backbone runs in another server (see the module docstring).

    Subclasses set ``name`` (the registry name, also the ``ctx.state`` key) and implement :meth:`_connect`,
    :meth:`_infer` and :meth:`_close`; they may override :meth:`_on_new_episode` (called once per episode on
    its first connection, e.g. to send a reset). ``memory_note`` says, in ``meta``, how DynaMem's memory
    reaches this backbone.
    """

    name = "remote"
    memory_note = ("memory-unaware upstream: DynaMem runs on this server (bank, anchors, inspection, replay) "
                   "but the upstream's wire has no input for its tokens")

    def __init__(self, obs_map: ObsMap, urls: Sequence[str], timeout_s: float = 10.0,
                 connect_timeout_s: float = 5.0, max_reply_mb: float = 64.0, max_parallel: int = 16):
        if not timeout_s > 0 or not connect_timeout_s > 0 or not max_reply_mb > 0 or int(max_parallel) < 1:
            raise ValueError("timeout_s, connect_timeout_s and max_reply_mb must be > 0, max_parallel >= 1")
        self.obs_map = obs_map
        self._spec = obs_map.spec()
        self.urls = tuple(urls)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.max_reply_bytes = int(float(max_reply_mb) * 1024 * 1024)
        self._pool = ThreadPoolExecutor(max_workers=int(max_parallel), thread_name_prefix=f"dynamem-{self.name}")
        self._lock = threading.Lock()
        self._load = dict.fromkeys(self.urls, 0)  # open episodes per upstream
        self._local = EpisodeContext(episode_id="local")
        self.upstream_metadata: dict[str, Any] = {}

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def describe(self) -> dict[str, Any]:
        return {"backbone": self.name, "upstream": list(self.urls), "timeout_s": self.timeout_s,
                "memory": {"reaches_backbone": False, "note": self.memory_note},
                "obs_map": self.obs_map.describe(), "memory_path": self.memory_note,
                "upstream_metadata": _jsonable(self.upstream_metadata),
                "batching": {"max_batch": 1, "reason": NO_BATCH_REASON}}

    # ------------------------------------------------------------------ subclass hooks
    def _connect(self, url: str, ctx: EpisodeContext) -> Any:
        """Open a connection to ``url`` (raise :class:`UpstreamError` ``unreachable``)."""
        raise NotImplementedError

    def _infer(self, conn: Any, body: dict[str, Any], ctx: EpisodeContext) -> tuple[Any, dict[str, Any]]:
        """Send one request body; return (the upstream's action chunk, info for our reply)."""
        raise NotImplementedError

    def _close(self, conn: Any) -> None:
        """Close a connection (never raises)."""

    def _on_new_episode(self, conn: Any, ctx: EpisodeContext) -> None:
        """First connection of an episode (e.g. reset the upstream's per-episode state)."""

    # ------------------------------------------------------------------ episodes
    def setup_episode(self, ctx: EpisodeContext) -> None:
        ctx.state[self.name] = {"conn": None, "url": None, "history": self.obs_map.new_history(), "calls": 0,
                                "connects": 0}

    def release(self, ctx: EpisodeContext) -> None:
        """Episode end: the connection is handed to a pool thread that tells the upstream the episode ended
        (:meth:`_on_episode_end`, where the wire has such a message) and closes it; the server's episode-end
        handling never waits on the upstream."""
        st = ctx.state.pop(self.name, None)
        if not st:
            return
        conn, url = st.get("conn"), st.get("url")
        st["conn"] = None
        self._drop(st)
        if conn is not None:
            try:
                self._pool.submit(self._end_and_close, conn, url, ctx.episode_id)
            except RuntimeError:  # the pool is shut down
                self._close(conn)

    def _end_and_close(self, conn: Any, url: str, episode_id: str) -> None:
        try:
            self._on_episode_end(conn, url, episode_id)
        except Exception as exc:  # noqa: BLE001 - the episode is over either way
            log.info("upstream episode end not acknowledged", extra={"event": "upstream_end_failed",
                                                                      "upstream": url, "episode_id": episode_id,
                                                                      "error": str(exc)})
        finally:
            self._close(conn)

    def _on_episode_end(self, conn: Any, url: str, episode_id: str) -> None:
        """Tell the upstream an episode ended (free its per-episode state). Default: nothing."""

    def _state(self, ctx: EpisodeContext) -> dict[str, Any]:
        st = ctx.state.get(self.name)
        if st is None:
            self.setup_episode(ctx)
            st = ctx.state[self.name]
        return st

    def _connect_any(self, st: dict[str, Any], ctx: EpisodeContext, skip: set[str] = frozenset()) -> None:
        """Connect the episode to the upstream with the fewest open episodes; one that cannot be reached is
        skipped for the next (the error names the last one tried)."""
        with self._lock:
            order = sorted((u for u in self.urls if u not in skip), key=lambda u: self._load[u])
        last: UpstreamError | None = None
        for url in order:
            with self._lock:
                self._load[url] += 1
            st["url"] = url
            try:
                st["conn"] = self._connect(url, ctx)
            except UpstreamError as exc:
                self._drop(st)
                if exc.reason != "unreachable":
                    raise
                last = exc
                continue
            except BaseException:
                self._drop(st)
                raise
            st["connects"] += 1
            try:
                if st["connects"] == 1:
                    self._on_new_episode(st["conn"], ctx)
            except BaseException:
                self._drop(st)
                raise
            return
        if last is None:
            raise UpstreamError("no upstream left to try", upstream=",".join(self.urls), reason="unreachable")
        raise last

    def _drop(self, st: dict[str, Any]) -> None:
        conn, url = st.get("conn"), st.get("url")
        st["conn"] = None
        if conn is not None:
            self._close(conn)
        if url is not None:
            with self._lock:
                self._load[url] = max(0, self._load[url] - 1)
            st["url"] = None

    # ------------------------------------------------------------------ acting
    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        ctx = ctx or self._local
        st = self._state(ctx)
        pending = st.pop("pending", None)
        if pending is not None and pending[0] == ctx.step:
            # the server re-runs each request of a failed batch alone: answer with what the upstream already
            # said instead of sending the observation twice
            if isinstance(pending[1], BaseException):
                raise pending[1]
            return pending[1]
        return self._act(obs, ctx, st)

    def _act(self, obs: dict, ctx: EpisodeContext, st: dict[str, Any]) -> ActionChunk:
        body = self.obs_map.apply(obs, st["history"])
        skip: set[str] = set()
        while True:
            if st["conn"] is None:
                self._connect_any(st, ctx, skip)
            url = st["url"]
            try:
                raw, info = self._infer(st["conn"], body, ctx)
                actions = self.obs_map.actions_from(raw, f"the upstream {self.name} server at {url}")
                break
            except UpstreamError as exc:
                self._drop(st)
                # refused before anything was delivered (a lazily connecting client): try another upstream
                if exc.reason == "unreachable" and len(skip) + 1 < len(self.urls):
                    skip.add(url)
                    continue
                raise
            except RemoteError:
                self._drop(st)
                raise
            except ValueError as exc:
                self._drop(st)
                log.warning("upstream reply unusable", extra={"event": "upstream_bad_reply", "upstream": url,
                                                              "episode_id": ctx.episode_id, "error": str(exc)})
                raise UpstreamError(f"the upstream {self.name} server at {url} answered something unusable: {exc}",
                                    upstream=url, reason="bad_reply") from None
        st["calls"] += 1
        return ActionChunk(actions, {"upstream": _jsonable(info)} if info else {})

    def act_batch(self, obs: Sequence[dict], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        """The batch's requests at once, one pool thread each: a slow upstream reply delays only its own
        episode. When some fail, raises after keeping each request's outcome in its episode state, so the
        server's per-request re-run (``act``) answers from it without a second upstream call."""
        if len(obs) == 1:
            return [self.act(obs[0], ctxs[0])]
        ctxs = [c or self._local for c in ctxs]
        states = [self._state(c) for c in ctxs]
        for st in states:
            st.pop("pending", None)
        futures = [self._pool.submit(self._act, o, c, st) for o, c, st in zip(obs, ctxs, states)]
        out: list = []
        failed = False
        for f, c, st in zip(futures, ctxs, states):
            try:
                res = f.result()
            except Exception as exc:  # noqa: BLE001 - kept per request, raised below
                res, failed = exc, True
            st["pending"] = (c.step, res)
            out.append(res)
        if failed:
            raise UpstreamError(f"{sum(isinstance(r, BaseException) for r in out)} of {len(out)} upstream "
                                "requests of this batch failed", upstream=",".join(self.urls), reason="batch")
        for st in states:
            st.pop("pending", None)
        return out

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def _jsonable(v: Any, depth: int = 0) -> Any:
    """A JSON-able copy of an upstream's metadata/timing (arrays become their shape, bytes their length)."""
    if depth > 8:
        return None
    if isinstance(v, Mapping):
        return {str(k.decode() if isinstance(k, bytes) else k): _jsonable(x, depth + 1) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x, depth + 1) for x in v[:64]]
    if isinstance(v, np.ndarray):
        return {"array": list(v.shape), "dtype": str(v.dtype)} if v.size > 16 else v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return str(v)
