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

Async mode (``lead`` >= 1, LeRobot-style async inference, openpi's "smooth chunks"): the next chunk is asked
for while the current one executes, so the sim does not wait for the server. The first chunk of an episode is
asked for at step 0 and used from step 0, as in sync mode; chunk k >= 1 is asked for at step
``k * replan - lead`` with that step's observation, in a background thread, and used for steps ``k * replan``
to ``(k + 1) * replan - 1`` from row ``lead`` on (its first ``lead`` rows are for steps the previous chunk
executed while the request was in flight). Step numbering is unchanged (``ctx.step`` is the control step of the
queried observation), and the observed list of a request holds the steps executed before it was sent, in
order (the steps executed while it was in flight go with the next one), so a server's memory still sees every
control step once, in order. At most one request is in flight; ``chunk_len >= replan + lead`` is required.
``waits`` / ``wait_s``: the steps on which the sim had to wait for a chunk (sync mode: every query step) and
how long in all; ``steps`` the steps executed. A failed background request raises on the step its chunk was
due; the next ``act`` then asks synchronously, with the failed request's steps again in its observed list.
"""

from __future__ import annotations

import threading
import time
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
    """``policy``: the inner BasePolicy (a PolicyClient or a local one); ``replan``: actions executed per chunk;
    ``lead``: 0 (sync) or the number of steps before a chunk is due at which it is asked for (async)."""

    def __init__(self, policy: BasePolicy, replan: int = 5, lead: int = 0):
        if replan < 1:
            raise ValueError(f"replan must be >= 1, got {replan}")
        if lead < 0 or (lead and lead >= replan):
            raise ValueError(f"lead must be 0 (sync) or 1..replan-1 (async), got {lead} with replan {replan}")
        self.policy = policy
        self.replan = int(replan)
        self.lead = int(lead)
        self.waits = 0
        self.wait_s = 0.0
        self.steps = 0
        self._inflight: _Inflight | None = None
        self._fresh = False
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
        """True when the last ``act`` returned the first action used from a newly received chunk (sync: the
        step that queried the inner policy)."""
        return self._fresh

    @property
    def step_keys(self) -> tuple[str, ...]:
        """The keys of each executed observation that reach the inner policy's memory (empty: no memory)."""
        if self._step_keys is None:
            self._step_keys = _memory_step_keys(self.policy)
        return self._step_keys

    def act(self, obs: Observation, ctx: EpisodeContext | None = None) -> ActionChunk:
        if self.lead and self._chunk is not None:
            return self._act_async(obs, ctx)
        if self._chunk is None or self._i >= min(self.replan, len(self._chunk.actions)):
            c = ctx if ctx is not None else self._context()
            c.step, c.observed = self.t, tuple(self._observed)
            t0 = time.perf_counter()
            try:
                chunk = self.policy.act(obs, c)
            finally:
                c.observed = ()
                self.waits += 1
                self.wait_s += time.perf_counter() - t0
            if self.lead and len(chunk.actions) < self.replan + self.lead:
                raise ValueError(f"async mode needs chunks of >= replan + lead = {self.replan + self.lead} "
                                 f"actions; the policy returned {len(chunk.actions)}")
            self._chunk, self._i = chunk, 0
            self._observed = []
            self.queries += 1
            return self._emit(fresh=True)
        self._keep(obs)
        return self._emit()

    def _keep(self, obs: Observation) -> None:
        keys = self.step_keys
        if keys:
            self._observed.append(ObservedStep(self.t, {k: obs[k] for k in keys if k in obs}))

    def _emit(self, fresh: bool = False) -> ActionChunk:
        assert self._chunk is not None
        if self._i >= len(self._chunk.actions):
            raise RuntimeError(f"step {self.t}: the chunk in use has no action left (chunk_len "
                               f"{len(self._chunk.actions)}, replan {self.replan}, lead {self.lead})")
        a = self._chunk.actions[self._i]
        self._i += 1
        self._fresh = fresh
        self.t += 1
        self.steps += 1
        return ActionChunk(a[None], self._chunk.info if self._fresh else {})

    def _act_async(self, obs: Observation, ctx: EpisodeContext | None) -> ActionChunk:
        """Async step: switch to the in-flight chunk when it is due, send the next request ``lead`` steps
        before the next chunk is due, else execute from the current chunk."""
        if self.t % self.replan == 0 and self._inflight is not None:
            req, self._inflight = self._inflight, None
            waited = not req.done.is_set()
            t0 = time.perf_counter()
            req.done.wait()
            if waited:
                self.waits += 1
                self.wait_s += time.perf_counter() - t0
            if req.error is not None:                  # ask again synchronously, with the unconsumed steps
                self._observed = [*req.observed, req.own, *self._observed]
                self._chunk = None
                raise req.error
            chunk = req.chunk
            assert chunk is not None
            if len(chunk.actions) < self.replan + self.lead:
                self._chunk = None
                raise ValueError(f"async mode needs chunks of >= replan + lead = {self.replan + self.lead} "
                                 f"actions; the policy returned {len(chunk.actions)}")
            self._chunk, self._i = chunk, self.t - req.step
            self.queries += 1
            self._keep(obs)
            return self._emit(fresh=True)
        if (self.t + self.lead) % self.replan == 0 and self._inflight is None:
            c = ctx if ctx is not None else self._context()
            own = ObservedStep(self.t, {k: obs[k] for k in self.step_keys if k in obs})
            self._inflight = _Inflight(self.policy, obs, c, self.t, tuple(self._observed), own)
            self._observed = []
            return self._emit()
        self._keep(obs)
        return self._emit()

    def _settle(self) -> None:
        """Wait for the request in flight (its chunk or error is dropped): before an episode changes."""
        if self._inflight is not None:
            self._inflight.done.wait()
            self._inflight = None

    def step(self, obs: Observation, ctx: EpisodeContext | None = None) -> np.ndarray[Any, Any]:
        action: np.ndarray[Any, Any] = self.act(obs, ctx).actions[0]
        return action

    def infer(self, obs: Observation) -> dict[str, Any]:
        return {"actions": self.step(obs)}

    def describe(self) -> dict[str, Any]:
        return {**self.policy.describe(), "broker": {"replan": self.replan}}

    # ------------------------------------------------------------------ episodes
    def _clear(self) -> None:
        self._settle()
        self._chunk, self._i, self.t, self._observed, self._fresh = None, 0, 0, [], False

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


class _Inflight:
    """One background request: ``policy.act(obs, ctx)`` with ``ctx.step`` = ``step`` and ``ctx.observed`` =
    ``observed``; ``done`` is set once ``chunk`` or ``error`` holds its outcome."""

    def __init__(self, policy: BasePolicy, obs: Observation, ctx: EpisodeContext, step: int,
                 observed: tuple[ObservedStep, ...], own: ObservedStep):
        self.step, self.observed, self.own = step, observed, own
        self.chunk: ActionChunk | None = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        # the sim may reuse its arrays while the request is encoded: send a snapshot
        snap = {k: np.array(v, copy=True) if isinstance(v, np.ndarray) else v for k, v in obs.items()}
        self._args = (policy, snap, ctx)
        threading.Thread(target=self._run, name="dynamem-broker-prefetch", daemon=True).start()

    def _run(self) -> None:
        policy, obs, ctx = self._args
        try:
            ctx.step, ctx.observed = self.step, self.observed
            self.chunk = policy.act(obs, ctx)
        except BaseException as exc:  # noqa: BLE001 - re-raised on the step the chunk was due
            self.error = exc
        finally:
            ctx.observed = ()
            self.done.set()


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
