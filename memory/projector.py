"""The memory projector (thesis §4.4): flattened latent -> one memory token per slot, behind a zero-initialised gate.

``tokens[s] = gate * RoPE_t[s](W @ flatten(latent[s]) + b + bank_embed[bank[s]])`` for valid slots, exactly 0 for
masked ones. ``gate`` is one scalar that starts at 0 (``W`` starts at a seeded small random draw, ``b`` and
``bank_embed`` at 0, so the gate gets a gradient from the first step), and while it is 0 the gate is *closed*.

The contract that makes the untrained memory path exactly inert, for any backbone:

- a masked slot (``memory/mask`` False) is absent: the backbone must act exactly as if the slot were not there
  (drop it, or give it no weight in a way that changes no other number); an all-False mask is "no memory", the
  contract the zeroing switch also relies on;
- a closed gate (an untrained projector, ``projector_path`` empty) masks every slot: the middleware then attaches
  zero tokens and an all-False mask, exactly what ``zero_memory`` attaches.

Zero tokens alone are not inert: appended unmasked to a softmax-attention prefix they take attention weight and
shift every output (``tests/memory/test_projector.py`` measures it on a 2-layer pre-RMSNorm prefix-append backbone,
and checks that the closed gate gives bit-identical actions to the backbone without memory).

Positions: ``times`` are control steps for every bank. RoPE on them is off by default (``MemoryConfig.rope``; the
DynaMem thesis uses none, and it has not been measured to help here); the option stays. The bank-identity
embedding is Algorithm 2's read-side operation (DIM-WAM); for single banks ``bank_ids`` are all 0.

Weights load from ``.npz`` (``weight`` (D, in), ``bias`` (D,), optional ``bank_embed`` (n_banks, D), optional
``gate`` (scalar); a file without ``gate`` holds trained weights and loads with the gate open at 1); never pickle.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

__all__ = ["MemoryProjector"]


class MemoryProjector(nn.Module):
    def __init__(self, in_dim: int, token_dim: int, n_banks: int = 1, rope: bool = False,
                 rope_base: float = 10000.0, seed: int = 0):
        super().__init__()
        if token_dim < 1:
            raise ValueError(f"a tokens backbone must declare memory_token_dim >= 1 in its spec, got {token_dim}")
        self.in_dim, self.token_dim, self.n_banks = int(in_dim), int(token_dim), max(1, int(n_banks))
        self.rope, self.rope_base = bool(rope), float(rope_base)
        self.linear = nn.Linear(self.in_dim, self.token_dim)
        self.bank_embed = nn.Parameter(torch.zeros(self.n_banks, self.token_dim))
        self.gate = nn.Parameter(torch.zeros(()))
        g = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            self.linear.weight.copy_(torch.randn(self.token_dim, self.in_dim, generator=g) / self.in_dim ** 0.5)
            self.linear.bias.zero_()
        half = self.token_dim // 2
        self.register_buffer("inv_freq", self.rope_base ** (-torch.arange(half, dtype=torch.float64) * 2.0
                                                             / max(1, self.token_dim)), persistent=False)

    @property
    def open(self) -> bool:
        """False while the gate is exactly 0 (untrained): the middleware then masks every slot."""
        return bool(self.gate.detach() != 0)

    def forward(self, latents: torch.Tensor, mask: torch.Tensor, times: torch.Tensor | None = None,
                bank_ids: torch.Tensor | None = None) -> torch.Tensor:
        """latents (S, *entry) float32, mask (S,) bool -> tokens (S, D) float32, rows of masked slots exactly 0
        (all rows 0 while the gate is closed)."""
        x = self.linear(latents.reshape(latents.shape[0], -1))
        if bank_ids is not None:
            x = x + self.bank_embed[bank_ids.long()]
        if self.rope and times is not None:
            x = self._rope(x, times)
        x = self.gate * x
        return torch.where(mask[:, None], x, torch.zeros((), dtype=x.dtype))

    def _rope(self, x: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        half = self.token_dim // 2
        if half == 0:
            return x
        ang = times.to(torch.float64)[:, None] * self.inv_freq[None, :]
        cos, sin = torch.cos(ang).to(x.dtype), torch.sin(ang).to(x.dtype)
        a, b = x[:, 0:2 * half:2], x[:, 1:2 * half:2]
        out = x.clone()
        out[:, 0:2 * half:2] = a * cos - b * sin
        out[:, 1:2 * half:2] = a * sin + b * cos
        return out

    @torch.inference_mode()
    def project(self, read) -> np.ndarray:
        """A :class:`~dynamem.memory.banks.BankRead` -> (S, D) float32 numpy."""
        # reads are shared read-only arrays: hand torch copies
        t = self(torch.tensor(read.latents), torch.tensor(read.mask), torch.tensor(read.times),
                 torch.tensor(read.bank_ids.astype(np.int64)))
        return t.numpy().astype(np.float32, copy=True)

    def load_npz(self, path: str) -> MemoryProjector:
        """Load weights saved by :meth:`save_npz`. A file that needs pickle (object arrays, a pickled ``.npy``)
        is refused with ``ValueError``: unpickling a downloaded file runs whatever code it carries."""
        try:
            z = np.load(path, allow_pickle=False)
        except ValueError as exc:  # not an archive: a pickle, or garbage
            raise ValueError(_refusal(path, exc)) from None
        if not isinstance(z, np.lib.npyio.NpzFile):  # a bad file, not a bad argument type: ValueError
            raise ValueError(f"projector weights {path} are a single .npy array; save weight, bias (and "  # noqa: TRY004
                             f"bank_embed) with numpy.savez, e.g. MemoryProjector.save_npz")
        with z:
            w, b = _read(z, "weight", path), _read(z, "bias", path)
            if w.shape != (self.token_dim, self.in_dim) or b.shape != (self.token_dim,):
                raise ValueError(f"projector weights in {path} are weight{w.shape} bias{b.shape}; this bank and "
                                 f"backbone need weight({self.token_dim}, {self.in_dim}) bias({self.token_dim},)")
            with torch.no_grad():
                self.linear.weight.copy_(torch.from_numpy(w.astype(np.float32)))
                self.linear.bias.copy_(torch.from_numpy(b.astype(np.float32)))
                if "bank_embed" in z.files:
                    e = _read(z, "bank_embed", path)
                    if e.shape != (self.n_banks, self.token_dim):
                        raise ValueError(f"bank_embed in {path} is {e.shape}, need ({self.n_banks}, "
                                         f"{self.token_dim})")
                    self.bank_embed.copy_(torch.from_numpy(e.astype(np.float32)))
                gate = _read(z, "gate", path).reshape(-1) if "gate" in z.files else np.ones(1, np.float32)
                if gate.shape != (1,):
                    raise ValueError(f"gate in {path} has {gate.size} values; it is one scalar")
                self.gate.copy_(torch.tensor(float(gate[0]), dtype=torch.float32))
        return self

    def save_npz(self, path: str) -> None:
        np.savez(path, weight=self.linear.weight.detach().numpy(), bias=self.linear.bias.detach().numpy(),
                 bank_embed=self.bank_embed.detach().numpy(), gate=self.gate.detach().numpy())


def _refusal(path: str, exc: Exception) -> str:
    return (f"projector weights {path} cannot be loaded without pickle ({exc}); pickle is refused because loading "
            f"it runs arbitrary code. Re-save the arrays as plain numeric .npz (numpy.savez of float32 arrays)")


def _read(z, key: str, path: str) -> np.ndarray:
    if key not in z.files:
        raise ValueError(f"projector weights {path} have no {key!r} array (found {sorted(z.files)})")
    try:
        arr = z[key]
    except ValueError as exc:  # an object array: numpy refuses it without allow_pickle
        raise ValueError(_refusal(path, exc)) from None
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"projector weights {path}: {key!r} is {arr.dtype}; save it as float32")
    return arr
