"""``ActionChunkBroker``: execute the first ``replan`` actions of each chunk, then ask again.

A BasePolicy wrapping a BasePolicy (openpi-client's shape): ``act`` returns a (1, D) chunk holding the next
action; ``step(obs)`` returns it as (D,); ``infer(obs)`` returns ``{"actions": (D,)}`` for openpi-style loops.
The inner policy is queried on steps 0, replan, 2*replan, ... so a server sees one request per ``replan`` steps.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dynamem.protocol import ActionChunk, BasePolicy, EpisodeContext, PolicySpec

__all__ = ["ActionChunkBroker"]


class ActionChunkBroker(BasePolicy):
    def __init__(self, policy: BasePolicy, replan: int = 5):
        if replan < 1:
            raise ValueError(f"replan must be >= 1, got {replan}")
        self.policy = policy
        self.replan = int(replan)
        self._chunk: ActionChunk | None = None
        self._i = 0
        self.queries = 0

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

    def act(self, obs, ctx: EpisodeContext | None = None) -> ActionChunk:
        if self._chunk is None or self._i >= min(self.replan, len(self._chunk.actions)):
            self._chunk = self.policy.act(obs, ctx)
            self._i = 0
            self.queries += 1
        a = self._chunk.actions[self._i]
        self._i += 1
        return ActionChunk(a[None], self._chunk.info if self._i == 1 else {})

    def step(self, obs, ctx: EpisodeContext | None = None) -> np.ndarray:
        return self.act(obs, ctx).actions[0]

    def infer(self, obs) -> dict:
        return {"actions": self.step(obs)}

    def begin(self, *args, **kwargs):
        """Episode start: drop the buffered chunk, forward to the inner policy (a PolicyClient)."""
        self._chunk, self._i = None, 0
        return self.policy.begin(*args, **kwargs)

    def end(self):
        self._chunk, self._i = None, 0
        return self.policy.end()

    def reset(self, ctx: EpisodeContext | None = None, **kwargs) -> None:
        self._chunk, self._i = None, 0
        self.policy.reset(ctx, **kwargs)
