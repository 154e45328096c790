"""``PolicyClient``: a remote :class:`~dynamem.protocol.BasePolicy` over a transport (Zenoh by default).

The thesis's four-line patch for an existing eval loop::

    policy = PolicyClient("scripted")                  # discover a server, read meta, check version
    policy.begin(task=task, seed=seed)                 # episode start  -> reset{begin}
    chunk = policy.act(obs)                            # every replan   -> act, (H, D) float32
    policy.end()                                       # episode end    -> reset{end}

openpi-style loops use the same object as an openpi-client policy: ``infer(obs) -> {"actions": (H, D)}`` and
``reset()`` (which forwards end + begin).

Failure mapping (every call has a timeout; the table is in dynamem.protocol.transport): an error reply becomes
its typed exception (``UnknownEpisode``, ``BadRequest``, ...); no reply while the server's liveliness token is
still there is ``RequestTimeout``; no reply and the token gone is ``ServerGone``, after which the episode is lost
(``EpisodeLost`` on the next act) and the next ``begin`` re-discovers a live server.

Replicas: several servers of one policy (``dynamem serve`` replicas, usually behind a ``dynamem router``) share
its key prefix. Each ``begin`` picks one of the servers that take new episodes (by liveliness token): the one
whose ``health`` reports the shortest act queue, then the fewest live episodes, ties broken by a random number
generator (``ClientConfig.pick_seed`` makes the sequence reproducible); every act and the end of that episode
go to it. A draining replica has withdrawn its discovery token, so it gets no new episodes while its live ones
finish; a ``begin`` it still refuses (``overloaded``) goes to the next replica. :meth:`PolicyClient.switch_server`
makes the next ``begin`` avoid the current server (a retry after an infrastructure failure). One client drives one
episode stream at a time (not thread-safe); many clients may share one Zenoh session (``session=``) or one
transport (``transport=``, e.g. :class:`~dynamem.client.InProcessTransport` for a server in this process).
"""

from __future__ import annotations

import logging
import math
import random
import time
import uuid
from collections.abc import Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Self, TypeVar

from dynamem.protocol import (
    DEFAULT_LIMITS,
    ActionChunk,
    ActReply,
    ActRequest,
    BasePolicy,
    EpisodeContext,
    EpisodeLost,
    Health,
    Limits,
    Meta,
    NoServerFound,
    Overloaded,
    PolicySpec,
    RemoteError,
    RequestTimeout,
    ResetReply,
    ResetRequest,
    ServerGone,
    ServerKeys,
    SpecMismatch,
    TooLarge,
    TransportError,
    decode_message,
    packb,
)
from dynamem.protocol.messages import FromWire
from dynamem.protocol.transport import DEFAULT_ENDPOINT, ZenohOptions

from .transport import Transport, ZenohTransport

if TYPE_CHECKING:
    import zenoh

__all__ = ["ClientConfig", "PolicyClient", "discover_servers"]

log = logging.getLogger("dynamem.client")
SUSPECT_S = 15.0  # a replica whose health timed out is picked only if no other is there, for this long
_M = TypeVar("_M")


@dataclass(frozen=True)
class ClientConfig:
    """``timeout_s``: per request. ``discover_timeout_s``: how long to wait for a server to appear.
    ``server_id``: pin one server instead of choosing among all servers of the policy.
    ``request_options``: sent with every act (e.g. ``{"zero_memory": True}`` for the zeroed arm).
    ``pick_seed``: seed of the tie-break between equally loaded replicas (None: random).
    ``health_timeout_s``: how long a replica's ``health`` may take when a ``begin`` compares replicas (one that
    does not answer in time is picked only if no other is there, for the next ``SUSPECT_S`` seconds)."""

    policy: str
    namespace: str = "default"
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(mode="client", connect=(DEFAULT_ENDPOINT,)))
    timeout_s: float = 10.0
    discover_timeout_s: float = 10.0
    server_id: str | None = None
    request_options: Mapping[str, Any] = field(default_factory=dict)
    limits: Limits = DEFAULT_LIMITS
    pick_seed: int | None = None
    health_timeout_s: float = 2.0


