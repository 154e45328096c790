"""The backbone contract every piece builds on (DynaMem thesis, ch. 3; docs/design.md).

``BasePolicy`` is implemented three ways: remotely by ``dynamem.client.PolicyClient``, locally by the server's
adapters (one per backbone), and by wrappers (DynaMem memory, the chunk broker) that hold another BasePolicy
and are BasePolicies themselves. Its core is small: ``spec``, ``act``, ``act_batch``, ``setup_episode``,
``release``, ``describe``. Device and train-mode handling belong to the adapters that run torch.

Per-episode state never lives on the policy object: a server hosts one backbone for many concurrent episodes.
It lives in an :class:`EpisodeContext` that the server creates on ``begin`` (and hands to ``setup_episode``)
and frees on ``end`` (or idle TTL, through ``release``); each layer keeps its own entry in ``ctx.state`` under
its own name (``ctx.state["dynamem"]`` ...).

Clients that open and close episodes on a server (``PolicyClient``, and the chunk broker in front of one) are
an :class:`EpisodeClient`: ``begin`` / ``end``, plus openpi's ``reset()`` (end the episode, begin the next).

Every control step reaches the memory: between two act requests a chunk broker executes buffered actions; the
observations of those steps travel with the next request as :class:`ObservedStep` entries
(``ctx.observed``), in order, before the step being acted on (``ctx.step``).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .errors import BadRequest

__all__ = [
    "ActionChunk",
    "ArraySpec",
    "BasePolicy",
    "EpisodeClient",
    "EpisodeContext",
    "Observation",
    "ObservedStep",
    "PolicySpec",
]

Observation = dict[str, Any]
"""A dict of named values: RGB images (H, W, 3) uint8, proprio state float32, ``prompt`` str, extra keys."""


@dataclass(frozen=True)
class ArraySpec:
    """One observation key. ``shape`` entries of ``None`` match any size; ``dtype`` is a numpy dtype name or
    ``"str"`` for text. Optional keys may be absent."""

    shape: tuple[int | None, ...] = ()
    dtype: str = "float32"
    required: bool = True

    def check(self, key: str, value: Any) -> None:
        if self.dtype == "str":
            if not isinstance(value, str):
                raise BadRequest(f"observation key {key!r} must be a str, got {type(value).__name__}")
            return
        if not isinstance(value, np.ndarray):
            raise BadRequest(f"observation key {key!r} must be an array of dtype {self.dtype} and shape "
                             f"{_fmt_shape(self.shape)}, got {type(value).__name__}")
        if value.dtype != np.dtype(self.dtype):
            raise BadRequest(f"observation key {key!r} has dtype {value.dtype}, expected {self.dtype}")
        if len(value.shape) != len(self.shape) or any(
            want is not None and want != got for want, got in zip(self.shape, value.shape)
        ):
            raise BadRequest(f"observation key {key!r} has shape {value.shape}, expected {_fmt_shape(self.shape)}")

    def to_wire(self) -> dict[str, Any]:
        return {"shape": [(-1 if s is None else s) for s in self.shape], "dtype": self.dtype,
                "required": self.required}

    @classmethod
    def from_wire(cls, m: Mapping[str, Any]) -> ArraySpec:
        return cls(tuple(None if s == -1 else int(s) for s in m["shape"]), str(m["dtype"]), bool(m["required"]))


def _fmt_shape(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


@dataclass(frozen=True)
class PolicySpec:
    """What a backbone takes and gives.

    - ``observation``: key -> ArraySpec; keys not listed are passed through unchecked.
    - ``action_dim`` D and ``chunk_len`` H: ``act`` returns an (H, D) float32 chunk.
    - ``control_hz``: the rate the chunk's actions are meant to be executed at.
    - ``memory``: how the backbone takes memory: ``"tokens"`` (projected prefix tokens + mask), ``"latents"``
      (raw encoder latents + mask; the backbone projects itself) or ``None`` (memory-unaware).
    - ``memory_token_dim``: the width of a memory token for ``"tokens"`` backbones.
    """

    observation: Mapping[str, ArraySpec] = field(default_factory=dict)
    action_dim: int = 7
    chunk_len: int = 10
    control_hz: float = 20.0
    memory: str | None = None
    memory_token_dim: int = 0

    def validate(self, obs: Any, *, partial: bool = False) -> None:
        """Raise :class:`BadRequest` naming the first key that does not fit. ``partial``: check only the keys
        present (an observed step carries just the keys the memory needs per step)."""
        if not isinstance(obs, dict):
            raise BadRequest(f"'obs' must be a map of named arrays, got {type(obs).__name__}")
        missing = [k for k, s in self.observation.items() if s.required and k not in obs]
        if missing and not partial:
            raise BadRequest(f"observation is missing required key(s) {missing}; the server's spec requires "
                             f"{sorted(k for k, s in self.observation.items() if s.required)}")
        for k, s in self.observation.items():
            if k in obs:
                s.check(k, obs[k])

    def check_actions(self, actions: np.ndarray[Any, Any]) -> None:
        if actions.shape != (self.chunk_len, self.action_dim) or actions.dtype != np.float32:
            raise ValueError(f"backbone returned actions {actions.dtype}{actions.shape}, spec says float32"
                             f"({self.chunk_len}, {self.action_dim})")

    def to_wire(self) -> dict[str, Any]:
        return {
            "observation": {k: v.to_wire() for k, v in self.observation.items()},
            "action_dim": self.action_dim,
            "chunk_len": self.chunk_len,
            "control_hz": self.control_hz,
            "memory": self.memory,
            "memory_token_dim": self.memory_token_dim,
        }

    @classmethod
    def from_wire(cls, m: Mapping[str, Any]) -> PolicySpec:
        return cls(
            observation={k: ArraySpec.from_wire(v) for k, v in m["observation"].items()},
            action_dim=int(m["action_dim"]),
            chunk_len=int(m["chunk_len"]),
            control_hz=float(m["control_hz"]),
            memory=m.get("memory"),
            memory_token_dim=int(m.get("memory_token_dim", 0)),
        )


@dataclass
class ActionChunk:
    """``actions``: (H, D) float32. ``info``: JSON-able extras that travel in the reply (e.g. ``info["memory"]``)."""

    actions: np.ndarray[Any, Any]
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = np.asarray(self.actions, dtype=np.float32)
        if a.ndim != 2:
            raise ValueError(f"an action chunk is (H, D); got shape {a.shape}")
        self.actions = a


@dataclass(frozen=True)
class ObservedStep:
    """One control step the client executed from a buffered chunk without asking the policy: its index and its
    observation (only the keys the memory needs per step, see ``describe()["memory"]["step_keys"]``)."""

    step: int
    obs: Observation


@dataclass
class EpisodeContext:
    """Per-episode state, created by the server on ``begin`` and dropped on ``end`` or eviction.

    ``state`` is a dict in which each layer (backbone adapter, DynaMem, ...) keeps its own entry under its own
    name. For the act request being served: ``request_options`` are its options (e.g. ``{"zero_memory":
    True}``); ``step`` is the control step index of its observation (-1: not known); ``observed`` are the steps
    executed since the previous act, in order, ending at ``step - 1`` (memory layers consume them before
    ``step``; other layers ignore them).
    """

    episode_id: str
    task: str | None = None
    seed: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)
    step: int = -1
    request_options: Mapping[str, Any] = field(default_factory=dict)
    observed: Sequence[ObservedStep] = ()


class BasePolicy(abc.ABC):
    """The one contract: ``act(obs) -> ActionChunk``.

    ``ctx`` is ``None`` when a policy is used outside a server (a plain eval loop); stateful policies then keep
    one implicit episode of their own.
    """

    @property
    @abc.abstractmethod
    def spec(self) -> PolicySpec: ...

    @abc.abstractmethod
    def act(self, obs: Observation, ctx: EpisodeContext | None = None) -> ActionChunk:
        """One observation -> one (H, D) float32 action chunk."""

    def act_batch(self, obs: Sequence[Observation], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        """Many episodes' observations at once. Default: a loop; batched backbones override it."""
        return [self.act(o, c) for o, c in zip(obs, ctxs)]

    def setup_episode(self, ctx: EpisodeContext) -> None:
        """Episode begin: set up this layer's entry in ``ctx.state``. Default: nothing."""

    def release(self, ctx: EpisodeContext) -> None:
        """Episode end or eviction: free what ``setup_episode`` set up. Default: nothing."""

    def describe(self) -> dict[str, Any]:
        """JSON-able description for ``meta`` (backbone name, fingerprint, memory config). ``"batching":
        {"max_batch": n}`` caps the server's batch size for this backbone (the remote adapters declare 1)."""
        return {"backbone": type(self).__name__}


@runtime_checkable
class EpisodeClient(Protocol):
    """Opens and closes episodes on a server: what ``PolicyClient`` (and a broker in front of one) adds to
    :class:`BasePolicy`."""

    def begin(self, episode_id: str | None = None, *, task: str | None = None, seed: int | None = None,
              options: Mapping[str, Any] | None = None) -> str:
        """Start an episode (the server creates its session); returns its id."""
        ...

    def end(self) -> dict[str, Any]:
        """End the current episode (the server frees its session); returns the server's episode summary."""
        ...
