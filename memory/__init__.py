"""dynamem.memory — DynaMem memory as server-side middleware (DynaMem thesis, ch. 4; docs/memory.md).

Modules (flat):

- ``anchors``    R5* anchor detector (incremental, proprio-only) + the NumPy re-scan reference
- ``encoders``   frozen CV4x8x8 causal video encoders: built-in (default) and a local Cosmos ``encoder.jit`` (torch)
- ``window``     the sliding-window contract: rolling frame buffer (online) and episode windows (offline)
- ``banks``      append-only (DynaMem), multi-bank (DIM-WAM), token-merge (MemoryVLA), slot memory (numpy)
- ``projector``  zero-initialised memory projector, one token per slot (torch)
- ``config``     ``MemoryConfig`` (frozen, JSON-able)
- ``middleware`` ``DynaMem``: a BasePolicy wrapping a BasePolicy, per-episode state in ``ctx.state["dynamem"]``
- ``cache``      the offline cache over recorded episodes (same code as online) and byte-for-byte comparison
- ``inspect``    anchor-timeline PNGs; ``cli``: serve flags and the ``dynamem memory`` verbs
- ``synthetic``  recorded episodes with known events, for tests and benchmarks

Importing this package does not import torch; names below load their module on first use.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "AnchorConfig": "anchors", "AnchorDetector": "anchors", "rescan_anchors_numpy": "anchors",
    "anchors_for_episode": "anchors",
    "BuiltinCausalEncoder": "encoders", "CosmosTokenizerEncoder": "encoders", "VideoEncoder": "encoders",
    "SlidingWindowEncoder": "window", "RollingFrameBuffer": "window", "episode_window": "window",
    "window_indices": "window",
    "AppendOnlyBank": "banks", "MultiBank": "banks", "TokenMergeBank": "banks", "SlotMemory": "banks",
    "BankRead": "banks", "MemoryBank": "banks", "AppendOnlyConfig": "banks", "MultiBankConfig": "banks",
    "TokenMergeConfig": "banks", "SlotMemoryConfig": "banks",
    "MemoryProjector": "projector",
    "MemoryConfig": "config", "EncoderConfig": "config",
    "DynaMem": "middleware", "MemorySession": "middleware", "write_anchor": "middleware",
    "EpisodeCache": "cache", "RecordedEpisode": "cache", "build_cache_file": "cache", "read_cache": "cache",
    "read_episodes": "cache", "diff_states": "cache",
}

__all__ = sorted(_LAZY)  # noqa: PLE0605 - the lazy table is the one list of public names


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'dynamem.memory' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
