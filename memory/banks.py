"""Memory banks behind one interface (numpy only; no torch).

A bank receives one candidate latent per anchor (``write(latent, step)``; ``step`` is the control step of the
write) and is read once per control step (``read() -> BankRead``). A bank whose config sets ``initial_write`` also
gets the latent of the episode's first frame at step 0 (:func:`~dynamem.memory.anchors.is_write_step`, the one rule
of the online and offline paths). Reads have a fixed number of slots (``bank.slots``) so a backbone always sees the same
token count; empty slots are masked. ``state()`` returns the bank's exact contents as numpy arrays — what the
offline cache stores and what ``debug_memory`` replies carry, compared byte for byte.

- :class:`AppendOnlyBank` — DynaMem (thesis §4.4): K=32 slots, append-only, the earliest entry dropped past
  K, no merging. The default, and the only bank whose training-time contents are trivially the inference-time ones.
- :class:`MultiBank` — DIM-WAM (§III.C-D): K banks x N slots (8 x 12), Algorithm 1 update per bank,
  Algorithm 2 read (chronological flatten across banks; the bank-identity embedding is a token-space operation
  applied by :class:`~dynamem.memory.projector.MemoryProjector`). Slot 1 of every bank is the initial state: the
  multi-bank writes frame 0 by default (``initial_write``).

Time unit: every ``BankRead.times`` is in control steps, for every bank (the multi-bank's merge rule runs on event
ordinals internally, as its paper specifies, but what it exposes is the mass-weighted control step).
- :class:`TokenMergeBank` — MemoryVLA's consolidation rule: past capacity L, merge the most cosine-similar
  adjacent pair by their mean, keeping the earlier timestep.
- :class:`SlotMemory` — the RoboMME BinFill study, §3.2: ``M <- LayerNorm(M + alpha * x)`` with K=8 slots
  of D=512 and attention weights ``alpha = softmax_k(<M_k, x> / sqrt(D))``.

All arithmetic is deterministic numpy on the same inputs in the same order, so the online and offline paths write
identical bytes. Merge arithmetic runs in float64 and is stored as float32.
"""

from __future__ import annotations

import abc
import math
from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

__all__ = [
    "BANK_CONFIGS",
    "AppendOnlyBank",
    "AppendOnlyConfig",
    "BankConfig",
    "BankRead",
    "MemoryBank",
    "MultiBank",
    "MultiBankConfig",
    "SlotMemory",
    "SlotMemoryConfig",
    "TokenMergeBank",
    "TokenMergeConfig",
]


@dataclass(frozen=True)
class BankRead:
    """What the backbone gets, S = ``bank.slots`` slots, valid ones first in time order.

    - ``latents`` (S, *entry) float32 — zeros where masked;
    - ``mask`` (S,) bool — True = a real memory entry;
    - ``times`` (S,) float64 — the control step each slot was written at (for a merged slot the mass-weighted mean
      of its entries' steps; for the slot memory the last write's step); 0 where masked;
    - ``bank_ids`` (S,) int16 — which bank a slot came from (0 for single banks).
    """

    latents: np.ndarray
    mask: np.ndarray
    times: np.ndarray
    bank_ids: np.ndarray

    @property
    def used(self) -> int:
        return int(self.mask.sum())


