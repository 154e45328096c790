"""``ActionChunkBroker``: execute the first ``replan`` actions of each chunk, then ask again.

A BasePolicy wrapping a BasePolicy (openpi-client's shape): ``act`` returns a (1, D) chunk holding the next
action; ``step(obs)`` returns it as (D,); ``infer(obs)`` returns ``{"actions": (D,)}`` for openpi-style loops.
The inner policy is queried on steps 0, replan, 2*replan, ... so a server sees one request per ``replan`` steps.

Every control step still reaches the memory. When the inner policy keeps memory (its ``memory`` description
names ``step_keys``: ``PolicyClient.meta.memory`` for a server, ``describe()["memory"]`` for a local DynaMem),
the broker keeps those keys of each observation it answered from the buffered chunk and hands them to the next
query as ``ctx.observed`` (:class:`~dynamem.protocol.ObservedStep`, in order), with ``ctx.step`` the control step
index of the queried observation. A PolicyClient sends them with that act request; a local DynaMem consumes
them before the queried step. An inner policy without memory gets none. A failed query keeps them, so the
caller may retry the same step.

Episodes: ``begin`` / ``end`` (and openpi's ``reset()``, end then begin) go to the inner policy when it is an
:class:`~dynamem.protocol.EpisodeClient` (a PolicyClient); for a local policy the broker sets up a fresh
:class:`~dynamem.protocol.EpisodeContext` itself. Begin each episode through the broker (or use a new broker),
so its step count starts at 0 with the server's.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
from dynamem.protocol.policy import (
    ActionChunk,
    BasePolicy,
    EpisodeClient,
    EpisodeContext,
    Observation,
    ObservedStep,
    PolicySpec,
)

__all__ = ["ActionChunkBroker"]


class ActionChunkBroker(BasePolicy):
    """``policy``: the inner BasePolicy (a PolicyClient or a local one); ``replan``: actions executed per chunk."""

    def __init__(self, policy: BasePolicy, replan: int = 5):
        if replan < 1:
            raise ValueError(f"replan must be >= 1, got {replan}")
        self.policy = policy
        self.replan = int(replan)
        self._chunk: ActionChunk | None = None
        self._i = 0
        self.queries = 0
        self.t = 0
        """The control step index of the next ``act``."""
        self._observed: list[ObservedStep] = []
        self._step_keys: tuple[str, ...] | None = None
        self._ctx: EpisodeContext | None = None

    @property
    def spec(self) -> PolicySpec:
        return replace(self.policy.spec, chunk_len=1)

    @property
    def last_chunk(self) -> ActionChunk | None:
        """The chunk the current action comes from (its ``info`` has the server timing)."""
        return self._chunk

    @property
    def fresh(self) -> bool:
        """True when the last ``act`` queried the inner policy."""
        return self._i == 1

    @property
    def step_keys(self) -> tuple[str, ...]:
        """The keys of each executed observation that reach the inner policy's memory (empty: no memory)."""
        if self._step_keys is None:
            self._step_keys = _memory_step_keys(self.policy)
        return self._step_keys

    def act(self, obs: Observation, ctx: EpisodeContext | None = None) -> ActionChunk:
        if self._chunk is None or self._i >= min(self.replan, len(self._chunk.actions)):
            c = ctx if ctx is not None else self._context()
            c.step, c.observed = self.t, tuple(self._observed)
            try:
                chunk = self.policy.act(obs, c)
            finally:
                c.observed = ()
            self._chunk, self._i = chunk, 0
            self._observed = []
            self.queries += 1
        else:
            keys = self.step_keys
            if keys:
                self._observed.append(ObservedStep(self.t, {k: obs[k] for k in keys if k in obs}))
        a = self._chunk.actions[self._i]
        self._i += 1
        self.t += 1
        return ActionChunk(a[None], self._chunk.info if self._i == 1 else {})

    def step(self, obs: Observation, ctx: EpisodeContext | None = None) -> np.ndarray[Any, Any]:
        action: np.ndarray[Any, Any] = self.act(obs, ctx).actions[0]
        return action

    def infer(self, obs: Observation) -> dict[str, Any]:
        return {"actions": self.step(obs)}

    def describe(self) -> dict[str, Any]:
        return {**self.policy.describe(), "broker": {"replan": self.replan}}

    # ------------------------------------------------------------------ episodes
    def _clear(self) -> None:
        self._chunk, self._i, self.t, self._observed = None, 0, 0, []

    def _context(self) -> EpisodeContext:
        if self._ctx is None:
            self._ctx = EpisodeContext(f"local-{uuid.uuid4().hex[:12]}")
        return self._ctx

    def begin(self, episode_id: str | None = None, *, task: str | None = None, seed: int | None = None,
              options: Mapping[str, Any] | None = None) -> str:
        """Episode start: drop the buffered chunk and the step count; begin on the inner EpisodeClient, or set
        up a fresh local episode for a local policy. Returns the episode id."""
        self._clear()
        self._step_keys = None                        # a re-discovered server may keep different memory
        if isinstance(self.policy, EpisodeClient):
            self._ctx = None
            return self.policy.begin(episode_id, task=task, seed=seed, options=options)
        if self._ctx is not None:
            self.policy.release(self._ctx)
        self._ctx = EpisodeContext(episode_id or f"local-{uuid.uuid4().hex[:12]}", task=task, seed=seed,
                                   options=dict(options or {}))
        self.policy.setup_episode(self._ctx)
        return self._ctx.episode_id

    def end(self) -> dict[str, Any]:
        """Episode end: on the inner EpisodeClient (returns the server's summary), or release the local one."""
        self._clear()
        if isinstance(self.policy, EpisodeClient):
            return self.policy.end()
        if self._ctx is not None:
            self.policy.release(self._ctx)
            self._ctx = None
        return {}

    def reset(self, **begin_kwargs: Any) -> None:
        """openpi semantics: end the current episode (if any) and begin a new one."""
        if isinstance(self.policy, EpisodeClient):
            self._clear()
            reset = getattr(self.policy, "reset", None)
            if callable(reset):
                reset(**begin_kwargs)
                self._step_keys = None
                return
        self.end()
        self.begin(**begin_kwargs)


def _memory_step_keys(policy: BasePolicy) -> tuple[str, ...]:
    """``step_keys`` of the memory description: a server's ``meta.memory`` (PolicyClient) or ``describe()``."""
    meta = getattr(policy, "meta", None)
    memory = getattr(meta, "memory", None)
    if not isinstance(memory, Mapping):
        memory = policy.describe().get("memory")
    keys = memory.get("step_keys") if isinstance(memory, Mapping) else None
    if not isinstance(keys, (list, tuple)):
        return ()
    return tuple(str(k) for k in keys)
