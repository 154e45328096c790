"""Built-in backbones that run on a CPU with numpy only.

- ``builtin``: a deterministic function of the observation (proprio state + mean colour of each camera) through
  a tanh MLP with fixed random weights. Tests use it to check that every episode got the answer to its own
  observation; benchmarks turn its ``width``/``depth`` up to make it compute-bound (a matrix product per layer:
  real compute that batching amortises, unlike a sleep).
- ``noop``: returns a zero chunk without reading the observation: the floor for transport benchmarks.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence

import numpy as np
from dynamem.protocol import ActionChunk, ArraySpec, BasePolicy, EpisodeContext, PolicySpec
from dynamem.protocol.observation import IMAGE_KEYS, PROMPT_KEY, STATE_KEY

from . import flag_arg, register_backbone

SLEEP_KEY = "debug/sleep_ms"
_N_STATE = 8


class BuiltinPolicy(BasePolicy):
    """Deterministic tanh-MLP policy.

    features (15,) = [state[:8] zero-padded, mean RGB of image / 255, mean RGB of wrist image / 255, 1]
    hidden = tanh(features @ W0) then ``depth - 1`` more tanh(hidden @ Wi) layers of ``width``
    actions (H, D) float32 = tanh(hidden @ Wout).reshape(H, D)     (width 0: tanh(features @ Wout))

    ``act_batch`` stacks the batch into one matrix product per layer. ``allow_sleep`` lets a request ask for
    ``obs["debug/sleep_ms"]`` of extra latency (tests of head-of-line blocking; off by default).
    """

    def __init__(self, chunk_len: int = 10, action_dim: int = 7, width: int = 64, depth: int = 2,
                 seed: int = 0, allow_sleep: bool = False):
        if chunk_len < 1 or action_dim < 1 or width < 0 or depth < 0:
            raise ValueError("chunk_len and action_dim must be >= 1, width and depth >= 0")
        self._spec = PolicySpec(
            observation={
                STATE_KEY: ArraySpec((None,), "float32"),
                IMAGE_KEYS[0]: ArraySpec((None, None, 3), "uint8", required=False),
                IMAGE_KEYS[1]: ArraySpec((None, None, 3), "uint8", required=False),
                PROMPT_KEY: ArraySpec((), "str", required=False),
            },
            action_dim=action_dim,
            chunk_len=chunk_len,
        )
        rng = np.random.default_rng(seed)
        n_in = _N_STATE + 3 * len(IMAGE_KEYS) + 1
        dims = [n_in] + [width] * (depth if width else 0)
        self.layers = [(rng.standard_normal((a, b)) / np.sqrt(a)).astype(np.float32) for a, b in itertools.pairwise(dims)]
        self.w_out = (rng.standard_normal((dims[-1], chunk_len * action_dim)) / np.sqrt(dims[-1])).astype(np.float32)
        self.allow_sleep = bool(allow_sleep)
        self.width, self.depth, self.seed = width, depth, seed

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def describe(self) -> dict:
        return {"backbone": "builtin", "width": self.width, "depth": self.depth, "seed": self.seed}

    @staticmethod
    def features(obs: dict) -> np.ndarray:
        f = np.zeros(_N_STATE + 3 * len(IMAGE_KEYS) + 1, np.float32)
        state = np.asarray(obs[STATE_KEY], np.float32).ravel()[:_N_STATE]
        f[: state.size] = state
        for i, key in enumerate(IMAGE_KEYS):
            img = obs.get(key)
            if img is not None and img.size:
                f[_N_STATE + 3 * i: _N_STATE + 3 * i + 3] = img.reshape(-1, 3).mean(axis=0, dtype=np.float64) / 255.0
        f[-1] = 1.0
        return f

    def forward(self, x: np.ndarray) -> np.ndarray:
        """(B, 15) float32 -> (B, H, D) float32."""
        h = x
        for w in self.layers:
            h = np.tanh(h @ w)
        out = np.tanh(h @ self.w_out)
        return out.reshape(x.shape[0], self._spec.chunk_len, self._spec.action_dim).astype(np.float32, copy=False)

    def _maybe_sleep(self, obs_list: Sequence[dict]) -> None:
        if not self.allow_sleep:
            return
        ms = max((float(np.asarray(o.get(SLEEP_KEY, 0)).ravel()[0]) if SLEEP_KEY in o else 0.0) for o in obs_list)
        if ms > 0:
            time.sleep(min(ms, 5000.0) / 1000.0)

    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        self._maybe_sleep([obs])
        return ActionChunk(self.forward(self.features(obs)[None])[0])

    def act_batch(self, obs: Sequence[dict], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        self._maybe_sleep(obs)
        out = self.forward(np.stack([self.features(o) for o in obs]))
        return [ActionChunk(a) for a in out]


class NoopPolicy(BasePolicy):
    """Zero chunk, observation unread (transport floor for benchmarks)."""

    def __init__(self, chunk_len: int = 10, action_dim: int = 7):
        self._spec = PolicySpec(observation={}, action_dim=action_dim, chunk_len=chunk_len)
        self._zeros = np.zeros((chunk_len, action_dim), np.float32)

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def describe(self) -> dict:
        return {"backbone": "noop"}

    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        return ActionChunk(self._zeros)




@register_backbone("builtin")
def make_builtin(chunk_len=10, action_dim=7, width=64, depth=2, seed=0, allow_sleep=False):
    return BuiltinPolicy(int(chunk_len), int(action_dim), int(width), int(depth), int(seed), flag_arg(allow_sleep, "allow_sleep"))


@register_backbone("noop")
def make_noop(chunk_len=10, action_dim=7):
    return NoopPolicy(int(chunk_len), int(action_dim))