class MemoryBank(abc.ABC):
    """One episode's memory. ``version`` counts writes, so readers can cache what they derive from a read."""

    kind: ClassVar[str] = ""

    def __init__(self, entry_shape: tuple[int, ...]):
        self.entry_shape = tuple(int(s) for s in entry_shape)
        self.initial_write = False       # also written at step 0 (the initial state); set from the bank's config
        self.version = 0
        self._read: BankRead | None = None
        self._read_version = -1

    @property
    @abc.abstractmethod
    def slots(self) -> int: ...

    @property
    def read_entry_shape(self) -> tuple[int, ...]:
        return self.entry_shape

    def write(self, latent: np.ndarray, step: int) -> None:
        latent = np.asarray(latent)
        if latent.shape != self.entry_shape or latent.dtype != np.float32:
            raise ValueError(f"{type(self).__name__} stores float32{self.entry_shape} latents, got "
                             f"{latent.dtype}{latent.shape}")
        self._write(latent, int(step))
        self.version += 1

    @abc.abstractmethod
    def _write(self, latent: np.ndarray, step: int) -> None: ...

    def read(self) -> BankRead:
        """Cached per version: the arrays are shared, do not modify them."""
        if self._read_version != self.version:
            self._read = self._build_read()
            for a in (self._read.latents, self._read.mask, self._read.times, self._read.bank_ids):
                a.setflags(write=False)
            self._read_version = self.version
        return self._read

    @abc.abstractmethod
    def _build_read(self) -> BankRead: ...

    @abc.abstractmethod
    def state(self) -> dict[str, np.ndarray]:
        """The exact contents (copies), every array numpy; keys are stable per bank type."""

    def slots_used(self) -> int:
        return self.read().used

    def nbytes(self) -> int:
        n = sum(a.nbytes for a in self.state().values())
        if self._read is not None:
            n += sum(a.nbytes for a in (self._read.latents, self._read.mask, self._read.times,
                                        self._read.bank_ids))
        return n


# -------------------------------------------------------------------------------------------------------------
class AppendOnlyBank(MemoryBank):
    """K slots in write order; past K the earliest is dropped. Never merges (DynaMem thesis, §4.4)."""

    kind = "dynamem"

    def __init__(self, entry_shape, capacity: int = 32):
        super().__init__(entry_shape)
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._lat = np.zeros((self.capacity, *self.entry_shape), dtype=np.float32)
        self._steps = np.full(self.capacity, -1, dtype=np.int64)
        self._n = 0

    @property
    def slots(self) -> int:
        return self.capacity

    def _write(self, latent, step):
        if self._n < self.capacity:
            self._lat[self._n] = latent
            self._steps[self._n] = step
            self._n += 1
        else:
            self._lat[:-1] = self._lat[1:]
            self._steps[:-1] = self._steps[1:]
            self._lat[-1] = latent
            self._steps[-1] = step

    def _build_read(self):
        # a copy, made once per version (reads are cached): a served read must never change with a later write
        mask = np.arange(self.capacity) < self._n
        times = np.where(mask, self._steps, 0).astype(np.float64)
        return BankRead(self._lat.copy(), mask, times, np.zeros(self.capacity, dtype=np.int16))

    def state(self):
        return {"latents": self._lat.copy(), "mask": np.arange(self.capacity) < self._n,
                "steps": self._steps.copy()}

    def nbytes(self):
        n = self._lat.nbytes + self._steps.nbytes * 3
        return n + (self._read.latents.nbytes if self._read is not None else 0)


