"""The policy server daemon: one backbone behind Zenoh queryables, episodes keyed by id, dynamic batching.

Threads::

    act threads (workers + 1, all reading the act queryable's ONE FIFO channel)
        recv ─ decode, validate, look up session ─> ActQueue ─> the same thread collects a batch (leader)
                                                                  └─ act_batch ──> replies ──> deferred writes
    reset / meta / health receivers ── answer directly (cheap)
    janitor ── evicts sessions idle past the TTL

A Zenoh callback queryable runs every handler on ONE Python thread, so no handler does work in a callback: the
act queryable's callback only puts the query, with its arrival time, on a FIFO (``queue.SimpleQueue``, measured ~0.1 ms cheaper per
request at 10 KB than a Zenoh FIFO channel read by a Python thread), read by ``workers + 1`` act threads. The thread that receives a request queues
it and then, when one of the ``workers`` backbone slots is free, becomes the batch collector itself and runs the
batch: no thread hand-off between receipt and inference (a wake-up of another Python thread costs ~0.05-0.1 ms
and a GIL hand-off). The collector takes the oldest eligible request, then waits for more requests of *other*
episodes (an episode is never twice in flight) for at most ``max_wait_ms`` and at most one recent backbone
call's duration (waiting longer than a call costs is worse than running two batches: a cheap backbone is never
held up by the window), and only while some live episode could still send one, so a lone client is never
delayed. Requests the other act threads receive meanwhile join its batch (leader/follower). A slow batch holds
one slot and one thread; the others keep receiving and serving, and the spare thread keeps answering
``overloaded`` when every slot is busy and the queue is full. A thread that finishes a batch serves the queue
before it reads the channel again, so a queued request never waits for a new arrival.

After the replies of a batch are sent, the policy's deferred work for those episodes (``complete_writes``:
DynaMem's memory writes that no read of the request needed) goes to a writer thread at a lower CPU priority
(nice +10, so the reply's transport and other requests go first); the episode stays in flight until its
writes are done, so its next request is taken only then: the next read sees the write, the encode is off the
act's latency, and the worker's backbone slot is free at once.

Request handling knows nothing of Zenoh: :meth:`PolicyServer.handle` takes an endpoint name, the payload bytes
and a :class:`~dynamem.protocol.transport.Reply` (answer once: ok bytes or error bytes). ``start(zenoh=False)``
runs ``workers`` plain worker threads on the same queue and sessions with no Zenoh at all, for an in-process
transport (``dynamem.client.InProcessTransport``).

Every error is a typed error reply (``reply_err`` with ``{v, code, message}``); tracebacks go to the log only.

Liveliness: two tokens. ``keys.live_token`` (``.../<server_id>/live``) says "this server is serving" from start
to the end of shutdown; ``keys.token`` (what discovery lists) says "it takes new episodes". SIGTERM *drains*
(:meth:`PolicyServer.drain`, for replicas behind a router): ``keys.token`` is withdrawn first, a ``begin``
gets ``overloaded`` (begin elsewhere), the live episodes keep being served until they end (or are evicted
after the TTL) or ``episode_drain_s`` passes, then the shutdown below. SIGINT, or a second signal while
draining: shut down now: withdraw both tokens, stop taking queries, answer everything already received, close.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import logging
import os
import queue
import signal
import socket
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from dynamem.protocol import (
    DEFAULT_LIMITS,
    ActReply,
    ActRequest,
    BadRequest,
    BasePolicy,
    ErrorReply,
    Health,
    InternalError,
    Limits,
    Meta,
    Overloaded,
    RemoteError,
    ResetReply,
    ResetRequest,
    ServerKeys,
    decode_message,
    packb,
)
from dynamem.protocol.transport import DEFAULT_ENDPOINT, Reply, ZenohOptions, open_session

from dynamem.lifetime import SignalRelay

from .sessions import EpisodeSession, SessionStore

__all__ = ["BatchingConfig", "PolicyServer", "ServerConfig"]

log = logging.getLogger("dynamem.server")


@dataclass(frozen=True)
class BatchingConfig:
    """``max_batch``: most requests per backbone call (1 disables batching). ``max_wait_ms``: how long the
    first request of a batch waits for batch-mates. ``workers``: concurrent backbone calls.
    ``queue_capacity``: pending act requests beyond which the server answers ``overloaded``."""

    max_batch: int = 16
    max_wait_ms: float = 2.0
    workers: int = 4
    queue_capacity: int = 256

    def __post_init__(self):
        if self.max_batch < 1 or self.workers < 1 or self.queue_capacity < 1 or self.max_wait_ms < 0:
            raise ValueError("max_batch, workers, queue_capacity must be >= 1 and max_wait_ms >= 0")


@dataclass(frozen=True)
class ServerConfig:
    policy_name: str = "builtin"
    namespace: str = "default"
    server_id: str = ""  # empty: <hostname>-<pid>-<random>
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(mode="peer", listen=(DEFAULT_ENDPOINT,)))
    batching: BatchingConfig = field(default_factory=BatchingConfig)
    session_ttl_s: float = 300.0
    max_sessions: int = 1024
    limits: Limits = DEFAULT_LIMITS
    drain_timeout_s: float = 10.0   # shutdown: how long to answer the requests already received
    episode_drain_s: float = 30.0   # drain (SIGTERM): how long live episodes may go on before the shutdown


@dataclass
class _Pending:
    reply: Reply
    req: ActRequest
    session: EpisodeSession
    t_recv: float


class _ActQueue:
    """FIFO of decoded act requests; hands out batches of distinct, idle episodes."""

    def __init__(self, capacity: int):
        self._items: collections.deque[_Pending] = collections.deque()
        self._cv = threading.Condition()
        self.capacity = capacity
        self.inflight: set[str] = set()
        self.closed = False

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: _Pending) -> bool:
        with self._cv:
            if len(self._items) >= self.capacity:
                return False
            self._items.append(item)
            self._cv.notify_all()
            return True

    def done(self, episode_ids) -> None:
        with self._cv:
            self.inflight.difference_update(episode_ids)
            self._cv.notify_all()

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def _take(self, n: int, taken: set[str]) -> list[_Pending]:
        out, keep = [], collections.deque()
        while self._items and len(out) < n:
            it = self._items.popleft()
            eid = it.req.episode_id
            if eid in taken or eid in self.inflight:
                keep.append(it)
            else:
                out.append(it)
                taken.add(eid)
        keep.extend(self._items)
        self._items = keep
        return out

    def take_batch(self, max_batch: int, max_wait_s: float, live_episodes, block: bool = True) -> list[_Pending]:
        """Block for >= 1 request (returns [] once closed and empty); ``block=False``: [] when none is
        eligible now."""
        with self._cv:
            taken: set[str] = set()
            while True:
                batch = self._take(max_batch, taken)
                if batch:
                    break
                if not block or (self.closed and not self._items):
                    return []
                self._cv.wait(timeout=0.1)
            deadline = time.monotonic() + max_wait_s
            while len(batch) < max_batch:
                # only wait while some live episode that is neither in this batch nor in flight could still ask
                if live_episodes() <= len(batch) + len(self.inflight):
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(timeout=left)
                batch += self._take(max_batch - len(batch), taken)
            self.inflight.update(taken)
            return batch


_KICK = object()  # put on the act inbox: "serve the queue" (no query)


def _fingerprint(desc: dict) -> str:
    return hashlib.sha256(json.dumps(desc, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _ZenohReply:
    """A :class:`Reply` onto one Zenoh query: ``reply`` / ``reply_err``, then drop (the query ends)."""

    __slots__ = ("_key", "_query")

    def __init__(self, query, key: str):
        self._query, self._key = query, key

    def ok(self, payload: bytes) -> None:
        try:
            self._query.reply(self._key, payload)
        finally:
            self._query.drop()

    def err(self, payload: bytes) -> None:
        try:
            self._query.reply_err(payload)
        finally:
            self._query.drop()


class PolicyServer:
    """Serve ``policy`` under ``config``. ``start()`` returns once every queryable and the token are declared;
    ``start(zenoh=False)`` serves only through :meth:`handle` (in-process)."""

    def __init__(self, policy: BasePolicy, config: ServerConfig = ServerConfig()):
        self.policy = policy
        desc = policy.describe()
        self.config = config = _honour_backbone_batching(config, desc)
        sid = config.server_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        sid = "".join(c if (c.isalnum() or c in "-_.") else "-" for c in sid)
        self.keys = ServerKeys(config.namespace, config.policy_name, sid)
        self.sessions = SessionStore(policy, config.session_ttl_s, config.max_sessions)
        b = config.batching
        self._queue = _ActQueue(b.queue_capacity)
        self._collector = threading.Lock()
        self._act_inbox: queue.SimpleQueue = queue.SimpleQueue()  # act queries, put by Zenoh's callback
        self._free_slots = b.workers  # backbone calls that may start now (act threads, zenoh mode; _collector)
        self._complete = getattr(policy, "complete_writes", None)
        self._has_pending = getattr(policy, "pending_writes", None)
        if callable(self._complete) and callable(self._has_pending) and hasattr(policy, "defer_writes"):
            policy.defer_writes = True  # this server completes them after each reply
        else:
            self._complete = None
        self._writes: queue.SimpleQueue = queue.SimpleQueue()  # (ctxs, episode ids) for the writer
        self._call_s = b.max_wait_ms / 1000.0  # EMA of one backbone call's duration (bounds the batch window)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._started = time.monotonic()
        self.stats = collections.Counter()
        self._batch_sizes = collections.Counter()
        self._draining = False   # shutting down: no new queries
        self._retiring = False   # draining: no new episodes, the live ones go on (see drain())
        self._stop_now = threading.Event()
        self._drain_asked = threading.Event()
        self._signalled = threading.Event()  # a signal came (serve_forever wakes); _stop ends the janitor
        self._stopped = threading.Event()  # shutdown() has returned (the exit watchdog stands down)
        self._signal_relay: SignalRelay | None = None  # install_signal_handlers() has run
        self.meta = Meta(
            server_id=sid,
            policy=config.policy_name,
            backbone=str(desc.get("backbone", type(policy).__name__)),
            spec=policy.spec,
            memory=desc.get("memory", {}) or {},
            fingerprint=str(desc.get("fingerprint") or _fingerprint(desc)),
            batching=asdict(b),
            limits=asdict(config.limits),
        )
        self._meta_bytes = packb(self.meta.to_wire())
        self._zsession = None
        self._queryables: dict = {}
        self._token = None
        self._live_token = None
        self._running = False
        self._handlers = {"act": self._on_act, "reset": self._on_reset, "meta": self._on_meta,
                          "health": self._on_health}
        self._doors: list = []  # other front doors (start()/stop()), e.g. server.openpi_door.OpenpiDoor

    # ---------------------------------------------------------------- lifecycle
    def start(self, *, zenoh: bool = True) -> PolicyServer:
        """Start the workers and the janitor; with ``zenoh`` (the default) also open the Zenoh session, declare
        the queryables and, last, the liveliness token (so a client that sees the token can be answered)."""
        if self._running:
            raise RuntimeError("this PolicyServer is already started")
        if zenoh:
            self._zsession = open_session(self.config.zenoh)
        else:
            for i in range(self.config.batching.workers):
                self._spawn(f"worker-{i}", self._worker)
        self._spawn("janitor", self._janitor)
        if self._complete is not None:
            self._spawn("writer", self._writer)
        for door in self._doors:  # before the token: a client that sees the token finds every door open
            door.start()
        if zenoh:
            self._start_zenoh()
        self._running = True
        log.info("server started", extra={"event": "start", "server_id": self.keys.server_id,
                                          "policy": self.config.policy_name, "key": self.keys.token,
                                          "listen": list(self.config.zenoh.listen) if zenoh else "in-process",
                                          "backbone": self.meta.backbone})
        return self

    def _start_zenoh(self) -> None:
        import zenoh

        z = self._zsession
        for name in self._handlers:
            if name == "act":
                n = self.config.batching.workers + 1
                put, clock = self._act_inbox.put, time.perf_counter

                def on_act(query, put=put, clock=clock) -> None:  # stamped here: timing covers the inbox wait
                    put((query, clock()))

                q = z.declare_queryable(self.keys.endpoint(name), on_act, complete=True)
                for i in range(n):
                    self._spawn(f"worker-act-{i}", self._act_thread)
            else:
                q = z.declare_queryable(self.keys.endpoint(name), zenoh.handlers.FifoChannel(64), complete=True)
                self._spawn(f"recv-{name}", self._receive, q, name)
            self._queryables[name] = q
        self._live_token = z.liveliness().declare_token(self.keys.live_token)
        self._token = z.liveliness().declare_token(self.keys.token)

    def add_door(self, door) -> None:
        """Serve another front door (an object with ``start()`` and ``stop()`` that drives :meth:`handle`):
        started by :meth:`start` before the liveliness token is declared, stopped first by :meth:`shutdown`."""
        self._doors.append(door)
        if self._running:
            door.start()

    def wake(self) -> None:
        """Have an act thread serve the queue: call after :meth:`handle` queued an act that did not arrive on
        the Zenoh act queryable (whose threads serve what they receive). Without Zenoh the workers wait on the
        queue itself, so this is a no-op."""
        if self._zsession is not None:
            self._act_inbox.put(_KICK)

    @property
    def accepting(self) -> bool:
        """True between ``start()`` and ``shutdown()``: what the live token says over Zenoh."""
        return self._running and not self._draining

    @property
    def advertised(self) -> bool:
        """True while the server takes new episodes (not draining): what the discovery token says."""
        return self.accepting and not self._retiring

    def _spawn(self, name, fn, *args):
        t = threading.Thread(target=fn, args=args, name=f"dynamem-{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def install_signal_handlers(self) -> None:
        """SIGTERM: drain (finish the live episodes, take no new ones), then shut down; SIGINT, or a second
        signal while draining: shut down now. Call before :meth:`start` so a signal that arrives during
        start-up is not lost (``serve_forever`` acts on it)."""
        def on_signal(signum: int) -> None:  # on the relay thread, never in a signal handler (SignalRelay)
            if signum == signal.SIGTERM and not self._drain_asked.is_set():
                self._drain_asked.set()
            else:
                self._stop_now.set()
            self._signalled.set()

        self._signal_relay = SignalRelay((signal.SIGTERM, signal.SIGINT), on_signal)

    def serve_forever(self) -> None:
        """Start (if needed), then block until SIGTERM (drain, then shut down) or SIGINT (shut down now)."""
        if self._signal_relay is None:
            self.install_signal_handlers()
        if not self._running:
            self.start()
        while not self._signalled.wait(0.5):
            pass
        self._exit_watchdog()
        if self._drain_asked.is_set() and not self._stop_now.is_set():
            self.drain()
        self.shutdown()  # the relay stays: a late signal finds a handler, not the default action mid-exit

    # a server told to stop is gone within its drain + shutdown bounds and this much more (closing Zenoh)
    EXIT_GRACE_S = 20.0

    def _exit_watchdog(self) -> None:
        """After a stop signal: should the drain and shutdown not have returned within their own bounds plus
        :attr:`EXIT_GRACE_S` (a Zenoh close that hangs on a vanished peer, a join that never returns), log it
        and leave the process (exit 1), so a supervisor's stop is never answered by an orphaned server."""
        bound = self.config.episode_drain_s + self.config.drain_timeout_s + self.EXIT_GRACE_S

        def watch() -> None:
            if self._stopped.wait(bound):
                return
            log.error("shutdown did not finish in %.0f s: exiting", bound,
                      extra={"event": "exit_forced", "bound_s": bound})
            for h in logging.getLogger().handlers:
                with contextlib.suppress(Exception):
                    h.flush()
            os._exit(1)

        threading.Thread(target=watch, name="dynamem-exit-watchdog", daemon=True).start()

    def drain(self, timeout_s: float | None = None) -> int:
        """Take no new episodes and let the live ones finish: withdraw the discovery token (clients pick
        another replica), answer ``begin`` with ``overloaded``, keep serving act/reset/health for the live
        episodes until none is left (ended, or evicted after the TTL), ``timeout_s`` (default
        ``episode_drain_s``) passes or SIGINT / a second SIGTERM comes. Returns the episodes still live then
        (the caller shuts down next)."""
        timeout = self.config.episode_drain_s if timeout_s is None else float(timeout_s)
        self._retiring = True
        if self._token is not None:
            with contextlib.suppress(Exception):  # already gone
                self._token.undeclare()
            self._token = None
        t0 = time.monotonic()
        log.info("draining: discovery token withdrawn, no new episodes, serving the live ones",
                 extra={"event": "drain", "sessions": len(self.sessions), "timeout_s": timeout})
        deadline = t0 + timeout
        while len(self.sessions) and time.monotonic() < deadline and not self._stop_now.is_set():
            self._stop_now.wait(0.05)
        left = len(self.sessions)
        log.info("drained" if not left else "drain ended with live episodes",
                 extra={"event": "drained", "sessions": left, "drain_s": round(time.monotonic() - t0, 3)})
        return left

    def shutdown(self) -> None:
        if self._draining:
            return
        self._draining = True
        self._stop.set()
        log.info("shutting down: token withdrawn, answering in-flight requests",
                 extra={"event": "shutdown", "queued": len(self._queue)})
        for door in self._doors:
            with contextlib.suppress(Exception):  # a door that fails to close must not stop the drain
                door.stop()
        for token in (self._token, self._live_token):
            if token is not None:
                with contextlib.suppress(Exception):  # already gone
                    token.undeclare()
        self._token = self._live_token = None
        for q in self._queryables.values():
            q.undeclare()  # receivers drain their channels, then exit
        for t in self._threads:
            if t.name.startswith("dynamem-worker-act"):
                self._act_inbox.put(None)  # after every query already received: each act thread's last item
        deadline = time.monotonic() + self.config.drain_timeout_s
        for t in self._threads:
            if t.name.startswith("dynamem-recv"):
                t.join(max(0.0, deadline - time.monotonic()))
        self._queue.close()  # workers answer what is queued, then exit
        for t in self._threads:
            if t.name.startswith("dynamem-worker"):
                t.join(max(0.0, deadline - time.monotonic()))
        self._writes.put(None)  # after every batch's writes
        for t in self._threads:
            if t.name == "dynamem-writer":
                t.join(max(0.0, deadline - time.monotonic()))
        self.sessions.clear()
        if self._zsession is not None:
            self._zsession.close()
        log.info("server stopped", extra={"event": "stopped", **self._counts()})
        self._stopped.set()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.shutdown()

    # ---------------------------------------------------------------- plumbing
    def handle(self, endpoint: str, payload: bytes, reply: Reply, t_recv: float | None = None) -> None:
        """Serve one request: ``payload`` for ``endpoint`` (meta, act, reset, health), answered exactly once
        through ``reply`` (act: later, by a worker). Never raises: every failure becomes a typed error reply."""
        t = time.perf_counter() if t_recv is None else t_recv
        try:
            fn = self._handlers.get(endpoint)
            if fn is None:
                raise BadRequest(f"no endpoint {endpoint!r}; one of {sorted(self._handlers)}")
            self.config.limits.check_payload(len(payload))
            fn(payload, reply, t)
        except RemoteError as exc:
            self._reply_error(reply, exc)
        except Exception as exc:
            log.exception("handler failed", extra={"event": "internal_error"})
            self._reply_error(reply, InternalError(f"server error ({type(exc).__name__}); see server log"))

    def _receive(self, queryable, endpoint: str) -> None:
        handler = queryable.handler
        key = self.keys.endpoint(endpoint)
        while True:
            try:
                query = handler.recv()
            except Exception:  # noqa: BLE001 - ZError: channel empty and closed after undeclare
                return
            t = time.perf_counter()
            p = query.payload
            self.handle(endpoint, p.to_bytes() if p is not None else b"", _ZenohReply(query, key), t)

    def _act_thread(self) -> None:
        """Receive act queries and serve them on this thread (see the module docstring); at shutdown (its
        ``None``), serve what is queued, then exit."""
        inbox = self._act_inbox
        key = self.keys.endpoint("act")
        queued = self._queue
        while True:
            while len(queued) and self._serve_queued():  # len(): no locks taken when nothing is queued
                pass
            item = inbox.get()
            if item is None:
                break
            if item is _KICK:  # the writer made a queued request eligible: serve it
                continue
            query, t = item  # t: when Zenoh's callback received it (queue_ms includes the wait for a thread)
            p = query.payload
            self.handle("act", p.to_bytes() if p is not None else b"", _ZenohReply(query, key), t)
        self._worker()

    def _serve_queued(self) -> bool:
        """Take a batch and run it if a backbone slot is free and a request is eligible; True if one ran."""
        b = self.config.batching
        with self._collector:
            if self._free_slots <= 0:
                return False  # every slot busy: a thread finishing a batch serves the queue next
            window = min(b.max_wait_ms / 1000.0, self._call_s)
            batch = self._queue.take_batch(b.max_batch, window, self.sessions.__len__, block=False)
            if not batch:
                return False
            self._free_slots -= 1
        try:
            self._run_batch(batch)
        finally:
            with self._collector:
                self._free_slots += 1
        return True

    def _reply_error(self, reply: Reply, exc: RemoteError) -> None:
        self.stats["errors"] += 1
        self.stats[f"error_{exc.code}"] += 1
        log.info("error reply", extra={"event": "error_reply", "code": exc.code, "detail": exc.message})
        reply.err(ErrorReply.from_exception(exc).encode())

    # ---------------------------------------------------------------- endpoints
    def _on_meta(self, payload: bytes, reply: Reply, t) -> None:
        reply.ok(self._meta_bytes)

    def _on_health(self, payload: bytes, reply: Reply, t) -> None:
        reply.ok(packb(self.health().to_wire()))

    def health(self) -> Health:
        n = sum(self._batch_sizes.values())
        mean = sum(k * v for k, v in self._batch_sizes.items()) / n if n else 0.0
        return Health(self.keys.server_id, "draining" if (self._draining or self._retiring) else "ok",
                      round(time.monotonic() - self._started, 3), len(self.sessions), len(self._queue),
                      int(self.stats["served"]), int(self.stats["errors"]), n, round(mean, 3))

    def _counts(self) -> dict:
        h = self.health()
        return {"served": h.served, "errors": h.errors, "batches": h.batches, "mean_batch": h.mean_batch,
                "evicted": self.sessions.evicted}

    def _on_reset(self, payload: bytes, reply: Reply, t) -> None:
        req = decode_message(payload, ResetRequest, self.config.limits)
        if req.event == "begin":
            if self._draining or self._retiring:
                raise Overloaded("server is draining (finishing its live episodes, taking no new ones); begin "
                                 "the episode on another replica")
            sess, replaced = self.sessions.begin(req.episode_id, req.task, req.seed, req.options)
            info = {"replaced": replaced, "server_id": self.keys.server_id}
            log.info("episode begin", extra={"event": "begin", "episode_id": req.episode_id, "task": req.task,
                                            "seed": req.seed, "replaced": replaced})
        else:
            sess = self.sessions.end(req.episode_id)
            info = sess.summary()
            log.info("episode end", extra={"event": "end", "episode_id": req.episode_id, **info})
        reply.ok(packb(ResetReply(req.episode_id, req.event, info).to_wire()))

    def _on_act(self, payload: bytes, reply: Reply, t_recv) -> None:
        req = decode_message(payload, ActRequest, self.config.limits)
        sess = self.sessions.get(req.episode_id)
        req.validate(self.policy.spec)
        if not self._queue.put(_Pending(reply, req, sess, t_recv)):
            raise Overloaded(f"{self._queue.capacity} act requests are already queued; retry with backoff or "
                             "add servers")

    # ---------------------------------------------------------------- batching
    def _worker(self) -> None:
        b = self.config.batching
        live = self.sessions.__len__
        while True:
            with self._collector:  # one idle worker at a time forms a batch
                window = min(b.max_wait_ms / 1000.0, self._call_s)
                batch = self._queue.take_batch(b.max_batch, window, live)
            if not batch:
                return
            self._run_batch(batch)

    def _run_batch(self, batch: list[_Pending]) -> None:
        t_start = time.perf_counter()
        handed: list[str] = []  # episodes whose deferred writes the writer completes (and marks done)
        try:
            for p in batch:
                p.session.lock.acquire()
                p.session.ctx.step = p.req.step
                p.session.ctx.request_options = p.req.options
                p.session.ctx.observed = p.req.observed
            ctxs = [p.session.ctx for p in batch]
            try:
                results: list = list(self.policy.act_batch([p.req.obs for p in batch], ctxs))
                if len(results) != len(batch):
                    raise RuntimeError(f"act_batch returned {len(results)} chunks for {len(batch)} observations")
            except Exception as exc:  # noqa: BLE001
                if len(batch) == 1:
                    results = [exc]
                else:  # isolate the culprit: run each request on its own
                    results = []
                    for p, c in zip(batch, ctxs):
                        try:
                            results.append(self.policy.act(p.req.obs, c))
                        except Exception as e:  # noqa: BLE001
                            results.append(e)
            t_end = time.perf_counter()
            self._call_s = 0.8 * self._call_s + 0.2 * (t_end - t_start)
            self._batch_sizes[len(batch)] += 1
            for p, res in zip(batch, results):
                self._answer(p, res, t_start, t_end, len(batch))
            if self._complete is not None:
                todo = [(p.req.episode_id, c) for p, c in zip(batch, ctxs) if self._has_pending(c)]
                if todo:
                    handed = [e for e, _ in todo]
                    self._writes.put(([c for _, c in todo], handed))
        finally:
            now = time.monotonic()
            for p in batch:
                p.session.last_used = now
                if p.session.lock.locked():
                    p.session.lock.release()
            self._queue.done(p.req.episode_id for p in batch if p.req.episode_id not in handed)

    def _writer(self) -> None:
        """Complete deferred writes at a lower CPU priority, then let the episodes' next requests be taken."""
        with contextlib.suppress(AttributeError, OSError):  # Linux: a thread's own nice value
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        while True:
            item = self._writes.get()
            if item is None:
                return
            ctxs, episodes = item
            try:
                self._complete(ctxs)
            except Exception:  # the episode's next request retries the write and reports it
                log.exception("deferred work failed", extra={"event": "deferred_error"})
            finally:
                self._queue.done(episodes)
                if self._zsession is not None and len(self._queue):
                    self._act_inbox.put(_KICK)  # act threads wait on their inbox, not on the queue

    def _answer(self, p: _Pending, res, t_start: float, t_end: float, batch_size: int) -> None:
        if isinstance(res, RemoteError):
            return self._reply_error(p.reply, res)
        if isinstance(res, Exception):
            log.error("backbone failed", exc_info=res, extra={"event": "backbone_error",
                                                              "episode_id": p.req.episode_id})
            return self._reply_error(p.reply, InternalError(
                f"the backbone raised {type(res).__name__} on this observation; see the server log"))
        actions = np.ascontiguousarray(res.actions, dtype=np.float32)
        spec = self.policy.spec
        if actions.shape != (spec.chunk_len, spec.action_dim) or not np.isfinite(actions).all():
            log.error("backbone returned a bad chunk", extra={"event": "bad_chunk", "shape": list(actions.shape)})
            return self._reply_error(p.reply, InternalError(
                f"the backbone returned an invalid chunk {actions.shape} (non-finite or not "
                f"({spec.chunk_len}, {spec.action_dim})); see the server log"))
        info = dict(res.info)
        memory = info.pop("memory", {}) or {}
        memory_ms = float(memory.get("memory_ms", 0.0)) if isinstance(memory, dict) else 0.0
        p.session.steps += 1
        now = time.perf_counter()
        timing = {"queue_ms": (t_start - p.t_recv) * 1e3, "infer_ms": (t_end - t_start) * 1e3,
                  "memory_ms": memory_ms, "total_ms": (now - p.t_recv) * 1e3}
        reply = ActReply(p.req.episode_id, p.req.step, actions, timing, memory, batch_size, info)
        self.stats["served"] += 1
        p.reply.ok(packb(reply.to_wire()))

    def _janitor(self) -> None:
        period = max(0.2, min(5.0, self.config.session_ttl_s / 4))
        while not self._stop.wait(period):
            for eid in self.sessions.evict_idle():
                log.info("episode evicted", extra={"event": "evict", "episode_id": eid,
                                                  "ttl_s": self.config.session_ttl_s})


