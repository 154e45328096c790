"""Wire messages: frozen dataclasses with validation, each a msgpack map carrying the protocol version ``v``.

=========  =====================================================================================================
endpoint   request -> reply
=========  =====================================================================================================
meta       (empty)                             -> :class:`Meta`
act        :class:`ActRequest`                 -> :class:`ActReply`
reset      :class:`ResetRequest` (begin/end)   -> :class:`ResetReply`
health     (empty)                             -> :class:`Health`
any        ...                                 -> :class:`ErrorReply` (sent with Zenoh ``reply_err``)
=========  =====================================================================================================

``from_wire`` checks the version first (a mismatch is a ``version_mismatch`` error naming both versions), then
the keys and their types, raising :class:`BadRequest` that names the field to fix.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, TypeVar

import numpy as np

from .codec import DEFAULT_LIMITS, Limits, packb, unpackb
from .errors import BadRequest, RemoteError, VersionMismatch, error_from_code
from .policy import ObservedStep, PolicySpec

__all__ = [
    "MAX_OBSERVED_STEPS",
    "PROTOCOL_VERSION",
    "ActReply",
    "ActRequest",
    "ErrorReply",
    "FromWire",
    "Health",
    "Meta",
    "ResetReply",
    "ResetRequest",
    "check_version",
    "decode_message",
]

PROTOCOL_VERSION = 1

MAX_OBSERVED_STEPS = 256
"""At most this many observed steps ride on one act request (a chunk broker sends fewer than a chunk's length)."""

_Types = type | tuple[type, ...]


def check_version(m: Any, what: str) -> Mapping[str, Any]:
    if not isinstance(m, dict):
        raise BadRequest(f"{what} must be a msgpack map, got {type(m).__name__}")
    v = m.get("v")
    if v != PROTOCOL_VERSION:
        raise VersionMismatch(
            f"{what} speaks protocol version {v!r}; this side speaks {PROTOCOL_VERSION}. "
            "Install matching dynamem versions on client and server.",
            details={"got": v, "expected": PROTOCOL_VERSION},
        )
    return m


def _get(m: Mapping[str, Any], key: str, types: _Types, what: str, default: Any = ...,
         allow_none: bool = False) -> Any:
    if key not in m:
        if default is ...:
            raise BadRequest(f"{what} is missing key {key!r}")
        return default
    val = m[key]
    if val is None and allow_none:
        return None
    if isinstance(val, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise BadRequest(f"{what} key {key!r} must be {_tname(types)}, got bool")
    if not isinstance(val, types):
        raise BadRequest(f"{what} key {key!r} must be {_tname(types)}, got {type(val).__name__}")
    return val


def _tname(types: _Types) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    return " or ".join(t.__name__ for t in ts)


def _episode_id(m: Mapping[str, Any], what: str) -> str:
    eid: str = _get(m, "episode_id", str, what)
    if not eid or len(eid) > 256:
        raise BadRequest(f"{what} 'episode_id' must be a non-empty string of at most 256 characters")
    return eid


@dataclass(frozen=True)
class Meta:
    server_id: str
    policy: str
    backbone: str
    spec: PolicySpec
    memory: Mapping[str, Any] = field(default_factory=dict)
    fingerprint: str = ""
    batching: Mapping[str, Any] = field(default_factory=dict)
    limits: Mapping[str, Any] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {"v": PROTOCOL_VERSION, "server_id": self.server_id, "policy": self.policy,
                "backbone": self.backbone, "spec": self.spec.to_wire(), "memory": dict(self.memory),
                "fingerprint": self.fingerprint, "batching": dict(self.batching), "limits": dict(self.limits)}

    @classmethod
    def from_wire(cls, m: Any) -> Meta:
        m = check_version(m, "meta")
        try:
            spec = PolicySpec.from_wire(m["spec"])
        except (KeyError, TypeError, ValueError) as exc:
            raise BadRequest(f"meta has a malformed spec ({exc})") from None
        return cls(_get(m, "server_id", str, "meta"), _get(m, "policy", str, "meta"),
                   _get(m, "backbone", str, "meta"), spec, _get(m, "memory", dict, "meta", {}),
                   _get(m, "fingerprint", str, "meta", ""), _get(m, "batching", dict, "meta", {}),
                   _get(m, "limits", dict, "meta", {}))


def _obs_map(obs: Any, what: str) -> dict[str, Any]:
    if not isinstance(obs, dict):
        raise BadRequest(f"{what} must be a map of named arrays, got {type(obs).__name__}")
    for k in obs:
        if not isinstance(k, str):
            raise BadRequest(f"{what}: observation keys must be strings, got {k!r}")
    return obs


def _observed(m: Mapping[str, Any], step: int) -> tuple[ObservedStep, ...]:
    raw = _get(m, "observed", list, "act request", [])
    if len(raw) > MAX_OBSERVED_STEPS:
        raise BadRequest(f"act request carries {len(raw)} observed steps, over the limit of {MAX_OBSERVED_STEPS}; "
                         "send an act request at least once per chunk")
    out = []
    for i, entry in enumerate(raw):
        what = f"act request observed[{i}]"
        if not isinstance(entry, dict):
            raise BadRequest(f"{what} must be a map {{'step': int, 'obs': map}}, got {type(entry).__name__}")
        s = int(_get(entry, "step", (int, np.integer), what))
        want = step - len(raw) + i
        if s != want:
            raise BadRequest(f"{what} has step {s}, expected {want}: observed steps are consecutive and end at the "
                             f"request's step - 1 ({step - 1})")
        out.append(ObservedStep(s, _obs_map(_get(entry, "obs", dict, what), what)))
    return tuple(out)


@dataclass(frozen=True)
class ActRequest:
    """``obs``: dict of named arrays; ``step``: the control step index of ``obs``; ``options``: per-request
    switches, e.g. ``{"zero_memory": True}``; ``observed``: the steps executed since the previous act (a chunk
    broker's buffered actions), consecutive and ending at ``step - 1``, each with the per-step keys the server's
    memory asks for (``meta.memory["step_keys"]``). On the wire ``observed`` is ``[{"step", "obs"}, ...]`` and is
    left out when empty, so a request without it is byte-identical to one from a client that predates it."""

    episode_id: str
    step: int
    obs: Mapping[str, Any]
    options: Mapping[str, Any] = field(default_factory=dict)
    observed: Sequence[ObservedStep] = ()

    def to_wire(self) -> dict[str, Any]:
        m: dict[str, Any] = {"v": PROTOCOL_VERSION, "episode_id": self.episode_id, "step": int(self.step),
                             "obs": dict(self.obs), "options": dict(self.options)}
        if self.observed:
            m["observed"] = [{"step": int(o.step), "obs": dict(o.obs)} for o in self.observed]
        return m

    def validate(self, spec: PolicySpec) -> None:
        """Check ``obs`` and every observed step against the server's spec (an observed step holds only some
        keys: those present must fit), and that no more steps were observed than one chunk holds."""
        spec.validate(self.obs)
        bound = max(spec.chunk_len, 1)
        if len(self.observed) > bound:
            raise BadRequest(f"act request carries {len(self.observed)} observed steps; this server's chunks are "
                             f"{spec.chunk_len} actions long, so at most {bound} steps run between two acts: send "
                             "an act request at least once per chunk")
        for o in self.observed:
            try:
                spec.validate(o.obs, partial=True)
            except BadRequest as exc:
                raise BadRequest(f"observed step {o.step}: {exc.message}") from None

    @classmethod
    def from_wire(cls, m: Any) -> ActRequest:
        m = check_version(m, "act request")
        step = int(_get(m, "step", (int, np.integer), "act request"))
        obs = _obs_map(_get(m, "obs", dict, "act request"), "act request 'obs'")
        return cls(_episode_id(m, "act request"), step, obs, _get(m, "options", dict, "act request", {}),
                   _observed(m, step))


@dataclass(frozen=True)
class ActReply:
    """``actions``: (H, D) float32. ``timing``: queue_ms, infer_ms, memory_ms, total_ms. ``memory``: slots used,
    anchor fired this step, last anchor step (empty without memory). ``batch_size``: how many requests shared
    the backbone call."""

    episode_id: str
    step: int
    actions: np.ndarray[Any, Any]
    timing: Mapping[str, float] = field(default_factory=dict)
    memory: Mapping[str, Any] = field(default_factory=dict)
    batch_size: int = 1
    info: Mapping[str, Any] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {"v": PROTOCOL_VERSION, "episode_id": self.episode_id, "step": self.step, "actions": self.actions,
                "timing": dict(self.timing), "memory": dict(self.memory), "batch_size": self.batch_size,
                "info": dict(self.info)}

    @classmethod
    def from_wire(cls, m: Any) -> ActReply:
        m = check_version(m, "act reply")
        actions = _get(m, "actions", np.ndarray, "act reply")
        if actions.ndim != 2 or actions.dtype != np.float32:
            raise BadRequest(f"act reply actions must be (H, D) float32, got {actions.dtype}{actions.shape}")
        return cls(_get(m, "episode_id", str, "act reply"), int(_get(m, "step", int, "act reply")), actions,
                   _get(m, "timing", dict, "act reply", {}), _get(m, "memory", dict, "act reply", {}),
                   int(_get(m, "batch_size", int, "act reply", 1)), _get(m, "info", dict, "act reply", {}))


@dataclass(frozen=True)
class ResetRequest:
    """Episode boundary: ``begin`` creates the server-side session, ``end`` frees it."""

    episode_id: str
    event: str
    task: str | None = None
    seed: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    EVENTS: ClassVar[tuple[str, ...]] = ("begin", "end")

    def __post_init__(self) -> None:
        if self.event not in self.EVENTS:
            raise BadRequest(f"reset 'event' must be one of {self.EVENTS}, got {self.event!r}")

    def to_wire(self) -> dict[str, Any]:
        return {"v": PROTOCOL_VERSION, "episode_id": self.episode_id, "event": self.event, "task": self.task,
                "seed": self.seed, "options": dict(self.options)}

    @classmethod
    def from_wire(cls, m: Any) -> ResetRequest:
        m = check_version(m, "reset request")
        seed = _get(m, "seed", int, "reset request", None, allow_none=True)
        return cls(_episode_id(m, "reset request"), _get(m, "event", str, "reset request"),
                   _get(m, "task", str, "reset request", None, allow_none=True), seed,
                   _get(m, "options", dict, "reset request", {}))


@dataclass(frozen=True)
class ResetReply:
    episode_id: str
    event: str
    info: Mapping[str, Any] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {"v": PROTOCOL_VERSION, "episode_id": self.episode_id, "event": self.event, "info": dict(self.info)}

    @classmethod
    def from_wire(cls, m: Any) -> ResetReply:
        m = check_version(m, "reset reply")
        return cls(_get(m, "episode_id", str, "reset reply"), _get(m, "event", str, "reset reply"),
                   _get(m, "info", dict, "reset reply", {}))


@dataclass(frozen=True)
class Health:
    server_id: str
    status: str  # "ok" | "draining"
    uptime_s: float
    episodes: int
    queue_depth: int
    served: int
    errors: int
    batches: int = 0
    mean_batch: float = 0.0

    def to_wire(self) -> dict[str, Any]:
        return {"v": PROTOCOL_VERSION, **{k: getattr(self, k) for k in self.__dataclass_fields__}}

    @classmethod
    def from_wire(cls, m: Any) -> Health:
        m = check_version(m, "health")
        try:
            return cls(**{k: m[k] for k in cls.__dataclass_fields__})
        except KeyError as exc:
            raise BadRequest(f"health reply is missing {exc}") from None


@dataclass(frozen=True)
class ErrorReply:
    code: str
    message: str
    details: Mapping[str, Any] = field(default_factory=dict)

    def to_wire(self) -> dict[str, Any]:
        return {"v": PROTOCOL_VERSION, "code": self.code, "message": self.message, "details": dict(self.details)}

    @classmethod
    def from_exception(cls, exc: RemoteError) -> ErrorReply:
        """The reply for ``exc``, bounded: messages quote the client's input (a key, an event name, a version),
        so the message is cut at ``MAX_ERROR_MESSAGE`` characters and each detail must be a scalar or a short
        string (anything else is replaced by its type name): an error reply never echoes a payload back."""
        message = exc.message
        if len(message) > MAX_ERROR_MESSAGE:
            message = message[: MAX_ERROR_MESSAGE - 1] + "…"
        return cls(exc.code, message, {str(k)[:64]: _bounded_detail(v) for k, v in exc.details.items()})

    def to_exception(self) -> RemoteError:
        return error_from_code(self.code, self.message, dict(self.details))

    @classmethod
    def from_wire(cls, m: Any) -> ErrorReply:
        # Error replies are read even across versions, so a version_mismatch error is itself readable.
        if not isinstance(m, dict) or "code" not in m:
            raise BadRequest("error reply is not a map with a 'code'")
        return cls(str(m["code"]), str(m.get("message", "")), m.get("details") or {})

    def encode(self) -> bytes:
        return packb(self.to_wire())


_T = TypeVar("_T")
_T_co = TypeVar("_T_co", covariant=True)


class FromWire(Protocol[_T_co]):
    """A message class: ``from_wire(map) -> message``."""

    def from_wire(self, m: Any, /) -> _T_co: ...


MAX_ERROR_MESSAGE = 1000
"""Longest ``message`` of an error reply, in characters."""


def _bounded_detail(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if isinstance(value, str):
        return value if len(value) <= 200 else value[:199] + "…"
    return f"<{type(value).__name__}>"


def decode_message(data: bytes | bytearray | memoryview, cls: FromWire[_T], limits: Limits = DEFAULT_LIMITS) -> _T:
    """bytes -> message dataclass, raising typed errors (BadRequest / TooLarge / VersionMismatch)."""
    return cls.from_wire(unpackb(data, limits))