# -------------------------------------------------------------------------------------------------------------
def _pool4(latent: np.ndarray) -> np.ndarray:
    """(C, h, w) -> (C*16,) float64: 4x4 average pooling (or the global mean when h, w are not multiples of 4)."""
    x = np.asarray(latent, dtype=np.float64)
    if x.ndim == 3 and x.shape[1] % 4 == 0 and x.shape[2] % 4 == 0:
        c, h, w = x.shape
        return x.reshape(c, 4, h // 4, 4, w // 4).mean(axis=(2, 4)).reshape(-1)
    if x.ndim == 3:
        return x.mean(axis=(1, 2))
    return x.reshape(-1)


def _unit(v: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(np.dot(v, v)))
    return v / n if n > 0 else v


class MultiBank(MemoryBank):
    """DIM-WAM multi-type historical event memory (its Algorithms 1 and 2), ``n_banks`` x ``n_slots``.

    Per bank, one-indexed as in the paper: slot 1 is the initial-state anchor, slot N the latest event, slots
    2..N-1 compressed middle history. With ``initial_write`` (the default) the first candidate is the latent of
    the episode's first frame (step 0), so slot 1 holds the initial scene; later candidates are the anchors'.
    Inside Algorithm 1 a candidate's time index is its ordinal (``t_new = i``, the paper's segment index), so
    ``tau = N - 1`` and the redundancy decay are measured in events, and the read is sorted by it; the read exposes
    control steps (each slot's mass-weighted write step), the time unit of every bank.

    The paper gives every bank the same candidate; banks differ through learned bank-specific subspaces. With a
    frozen encoder we stand in for those with fixed random views: bank k compares events by the cosine of
    ``W_k @ pool4x4(latent)`` (``view_dim`` rows, seeded); ``view_dim=0`` compares raw latents (all banks then
    evolve identically, the literal reading of eq. 5).
    """

    kind = "multibank"

    def __init__(self, entry_shape, n_banks: int = 8, n_slots: int = 12, view_dim: int = 64,
                 fill_init: bool = True, seed: int = 0):
        super().__init__(entry_shape)
        if n_slots < 3:
            raise ValueError(f"a multi-bank needs n_slots >= 3 (anchor, middle, latest), got {n_slots}")
        if n_banks < 1:
            raise ValueError(f"n_banks must be >= 1, got {n_banks}")
        self.n_banks, self.n_slots = int(n_banks), int(n_slots)
        self.view_dim, self.fill_init, self.seed = int(view_dim), bool(fill_init), int(seed)
        self.tau = float(self.n_slots - 1)
        K, N = self.n_banks, self.n_slots
        self._m = np.zeros((K, N, *self.entry_shape), dtype=np.float32)
        self._t = np.zeros((K, N), dtype=np.float64)
        self._step = np.zeros((K, N), dtype=np.float64)
        self._mass = np.zeros((K, N), dtype=np.float64)
        self._valid = np.zeros((K, N), dtype=bool)
        self._dup = np.zeros((K, N), dtype=bool)
        self._n_candidates = 0
        self._accepted = np.zeros(K, dtype=np.int64)
        if self.view_dim > 0:
            d_in = _pool4(np.zeros(self.entry_shape, dtype=np.float32)).size
            rng = np.random.default_rng(self.seed)
            self._views = rng.standard_normal((K, self.view_dim, d_in)) / math.sqrt(d_in)
            self._desc = np.zeros((K, N, self.view_dim), dtype=np.float64)
        else:
            self._views = None
            self._desc = np.zeros((K, N, int(np.prod(self.entry_shape))), dtype=np.float64)

    @property
    def slots(self) -> int:
        return self.n_banks * self.n_slots

    def _describe(self, k: int, latent: np.ndarray) -> np.ndarray:
        if self._views is None:
            return _unit(np.asarray(latent, dtype=np.float64).reshape(-1))
        return _unit(self._views[k] @ _pool4(latent))

    def _rho(self, k, du, tu, dv, tv) -> float:
        cos = float(np.dot(du, dv))
        return (1.0 + cos) / 2.0 * math.exp(-abs(tu - tv) / self.tau)

    def _put(self, k, s, m, t, step, mass, desc, dup=False):
        self._m[k, s] = m
        self._t[k, s] = t
        self._step[k, s] = step
        self._mass[k, s] = mass
        self._desc[k, s] = desc
        self._valid[k, s] = True
        self._dup[k, s] = dup

    def _shift_left(self, k, lo, hi):
        """Slots lo+1..hi move to lo..hi-1 (0-indexed, inclusive)."""
        if hi > lo:
            for a in (self._m, self._t, self._step, self._mass, self._desc, self._valid, self._dup):
                a[k, lo:hi] = a[k, lo + 1:hi + 1]

    def _write(self, latent, step):
        i = self._n_candidates
        self._n_candidates += 1
        for k in range(self.n_banks):
            if self._update_bank(k, latent, float(i), float(step), self._describe(k, latent)):
                self._accepted[k] += 1

    def _update_bank(self, k, u, t_new, step, d_new) -> bool:
        """Algorithm 1 for bank k; True if the candidate was taken (not skipped). 0-indexed slots:
        0 = anchor, N-1 = latest, 1..N-2 = middle."""
        N = self.n_slots
        last, valid, dup = N - 1, self._valid[k], self._dup[k]
        if not valid[0]:                                       # lines 2-5: initialise
            self._put(k, 0, u, t_new, step, 1.0, d_new)
            self._put(k, last, u, t_new, step, 0.0, d_new, dup=True)
            if self.fill_init:
                for s in range(1, last):
                    self._put(k, s, u, t_new, step, 0.0, d_new, dup=True)
            return True
        old = (self._m[k, last].copy(), self._t[k, last], self._step[k, last], self._mass[k, last],
               self._desc[k, last].copy())
        if dup[last]:                                          # lines 8-11: latest is an init duplicate
            self._put(k, last, u, t_new, step, 1.0, d_new)
            return True
        mid_dup = np.flatnonzero(dup[1:last])
        if mid_dup.size:                                       # lines 12-17: evict a middle init duplicate
            r = 1 + int(mid_dup[0])
            self._shift_left(k, r, last - 1)
            self._put(k, last - 1, *old)
            self._put(k, last, u, t_new, step, 1.0, d_new)
            return True
        mid_free = np.flatnonzero(~valid[1:last])
        if mid_free.size:                                      # lines 18-22: a free middle slot
            r = 1 + int(mid_free[0])
            self._put(k, r, *old)
            self._put(k, last, u, t_new, step, 1.0, d_new)
            return True
        best, best_s = -math.inf, -1                           # lines 23-27: most redundant adjacent pair
        for s in range(1, last - 1):
            if valid[s] and valid[s + 1]:
                r = self._rho(k, self._desc[k, s], self._t[k, s], self._desc[k, s + 1], self._t[k, s + 1])
                if r > best:
                    best, best_s = r, s
        if best_s < 0:
            return False
        if self._rho(k, self._desc[k, last], self._t[k, last], d_new, t_new) >= best:   # lines 28-30: skip
            return False
        s, v = best_s, best_s + 1                              # lines 31-34: merge (eqs. 6-7), shift, write
        au, av = self._mass[k, s], self._mass[k, v]
        tot = au + av
        m = ((au * self._m[k, s].astype(np.float64) + av * self._m[k, v].astype(np.float64)) / tot
             ).astype(np.float32)
        t = (au * self._t[k, s] + av * self._t[k, v]) / tot
        st = (au * self._step[k, s] + av * self._step[k, v]) / tot
        self._put(k, s, m, t, st, tot, self._describe(k, m))
        self._shift_left(k, v, last - 1)
        self._put(k, last - 1, *old)
        self._put(k, last, u, t_new, step, 1.0, d_new)
        return True

    def _build_read(self):
        """Algorithm 2 lines 1-7: every valid slot of every bank (init duplicates excluded), sorted by time — the
        control step, the unit the read exposes (ties: event time, bank, slot order). Within a bank the two orders
        agree (slots hold contiguous runs of events); across banks, merged slots sort by their mean step."""
        S = self.slots
        take = self._valid & ~self._dup
        ks, ns = np.nonzero(take)
        order = np.lexsort((ns, ks, self._t[ks, ns], self._step[ks, ns]))
        ks, ns = ks[order], ns[order]
        n = ks.size
        lat = np.zeros((S, *self.entry_shape), dtype=np.float32)
        lat[:n] = self._m[ks, ns]
        mask = np.arange(S) < n
        t = np.zeros(S, dtype=np.float64)
        t[:n] = self._step[ks, ns]
        b = np.zeros(S, dtype=np.int16)
        b[:n] = ks
        return BankRead(lat, mask, t, b)

    def state(self):
        return {"latents": self._m.copy(), "times": self._t.copy(), "steps": self._step.copy(),
                "mass": self._mass.copy(), "valid": self._valid.copy(), "init_dup": self._dup.copy(),
                "accepted": self._accepted.copy(), "n_candidates": np.array(self._n_candidates, dtype=np.int64)}

    def nbytes(self):
        n = self._m.nbytes + self._desc.nbytes + 5 * self._t.nbytes
        if self._read is not None:
            n += self._read.latents.nbytes
        return n


# -------------------------------------------------------------------------------------------------------------
class TokenMergeBank(MemoryBank):
    """MemoryVLA consolidation: up to L entries in time order; a write past L merges the most cosine-similar
    adjacent pair (of the L+1) into their mean, keeping the earlier timestep."""

    kind = "tokenmerge"

    def __init__(self, entry_shape, capacity: int = 32):
        super().__init__(entry_shape)
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        L = self.capacity
        self._lat = np.zeros((L + 1, *self.entry_shape), dtype=np.float32)   # one spare row for the newcomer
        self._steps = np.full(L + 1, -1, dtype=np.int64)
        self._n = 0
        self.merges = 0

    @property
    def slots(self) -> int:
        return self.capacity

    def _write(self, latent, step):
        self._lat[self._n] = latent
        self._steps[self._n] = step
        self._n += 1
        if self._n <= self.capacity:
            return
        flat = self._lat.reshape(self._n, -1).astype(np.float64)
        norms = np.sqrt(np.einsum("ij,ij->i", flat, flat))
        dots = np.einsum("ij,ij->i", flat[:-1], flat[1:])
        cos = dots / np.maximum(norms[:-1] * norms[1:], 1e-12)
        j = int(np.argmax(cos))                                # ties: the earliest pair
        self._lat[j] = ((flat[j] + flat[j + 1]) / 2.0).astype(np.float32).reshape(self.entry_shape)
        # keep the earlier timestep: steps[j] stays
        self._lat[j + 1:-1] = self._lat[j + 2:]
        self._steps[j + 1:-1] = self._steps[j + 2:]
        self._lat[-1] = 0
        self._steps[-1] = -1
        self._n = self.capacity
        self.merges += 1

    def _build_read(self):
        L = self.capacity
        mask = np.arange(L) < self._n
        return BankRead(self._lat[:L].copy(), mask, np.where(mask, self._steps[:L], 0).astype(np.float64),
                        np.zeros(L, dtype=np.int16))

    def state(self):
        L = self.capacity
        return {"latents": self._lat[:L].copy(), "mask": np.arange(L) < self._n, "steps": self._steps[:L].copy(),
                "merges": np.array(self.merges, dtype=np.int64)}


# -------------------------------------------------------------------------------------------------------------
class SlotMemory(MemoryBank):
    """RoboMME BinFill study §3.2: ``M_{t+1} = LayerNorm(M_t + alpha * x_t)``, M (K, D), K=8, D=512.

    ``x_t`` is the written latent mapped to D by a fixed seeded projection of its 4x4-pooled features (the paper
    fuses CLIP/state/language features; here the frozen latent is the timestep representation). ``alpha`` is
    attention-weighted: ``softmax_k(<M_k, x> / sqrt(D))``, one weight per slot. ``M_0`` is seeded noise,
    layer-normalised, so slots start distinct. Reads are the K slots (entries (D,)), masked until the first write.
    """

    kind = "slot"

    def __init__(self, entry_shape, n_slots: int = 8, dim: int = 512, seed: int = 0, eps: float = 1e-5):
        super().__init__(entry_shape)
        self.n_slots, self.dim, self.seed, self.eps = int(n_slots), int(dim), int(seed), float(eps)
        rng = np.random.default_rng(self.seed)
        d_in = _pool4(np.zeros(self.entry_shape, dtype=np.float32)).size
        self._w_in = rng.standard_normal((self.dim, d_in)) / math.sqrt(d_in)
        self._M = self._layer_norm(rng.standard_normal((self.n_slots, self.dim)))
        self._written = 0
        self._last_step = -1

    @property
    def slots(self) -> int:
        return self.n_slots

    @property
    def read_entry_shape(self):
        return (self.dim,)

    def _layer_norm(self, v):
        mu = v.mean(axis=-1, keepdims=True)
        var = ((v - mu) ** 2).mean(axis=-1, keepdims=True)
        return (v - mu) / np.sqrt(var + self.eps)

    def _write(self, latent, step):
        x = self._w_in @ _pool4(latent)                                   # (D,)
        logits = self._M @ x / math.sqrt(self.dim)
        logits = logits - logits.max()
        a = np.exp(logits)
        a = a / a.sum()
        self._M = self._layer_norm(self._M + a[:, None] * x[None, :])
        self._written += 1
        self._last_step = step

    def _build_read(self):
        on = self._written > 0
        mask = np.full(self.n_slots, on)
        lat = self._M.astype(np.float32) if on else np.zeros((self.n_slots, self.dim), dtype=np.float32)
        return BankRead(lat, mask, np.full(self.n_slots, float(self._last_step if on else 0)),
                        np.zeros(self.n_slots, dtype=np.int16))

    def state(self):
        return {"slots": self._M.copy(), "mask": np.full(self.n_slots, self._written > 0),
                "writes": np.array(self._written, dtype=np.int64),
                "last_step": np.array(self._last_step, dtype=np.int64)}

    def nbytes(self):
        return self._M.nbytes * 2 + self._w_in.nbytes


# -------------------------------------------------------------------------------------------------------------
# Bank configs: one frozen dataclass per bank type (types, not a mode flag); ``name`` is the CLI spelling.

# ``initial_write``: the bank also gets the latent of the first frame's causal window at step 0. On for the
# multi-bank (DIM-WAM Algorithm 1 lines 2-5: the fixed initial-state anchor); off for the others, which write at
# anchors only (DynaMem thesis §4.4).

def _built(bank: MemoryBank, initial_write: bool) -> MemoryBank:
    bank.initial_write = bool(initial_write)
    return bank


@dataclass(frozen=True)
class AppendOnlyConfig:
    capacity: int = 32
    initial_write: bool = False
    name: ClassVar[str] = "dynamem"

    @property
    def slots(self) -> int:
        """The read's slot count (the built bank's ``slots``), known before any encoder gives an entry shape."""
        return self.capacity

    def build(self, entry_shape) -> AppendOnlyBank:
        return _built(AppendOnlyBank(entry_shape, capacity=self.capacity), self.initial_write)

    def to_dict(self):
        return {"type": self.name, **asdict(self)}


@dataclass(frozen=True)
class MultiBankConfig:
    n_banks: int = 8
    n_slots: int = 12
    view_dim: int = 64
    fill_init: bool = True
    seed: int = 0
    initial_write: bool = True
    name: ClassVar[str] = "multibank"

    @property
    def slots(self) -> int:
        return self.n_banks * self.n_slots

    def build(self, entry_shape) -> MultiBank:
        return _built(MultiBank(entry_shape, self.n_banks, self.n_slots, self.view_dim, self.fill_init, self.seed),
                      self.initial_write)

    def to_dict(self):
        return {"type": self.name, **asdict(self)}


@dataclass(frozen=True)
class TokenMergeConfig:
    capacity: int = 32
    initial_write: bool = False
    name: ClassVar[str] = "tokenmerge"

    @property
    def slots(self) -> int:
        return self.capacity

    def build(self, entry_shape) -> TokenMergeBank:
        return _built(TokenMergeBank(entry_shape, capacity=self.capacity), self.initial_write)

    def to_dict(self):
        return {"type": self.name, **asdict(self)}


@dataclass(frozen=True)
class SlotMemoryConfig:
    n_slots: int = 8
    dim: int = 512
    seed: int = 0
    initial_write: bool = False
    name: ClassVar[str] = "slot"

    @property
    def slots(self) -> int:
        return self.n_slots

    def build(self, entry_shape) -> SlotMemory:
        return _built(SlotMemory(entry_shape, self.n_slots, self.dim, self.seed), self.initial_write)

    def to_dict(self):
        return {"type": self.name, **asdict(self)}


BankConfig = AppendOnlyConfig | MultiBankConfig | TokenMergeConfig | SlotMemoryConfig
BANK_CONFIGS: dict[str, type] = {c.name: c for c in (AppendOnlyConfig, MultiBankConfig, TokenMergeConfig,
                                                      SlotMemoryConfig)}
