"""What a policy reads at every step, and the per-step labels training needs: the one definition of both.

The read contract (docs/memory.md, "What the backbone gets"): a ``spec.memory == "latents"`` backbone receives, for
every bank type, ``memory/latents`` (S, *entry) float32, ``memory/mask`` (S,) bool, ``memory/times`` (S,) float32
(control steps) and ``memory/bank_ids`` (S,) int16 (0 for single banks). :func:`latents_obs` is the one function
that builds them from a :class:`~dynamem.memory.banks.BankRead`; the DynaMem middleware calls it when it serves a
request, and the training side calls it through :meth:`EpisodeReads.obs_at`, so the two cannot drift.

The offline cache (:mod:`dynamem.memory.cache`) stores the bank's *state* after every write. A policy does not
read the state; it reads ``bank.read()`` (for the multi-bank: deduplicated, chronologically sorted, with times and
bank ids). :func:`episode_reads` replays the cached writes through the bank class the config names, so every read
comes from the bank's own read function, and checks the replayed state against the cached state byte for byte at
every version (a cache built with another config or library build is refused instead of silently training on a
different memory).

Per-step labels for auxiliary losses (:func:`step_labels`, :func:`past_actions`): what is known *before* the
action of step t is chosen — the stages completed so far and the progress fraction (from the demo's ``stage`` and
``stage_flags``), and the actions executed before step t (Past-Token Prediction).

Reads are stored compactly: the distinct latent rows of all versions in one pool, and per version an index per
slot into it (an append-only bank of K=32 at 128 px would otherwise hold 512 KB per version).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .banks import BankRead, MultiBank
from .config import MemoryConfig

__all__ = ["LATENTS_KEYS", "EpisodeReads", "StepLabels", "episode_reads", "latents_obs", "past_actions",
           "progress_bin", "step_labels"]

LATENTS_KEYS = ("memory/latents", "memory/mask", "memory/times", "memory/bank_ids")
"""The observation keys a ``latents`` backbone receives, for every bank type."""


def _frozen(a: np.ndarray, dtype=None) -> np.ndarray:
    """``a`` itself when it is already a read-only array of ``dtype`` (a bank's read, copied once per bank version),
    else a read-only copy: a served observation never changes afterwards and never aliases live storage."""
    if not a.flags.writeable and (dtype is None or a.dtype == dtype):
        return a
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=32)
def _zero_latents(latents_shape: tuple[int, ...], slots: int) -> tuple[np.ndarray, ...]:
    """The zeroed arm's memory keys for one bank shape: read-only, so one set serves every request."""
    out = (np.zeros(latents_shape, np.float32), np.zeros(slots, np.bool_), np.zeros(slots, np.float32),
           np.zeros(slots, np.int16))
    for a in out:
        a.setflags(write=False)
    return out


def latents_obs(read: BankRead, zeroed: bool = False) -> dict[str, np.ndarray]:
    """The memory keys of a ``latents`` backbone's observation for one read (:data:`LATENTS_KEYS`), read-only.

    ``times`` are control steps (float32), ``bank_ids`` the bank of each slot (all 0 for single banks).
    ``zeroed``: the zeroing switch (all-zero latents, times and bank ids, all-False mask)."""
    if zeroed:
        return dict(zip(LATENTS_KEYS, _zero_latents(read.latents.shape, read.mask.shape[0])))
    return {"memory/latents": _frozen(read.latents, np.float32), "memory/mask": _frozen(read.mask, np.bool_),
            "memory/times": _frozen(read.times, np.float32), "memory/bank_ids": _frozen(read.bank_ids, np.int16)}


@dataclass(frozen=True)
class StepLabels:
    """Per-step labels of one demo, each known before the action of step t is chosen.

    - ``stages_done`` (T,) int64: stages completed before step t (the demo's ``stage`` shifted by one; 0 at t=0);
    - ``stage_flags`` (T, K) bool: which stages are complete before step t (``stage_flags`` shifted by one);
    - ``progress`` (T,) float32: ``stages_done / n_stages`` in [0, 1].
    """

    stages_done: np.ndarray
    stage_flags: np.ndarray
    progress: np.ndarray
    n_stages: int


def step_labels(stage: np.ndarray, stage_flags: np.ndarray | None = None, n_stages: int | None = None
                ) -> StepLabels:
    """Stage/progress labels from a demo's ``stage`` (T,) (stages completed after step t, as ``dynamem collect``
    records it) and ``stage_flags`` (T, K); ``n_stages`` defaults to K (or 1 without flags)."""
    stage = np.asarray(stage, np.int64).reshape(-1)
    T = len(stage)
    done = np.concatenate([[0], stage[:-1]]).astype(np.int64) if T else stage
    if stage_flags is None:
        flags = np.zeros((T, 0), bool)
    else:
        sf = np.asarray(stage_flags, bool).reshape(T, -1)
        flags = np.concatenate([np.zeros((1, sf.shape[1]), bool), sf[:-1]]) if T else sf
    k = int(n_stages) if n_stages is not None else max(1, flags.shape[1])
    k = max(1, k)
    return StepLabels(done, flags, (np.minimum(done, k) / k).astype(np.float32), k)


def progress_bin(stages_done: int, n_stages: int, bins: int) -> int:
    """The progress class out of ``bins`` (the progress head's target) of a step before which ``stages_done`` of
    ``n_stages`` stages were complete (:attr:`StepLabels.stages_done`): ``floor(done * bins / n)`` in integers,
    capped at ``bins - 1``."""
    n = max(1, int(n_stages))
    return min(min(int(stages_done), n) * int(bins) // n, int(bins) - 1)


def past_actions(actions: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """The ``horizon`` actions executed before step t, oldest first, zeros before the episode start:
    (horizon, A) float32 (the Past-Token Prediction target)."""
    actions = np.asarray(actions, np.float32)
    out = np.zeros((horizon, actions.shape[1]), np.float32)
    lo = max(0, t - horizon)
    if t > 0:
        out[horizon - (t - lo):] = actions[lo:t]
    return out


@dataclass(frozen=True)
class EpisodeReads:
    """Every read of one episode. ``version[t]`` indexes the read after step t (0 = empty bank)."""

    name: str
    multi: bool
    version: np.ndarray      # (T,) int32
    pool: np.ndarray         # (P, *entry) float32: distinct latent rows
    index: np.ndarray        # (V, S) int32: pool row of each slot per version
    mask: np.ndarray         # (V, S) bool
    times: np.ndarray        # (V, S) float64
    bank_ids: np.ndarray     # (V, S) int16

    @property
    def slots(self) -> int:
        return int(self.index.shape[1])

    def read(self, version: int) -> BankRead:
        """The read after ``version`` writes, fresh read-only arrays (as a bank's cached read)."""
        v = int(version)
        r = BankRead(self.pool[self.index[v]], self.mask[v].copy(), self.times[v].copy(), self.bank_ids[v].copy())
        for a in (r.latents, r.mask, r.times, r.bank_ids):
            a.setflags(write=False)
        return r

    def read_at(self, t: int) -> BankRead:
        """The read a policy gets at step t."""
        return self.read(int(self.version[t]))

    def obs_at(self, t: int, zeroed: bool = False) -> dict[str, np.ndarray]:
        """The memory keys a ``latents`` backbone receives at step t (:func:`latents_obs`)."""
        return latents_obs(self.read_at(t), zeroed)


def episode_reads(cache, config: MemoryConfig) -> EpisodeReads:
    """Replay one :class:`~dynamem.memory.cache.EpisodeCache`'s writes into a fresh bank and keep every read.

    Raises ``ValueError`` naming the version and key when the replayed bank state differs from the cache."""
    from .cache import diff_states

    entry = tuple(int(s) for s in cache.latents.shape[1:]) if len(cache.latents) else None
    if entry is None:
        h, w = cache.stored_frames.shape[1:3] if cache.stored_frames.ndim == 4 else (0, 0)
        if not h:
            raise ValueError(f"{cache.name}: a cache episode without writes has no frame size; rebuild the cache")
        entry = (16, h // 8, w // 8)
    bank = config.bank.build(entry)
    multi = isinstance(bank, MultiBank)
    rows: dict[bytes, int] = {}
    pool: list[np.ndarray] = []
    idx, masks, times, ids = [], [], [], []

    def keep(read: BankRead):
        ix = np.empty(len(read.mask), np.int32)
        for s, row in enumerate(read.latents):
            key = row.tobytes()
            j = rows.get(key)
            if j is None:
                j = rows[key] = len(pool)
                pool.append(np.array(row, copy=True))
            ix[s] = j
        idx.append(ix)
        masks.append(np.array(read.mask, copy=True))
        times.append(np.array(read.times, copy=True))
        ids.append(np.array(read.bank_ids, copy=True))

    def check(v: int):
        cached = {k: a[v] for k, a in cache.states.items()}
        problems = diff_states(bank.state(), cached)
        if problems:
            raise ValueError(f"{cache.name}: the bank replayed from the cache's writes differs from the cached state "
                             f"at version {v} ({problems[:2]}); the cache was built with another memory config "
                             "or library build: rebuild it with `dynamem memory cache`")

    check(0)
    keep(bank.read())
    for v, (lat, step) in enumerate(zip(cache.latents, cache.write_steps), start=1):
        bank.write(np.asarray(lat, np.float32), int(step))
        check(v)
        keep(bank.read())
    return EpisodeReads(cache.name, multi, np.asarray(cache.version, np.int32), np.stack(pool),
                        np.stack(idx), np.stack(masks), np.stack(times), np.stack(ids))
