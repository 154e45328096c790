"""What a ``latents`` backbone reads at every step of a cached episode: the training side of train = inference.

The offline cache (:mod:`dynamem.memory.cache`) stores the bank's *state* after every write. A policy does not
read the state; it reads ``bank.read()`` (for the multi-bank: deduplicated, chronologically sorted, with times and
bank ids) turned into observation keys. :func:`episode_reads` replays the cached writes through the bank class
the config names, so every read comes from the bank's own read function, and checks the replayed state against
the cached state byte for byte at every version (a cache built with another config or library build is refused
instead of silently training on a different memory). :func:`latents_obs` is the one mapping from a read to the
observation keys a ``spec.memory == "latents"`` backbone receives.

Reads are stored compactly: the distinct latent rows of all versions in one pool, and per version an index per
slot into it (an append-only bank of K=32 at 128 px would otherwise hold 512 KB per version).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .banks import BankRead, MultiBank
from .config import MemoryConfig

__all__ = ["EpisodeReads", "episode_reads", "latents_obs"]


def latents_obs(read: BankRead, multi: bool, zeroed: bool = False) -> dict[str, np.ndarray]:
    """The memory keys of a ``latents`` backbone's observation for one read (copies; never views of a bank).

    ``multi``: the bank is a :class:`MultiBank` (then ``memory/times`` float32 and ``memory/bank_ids`` int16 are
    attached); ``zeroed``: the zeroing switch (all-zero latents, all-False mask)."""
    if zeroed:
        out = {"memory/latents": np.zeros_like(read.latents), "memory/mask": np.zeros_like(read.mask)}
        if multi:
            out["memory/times"] = np.zeros(read.times.shape, np.float32)
            out["memory/bank_ids"] = np.zeros_like(read.bank_ids)
        return out
    out = {"memory/latents": np.array(read.latents, copy=True), "memory/mask": np.array(read.mask, copy=True)}
    if multi:
        out["memory/times"] = read.times.astype(np.float32)
        out["memory/bank_ids"] = np.array(read.bank_ids, copy=True)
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
        v = int(version)
        return BankRead(self.pool[self.index[v]], self.mask[v].copy(), self.times[v].copy(),
                        self.bank_ids[v].copy())

    def read_at(self, t: int) -> BankRead:
        """The read a policy gets at step t."""
        return self.read(int(self.version[t]))

    def obs_at(self, t: int, zeroed: bool = False) -> dict[str, np.ndarray]:
        return latents_obs(self.read_at(t), self.multi, zeroed)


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
