"""Byte-for-byte comparison of memory bank states (``info["memory_state"]`` with ``debug_memory``).

Lives in the protocol because both sides of the exactness check use it: the memory package's offline cache and
the replay driver in sim_eval, which must not import each other.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["diff_bank_states"]


def diff_bank_states(a: Mapping[str, Any], b: Mapping[str, Any], names: tuple[str, str] = ("online", "cache"),
                     ignore: tuple[str, ...] = ("step",)) -> list[str]:
    """[] when every array of ``a`` equals ``b``'s in dtype, shape and bytes; else one line per difference."""
    na, nb = names
    out = []
    ka, kb = set(a) - set(ignore), set(b) - set(ignore)
    if ka != kb:
        out.append(f"keys differ: {na} {sorted(ka)} vs {nb} {sorted(kb)}")
    for k in sorted(ka & kb):
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.dtype != y.dtype or x.shape != y.shape:
            out.append(f"{k}: {na} {x.dtype}{x.shape} vs {nb} {y.dtype}{y.shape}")
        else:
            bx = np.ascontiguousarray(x).view(np.uint8).reshape(x.size, -1)
            by = np.ascontiguousarray(y).view(np.uint8).reshape(y.size, -1)
            n = int((bx != by).any(axis=1).sum())  # elements whose bytes differ (NaN payloads included)
            if n:
                out.append(f"{k}: {n} element(s) differ")
    return out