def discover_servers(session: zenoh.Session | Transport, namespace: str, policy: str | None,
                     timeout_s: float = 1.0) -> list[ServerKeys]:
    """Live servers (by liveliness token) of ``policy`` (or all policies) in ``namespace``, through a Zenoh
    session or a :class:`~dynamem.client.Transport`."""
    import zenoh

    if not isinstance(session, zenoh.Session):
        return session.discover(namespace, policy, timeout_s)
    t = ZenohTransport(session)
    try:
        return t.discover(namespace, policy, timeout_s)
    finally:
        t.close()


class PolicyClient(BasePolicy):
    """A remote policy. ``transport=``: reach servers through it (the caller closes it); ``session=``: through
    this Zenoh session (the caller closes it); neither: open a Zenoh session from ``config.zenoh``."""

    def __init__(self, policy: str | ClientConfig, *, session: zenoh.Session | None = None,
                 transport: Transport | None = None, expect: PolicySpec | None = None, **kwargs: Any):
        self.config = policy if isinstance(policy, ClientConfig) else ClientConfig(policy=policy, **kwargs)
        if transport is not None and session is not None:
            raise ValueError("give PolicyClient a session= or a transport=, not both")
        self._own_transport = transport is None
        self._t: Transport
        if transport is not None:
            self._t = transport
        elif session is not None:
            self._t = ZenohTransport(session, limits=self.config.limits)
        else:
            self._t = ZenohTransport.open(self.config.zenoh, limits=self.config.limits)
        self._expect = expect
        self._keys: ServerKeys | None = None
        self._meta: Meta | None = None
        try:
            self._t.watch(self.config.namespace, self.config.policy)
        except Exception:
            if self._own_transport:
                self._t.close()
            raise
        self.episode_id: str | None = None
        self.step = 0
        self._lost = False
        self._ended: str | None = None
        self._closed = False
        self._rng = random.Random(self.config.pick_seed if self.config.pick_seed is not None
                                  else uuid.uuid4().int)
        self._metas: dict[str, Meta] = {}   # by server token: a replica's meta is read once
        self._avoid: set[str] = set()       # server ids the next pick avoids if it can (switch_server)
        self._suspect: dict[str, float] = {}  # server id -> until when: its health did not answer in time
        self.episode_server_id: str | None = None
        """The server the current (or last) episode began on; kept after it is gone (for failure reports)."""

    # ---------------------------------------------------------------- discovery
    @property
    def transport(self) -> Transport:
        return self._t

    def _server_alive(self) -> bool:
        return self._keys is not None and self._t.alive(self._keys)

    def _discover(self, timeout_s: float | None) -> list[ServerKeys]:
        """Servers of the policy that take new episodes (waiting up to the discovery timeout for one)."""
        timeout = self.config.discover_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            servers = [k for k in self._t.discover(self.config.namespace, self.config.policy,
                                                   min(1.0, max(0.05, deadline - time.monotonic())))
                       if self.config.server_id in (None, k.server_id)]
            if servers:
                return servers
            if time.monotonic() >= deadline:
                pinned = f" with id {self.config.server_id!r}" if self.config.server_id else ""
                raise NoServerFound(
                    f"no live server of policy {self.config.policy!r}{pinned} in namespace "
                    f"{self.config.namespace!r} within {timeout:g} s (connect={list(self.config.zenoh.connect)}); "
                    "is `dynamem serve` running and reachable?")
            time.sleep(0.05)

    def _load(self, keys: ServerKeys) -> tuple[float, float]:
        """(act queue depth, live episodes) from a replica's ``health``; (inf, inf) if it does not answer."""
        try:
            h = decode_message(self._t.request(keys, "health", b"", self.config.health_timeout_s), Health,
                               self.config.limits)
        except (TransportError, RemoteError) as exc:
            log.debug("health of %s failed: %s", keys.server_id, exc)
            # a replica that does not answer (frozen, or cut off until Zenoh's lease expires) would cost every
            # begin its health timeout: leave it out of the picks for a while
            self._suspect[keys.server_id] = time.monotonic() + SUSPECT_S
            return (math.inf, math.inf)
        if h.status != "ok":
            return (math.inf, math.inf)
        return (float(h.queue_depth), float(h.episodes))

    def _pick(self, servers: list[ServerKeys], avoid: set[str], refused: AbstractSet[str] = frozenset()) -> ServerKeys:
        """The replica for the next episode: the shortest health queue, then the fewest live episodes, then the
        seeded tie-break; never one in ``refused``, one in ``avoid`` only if no other is there."""
        now = time.monotonic()
        left = [k for k in servers if k.server_id not in refused] or servers
        pool = [k for k in left if k.server_id not in avoid] or left
        pool = [k for k in pool if self._suspect.get(k.server_id, 0.0) <= now] or pool
        if len(pool) == 1:
            return pool[0]
        ranked = sorted((self._load(k), self._rng.random(), k.token, k) for k in pool)
        return ranked[0][3]

    def _use(self, keys: ServerKeys) -> Meta:
        """Make ``keys`` the current server: read (once) and check its meta."""
        if self._keys == keys and self._meta is not None:
            return self._meta
        self._keys, self._meta = keys, self._metas.get(keys.token)
        if self._meta is None:
            meta = self._request("meta", b"", Meta)
            first = next(iter(self._metas.values()), None)
            if first is not None and first.fingerprint != meta.fingerprint:
                log.warning("replica %s of policy %r serves fingerprint %s, replica %s serves %s: episodes "
                            "will differ by replica", keys.server_id, self.config.policy, meta.fingerprint,
                            first.server_id, first.fingerprint)
            self._metas[keys.token] = self._meta = meta
            if self._expect is not None:
                self._check_spec(meta.spec)
            log.info("connected", extra={"server_id": keys.server_id, "backbone": meta.backbone})
        return self._meta

    def connect(self, timeout_s: float | None = None) -> Meta:
        """Wait for a server of the policy that takes new episodes, pick one (the least loaded replica), read
        and check its meta. Returns the meta."""
        return self._use(self._pick(self._discover(timeout_s), self._avoid))  # the next begin clears avoid

    def switch_server(self) -> None:
        """Make the next ``begin`` pick a replica other than the current one if another is there (e.g. to retry
        an episode after an infrastructure failure on this one)."""
        if self._keys is not None:
            self._avoid.add(self._keys.server_id)
        self._keys, self._meta = None, None

    def _check_spec(self, spec: PolicySpec) -> None:
        e, keys = self._expect, self._keys
        assert e is not None and keys is not None  # called by connect() with both set
        if (spec.action_dim, spec.chunk_len) != (e.action_dim, e.chunk_len):
            raise SpecMismatch(f"server {keys.server_id} gives ({spec.chunk_len}, {spec.action_dim}) chunks; "
                               f"this client expects ({e.chunk_len}, {e.action_dim})")
        missing = [k for k, s in spec.observation.items() if s.required and k not in e.observation]
        if missing:
            raise SpecMismatch(f"server {keys.server_id} requires observation keys {missing} that this "
                               "client does not send")

    @property
    def meta(self) -> Meta:
        if self._meta is None:
            return self.connect()
        return self._meta

    @property
    def spec(self) -> PolicySpec:
        return self.meta.spec

    @property
    def server_id(self) -> str | None:
        return self._keys.server_id if self._keys else None

    # ---------------------------------------------------------------- requests
    def _request(self, endpoint: str, payload: bytes, cls: FromWire[_M], timeout_s: float | None = None) -> _M:
        if self._closed:
            raise RuntimeError("this PolicyClient is closed")
        if self._keys is None:
            self.connect()
        keys = self._keys
        assert keys is not None  # connect() set it or raised
        if len(payload) > self.config.limits.max_payload_bytes:
            raise TooLarge(f"request is {len(payload)} bytes, over the client limit of "
                           f"{self.config.limits.max_payload_bytes}")
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        try:
            raw = self._t.request(keys, endpoint, payload, timeout)
        except ServerGone:
            self._metas.pop(keys.token, None)
            self._keys, self._meta = None, None
            raise
        except RequestTimeout:
            self._suspect[keys.server_id] = time.monotonic() + SUSPECT_S  # see _load
            raise
        msg: _M = decode_message(raw, cls, self.config.limits)
        return msg

    def health(self) -> Health:
        return self._request("health", b"", Health)

    def begin(self, episode_id: str | None = None, *, task: str | None = None, seed: int | None = None,
              options: Mapping[str, Any] | None = None) -> str:
        """Start an episode on a server (creates its session: memory bank, detector, ...). Returns its id.

        Picks the replica for this episode (see the module docstring); a replica that refuses the begin
        (``overloaded``: draining or full) or is gone by then is skipped for the next one, at most once each."""
        eid = episode_id or uuid.uuid4().hex
        req = packb(ResetRequest(eid, "begin", task, seed, dict(options or {})).to_wire())
        avoid, self._avoid = set(self._avoid), set()
        if self._keys is not None and not self._server_alive():
            avoid.add(self._keys.server_id)
        refused: set[str] = set()
        while True:
            servers = self._discover(None)
            keys = self._pick(servers, avoid, refused)
            try:
                self._use(keys)
                self._request("reset", req, ResetReply)
                break
            except (Overloaded, ServerGone):
                refused.add(keys.server_id)
                if not [k for k in servers if k.server_id not in refused]:
                    raise
                log.info("replica %s refused the begin or is gone; trying another", keys.server_id)
        self.episode_id, self.step, self._lost, self._ended = eid, 0, False, None
        self.episode_server_id = keys.server_id
        return eid

    def end(self) -> dict[str, Any]:
        """End the current episode (frees the server-side session). Returns the server's episode summary."""
        if self.episode_id is None:
            return {}
        eid, self.episode_id, self._ended = self.episode_id, None, self.episode_id
        if self._lost:
            return {}
        rep = self._request("reset", packb(ResetRequest(eid, "end").to_wire()), ResetReply)
        return dict(rep.info)

    def act(self, obs: Mapping[str, Any], ctx: EpisodeContext | None = None, *,
            options: Mapping[str, Any] | None = None) -> ActionChunk:
        """One observation -> (H, D) float32 chunk. ``info`` holds timing, memory, batch size, rtt_ms.

        ``ctx`` (from a chunk broker): ``ctx.step`` is the control step index of ``obs`` (else the client counts
        one step per act) and ``ctx.observed`` the executed steps since the previous act, sent with this request
        so that the server's memory sees every control step."""
        if self.episode_id is None:
            if self._lost:
                raise EpisodeLost("the server holding this episode went away; call begin() for a new episode")
            if self._ended is None:
                self.begin()  # openpi-style loops never call begin
        eid = self.episode_id or self._ended  # after end(): the server answers unknown_episode
        assert eid is not None  # begin() above set episode_id, or an ended episode's id is kept
        opts = dict(self.config.request_options)
        if options:
            opts.update(options)
        step = ctx.step if ctx is not None and ctx.step >= 0 else self.step
        observed = tuple(ctx.observed) if ctx is not None else ()
        payload = packb(ActRequest(eid, step, dict(obs), opts, observed).to_wire())
        t0 = time.perf_counter()
        try:
            rep: ActReply = self._request("act", payload, ActReply)
        except ServerGone:
            self._lost, self.episode_id = True, None
            raise
        rtt = (time.perf_counter() - t0) * 1e3
        self.step = step + 1
        return ActionChunk(rep.actions, {"timing": {**rep.timing, "rtt_ms": rtt}, "memory": dict(rep.memory),
                                         "batch_size": rep.batch_size, "server_id": self.server_id, **rep.info})

    # ---------------------------------------------------------------- openpi-client face
    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        chunk = self.act(obs)
        return {"actions": chunk.actions, "server_timing": chunk.info.get("timing", {}),
                "memory": chunk.info.get("memory", {})}

    def reset(self, ctx: EpisodeContext | None = None, **begin_kwargs: Any) -> None:
        """openpi semantics: end the current episode (if any) and begin a new one."""
        if self.episode_id is not None:
            try:
                self.end()
            except RemoteError:
                pass
        self.begin(**begin_kwargs)

    def get_server_metadata(self) -> dict[str, Any]:
        wire: dict[str, Any] = self.meta.to_wire()
        return wire

    # ---------------------------------------------------------------- lifecycle
    def close(self, end_episode: bool = True) -> None:
        """End the current episode (if any); close the transport unless the caller gave it (``transport=``)."""
        if self._closed:
            return
        try:
            if end_episode and self.episode_id is not None and not self._lost and self._server_alive():
                self.end()
        except Exception as exc:  # noqa: BLE001 - closing anyway
            log.debug("episode end on close failed: %s", exc)
        self._closed = True
        if self._own_transport:
            self._t.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        return {"backbone": "remote", "server_id": self.server_id, "policy": self.config.policy}
