"""The sliding-window contract (thesis §4.2 and Fig. 4.3) — the basis of online = offline exactness.

The latent of grid frame g is the LAST temporal slice of the encoder applied to the 17-frame causal window
ending at g: frames ``g-16 .. g``, where frames before the episode start are the episode's first frame repeated.

There is exactly one function that turns a window into a latent, :meth:`SlidingWindowEncoder.latent_at`. The
online path hands it the frames of a :class:`RollingFrameBuffer`; the offline pass hands it
:func:`episode_window` slices of a recorded episode. Same uint8 frames in, same tensor ops (batch size 1, the
same pinned torch thread count) -> the same bits out.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

__all__ = ["WINDOW", "RollingFrameBuffer", "SlidingWindowEncoder", "episode_window", "latent_shape",
           "window_indices"]

WINDOW = 17
"""Frames per encoding window (1 + 4*4, a legal Cosmos clip length)."""


def latent_shape(frame_shape: Sequence[int]) -> tuple[int, int, int]:
    """The latent of one (H, W, 3) frame: ``(LATENT_CHANNELS, H / SPATIAL_STRIDE, W / SPATIAL_STRIDE)``, i.e.
    (16, H/8, W/8); the entry shape of every latent bank."""
    from .encoders import LATENT_CHANNELS, SPATIAL_STRIDE

    return (LATENT_CHANNELS, int(frame_shape[0]) // SPATIAL_STRIDE, int(frame_shape[1]) // SPATIAL_STRIDE)


def window_indices(g: int, window: int = WINDOW) -> list[int]:
    """Frame indices of the causal window ending at frame g (oldest first), first frame repeated before 0."""
    return [max(0, g - window + 1 + i) for i in range(window)]


def episode_window(frames: np.ndarray | Sequence[np.ndarray], g: int, window: int = WINDOW) -> list[np.ndarray]:
    """The window ending at g, cut from a whole recorded episode ``frames`` (T, H, W, 3) uint8 (offline path)."""
    if not 0 <= g < len(frames):
        raise IndexError(f"grid frame {g} outside an episode of {len(frames)} frames")
    return [frames[i] for i in window_indices(g, window)]


class RollingFrameBuffer:
    """The last ``window`` frames of a live episode plus its first frame (online path). O(1) per push.

    Frames are copied on push: callers (eval loops, decoded request buffers) may reuse their arrays."""

    __slots__ = ("_first", "_frames", "t", "window")

    def __init__(self, window: int = WINDOW):
        self.window = int(window)
        self._frames: deque[np.ndarray] = deque(maxlen=self.window)
        self._first: np.ndarray | None = None
        self.t = -1

    def push(self, frame: np.ndarray) -> None:
        f = np.array(frame, dtype=np.uint8, copy=True, order="C")
        if f.ndim != 3 or f.shape[2] != 3:
            raise ValueError(f"a frame is (H, W, 3) uint8, got shape {f.shape}")
        if self._first is not None and f.shape != self._first.shape:
            raise ValueError(f"frame size changed within an episode: {f.shape} after {self._first.shape}")
        if self._first is None:
            self._first = f
        self._frames.append(f)
        self.t += 1

    @property
    def frame_shape(self) -> tuple[int, ...] | None:
        """The episode's frame shape (fixed by its first frame), ``None`` before the first push."""
        return None if self._first is None else self._first.shape

    def window_frames(self) -> list[np.ndarray]:
        """The window ending at the newest frame (oldest first); the same frames as :func:`episode_window`."""
        if self._first is None:
            raise ValueError("no frame pushed yet")
        missing = self.window - len(self._frames)
        return [self._first] * missing + list(self._frames)

    def nbytes(self) -> int:
        n = sum(f.nbytes for f in self._frames)
        if self._first is not None and (not self._frames or self._frames[0] is not self._first):
            n += self._first.nbytes
        return n


class SlidingWindowEncoder:
    """Window of uint8 frames -> the latent of its last frame, ``(16, H/8, W/8)`` float32.

    Wraps a :class:`~dynamem.memory.encoders.VideoEncoder` (frozen, batch size 1) and pins torch to ``threads``
    threads while it runs."""

    def __init__(self, encoder, window: int = WINDOW, threads: int = 1):
        if (window - 1) % 4:
            raise ValueError(f"window {window} is not a legal clip length (1 + 4k)")
        self.encoder = encoder
        self.window = int(window)
        self.threads = int(threads)
        self.calls = 0

    @property
    def fingerprint(self) -> str:
        return f"{self.encoder.fingerprint}/window{self.window}/threads{self.threads}"

    def latent_at(self, frames: Sequence[np.ndarray]) -> np.ndarray:
        """THE per-anchor function of both paths: ``frames`` = the ``window`` frames ending at the anchor,
        (H, W, 3) uint8 each, oldest first."""
        import torch

        from .encoders import torch_threads

        if len(frames) != self.window:
            raise ValueError(f"a window has {self.window} frames, got {len(frames)}")
        clip = np.stack(frames)                                        # (T, H, W, 3) uint8
        with torch_threads(self.threads):
            x = torch.from_numpy(clip).permute(3, 0, 1, 2).unsqueeze(0)  # (1, 3, T, H, W) uint8
            x = x.to(torch.float32).div_(127.5).sub_(1.0)
            z = self.encoder.encode(x)                                 # (1, 16, 1 + k, h, w)
            out = z[0, :, -1].contiguous().numpy().copy()
        self.calls += 1
        return out

    def encode_episode(self, frames: np.ndarray, steps: Sequence[int]) -> np.ndarray:
        """Offline: latents at ``steps`` of a recorded episode, (n, 16, h, w) float32."""
        lat = [self.latent_at(episode_window(frames, int(g), self.window)) for g in steps]
        if not lat:
            return np.zeros((0, *latent_shape(np.asarray(frames).shape[1:3])), dtype=np.float32)
        return np.stack(lat)