def _honour_backbone_batching(config: ServerConfig, desc: dict) -> ServerConfig:
    """A backbone's ``describe()["batching"]["max_batch"]`` caps the configured ``max_batch``. The remote
    adapters declare 1: their batch is a fan-out of upstream requests that the server answers only when the
    slowest is in, so one slow upstream reply would hold its batch-mates (``meta.batching`` shows the cap)."""
    want = desc.get("batching") if isinstance(desc, dict) else None
    cap = want.get("max_batch") if isinstance(want, dict) else None
    if not isinstance(cap, int) or isinstance(cap, bool) or cap < 1 or cap >= config.batching.max_batch:
        return config
    log.info("the backbone caps max_batch", extra={"event": "max_batch_capped", "configured":
                                                    config.batching.max_batch, "max_batch": cap,
                                                    "reason": str(want.get("reason", ""))[:200]})
    return replace(config, batching=replace(config.batching, max_batch=cap))


def check_listen_endpoints(endpoints, allow_remote: bool = False) -> list[str]:
    """Refuse an all-interfaces listen endpoint unless ``allow_remote``; warn about every non-loopback one.

    A policy server executes whatever observations reach it, so it listens on loopback unless told otherwise.
    ``tcp/0.0.0.0:7447`` or ``tcp/[::]:7447`` (every interface, every network this host is on) raises
    ``ValueError`` without ``allow_remote`` (``dynamem serve --allow-remote``). Any endpoint that is not
    loopback (a host address, a host name other than ``localhost``, or an allowed wildcard) is logged as a
    warning at start-up, so an exposed server is visible in its log. Returns the non-loopback endpoints.
    """
    import ipaddress

    exposed = []
    for ep in endpoints:
        proto, _, rest = str(ep).partition("/")
        if proto.startswith("unixsock") or proto in ("unixpipe", "vsock"):
            continue  # not an IP network endpoint
        addr = rest.split("?", 1)[0].split("#", 1)[0]
        host = addr[1:addr.index("]")] if addr.startswith("[") and "]" in addr else addr.rsplit(":", 1)[0]
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            ip = None
        if host == "localhost" or (ip is not None and ip.is_loopback):
            continue
        wildcard = host in ("", "*") or (ip is not None and ip.is_unspecified)
        if wildcard and not allow_remote:
            raise ValueError(f"listen endpoint {ep!r} accepts connections on every network interface; pass "
                             f"--allow-remote to mean it (and use --zenoh-config with TLS and user/password), or "
                             f"listen on tcp/127.0.0.1:<port> or one host address")
        log.warning("listening on a non-loopback endpoint %s: any host that can reach it can drive this policy "
                    "(use TLS and user/password via --zenoh-config)", ep,
                    extra={"event": "exposed_endpoint", "endpoint": str(ep)})
        exposed.append(str(ep))
    return exposed
