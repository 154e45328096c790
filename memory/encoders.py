"""Frozen causal video encoders with the Cosmos-Tokenizer CV4x8x8 contract (DynaMem thesis, §4.2).

Contract (both encoders): input ``(1, 3, T, H, W)`` float in [-1, 1] with legal clip length ``T = 1 + 4k`` and
``H, W`` multiples of 8 -> output ``(1, 16, 1 + k, H/8, W/8)`` float32. Causal in time with stride 4: output
slice j depends on input frames ``<= 4j`` only, and the first frame is repeated to pad the past (so slice 0
sees frame 0 alone). 256x256 input -> 16x32x32 per slice; 128x128 -> 16x16x16.

- :class:`BuiltinCausalEncoder` (the default): a small frozen random-feature network with exactly that contract,
  deterministic weights from a fixed seed (no file to ship), fast on CPU.
- :class:`CosmosTokenizerEncoder`: NVIDIA's ``encoder.jit`` loaded from a local path (the weights are under the
  NVIDIA Open Model License and cannot be fetched here). The tokenizer is bitwise reproducible only at batch size 1
  after >= 3 warm-up calls per input shape (DynaMem thesis, A.3); this class does the warm-ups itself.

Batch size is always 1 here: memory writes happen per episode per anchor, and batch 1 is what makes the online
writes and the offline cache run the same kernels.

torch is imported by this module; ``import dynamem.memory`` does not import it.
"""

from __future__ import annotations

import abc
import hashlib
import threading
from contextlib import contextmanager

try:
    import torch
    from torch import nn
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("dynamem.memory encoders need torch: pip install 'dynamem[torch]'") from exc

__all__ = [
    "LATENT_CHANNELS",
    "SPATIAL_STRIDE",
    "TEMPORAL_STRIDE",
    "BuiltinCausalEncoder",
    "CosmosTokenizerEncoder",
    "VideoEncoder",
    "check_clip",
    "pin_torch_threads",
    "torch_threads",
]

LATENT_CHANNELS = 16
TEMPORAL_STRIDE = 4
SPATIAL_STRIDE = 8

_THREADS_LOCK = threading.RLock()


_PINNED = threading.local()


def pin_torch_threads(n: int) -> None:
    """Make torch's CPU kernels run on ``n`` threads when called from *this* thread (n <= 0: leave as is).

    ``torch.set_num_threads`` sets the process-wide count that ``torch.get_num_threads`` reports, but OpenMP
    keeps its team size per thread: a thread other than the one that called it runs torch's kernels on every
    core (measured on 2 cores: a model pinned to 1 thread at start-up, called from a server's worker thread,
    ran on 2 threads whose spin-waits took ~4 ms of CPU per call between calls). So every thread that runs a
    model calls this first; it costs one attribute read after the first call per thread and count."""
    if n > 0 and getattr(_PINNED, "n", None) != n:
        torch.set_num_threads(n)
        _PINNED.n = n


@contextmanager
def torch_threads(n: int):
    """Run a block with torch's kernels on ``n`` threads in this thread (n <= 0: leave as is), serialised across
    threads, the previous count restored after.

    CPU kernels may split reductions differently for different thread counts; pinning the count for every
    memory write is what lets a server process and an offline cache process produce the same bits. The count is
    set in the calling thread even when ``torch.get_num_threads()`` already reports ``n`` (see
    :func:`pin_torch_threads`: that report is process-wide, the team size is per thread)."""
    if n <= 0:
        yield
        return
    with _THREADS_LOCK:
        old = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            yield
        finally:
            torch.set_num_threads(old)
            _PINNED.n = old


def check_clip(video: torch.Tensor) -> None:
    if video.ndim != 5 or video.shape[0] != 1 or video.shape[1] != 3:
        raise ValueError(f"video must be (1, 3, T, H, W) (batch size 1), got {tuple(video.shape)}")
    t, h, w = video.shape[2:]
    if (t - 1) % TEMPORAL_STRIDE:
        raise ValueError(f"clip length T={t} is not legal for a CV4x8x8 encoder: T must be 1 + 4k (e.g. 17)")
    if h % SPATIAL_STRIDE or w % SPATIAL_STRIDE:
        raise ValueError(f"frame size {h}x{w} must be a multiple of 8 in both dimensions")


class VideoEncoder(abc.ABC):
    """``encode((1,3,T,H,W) in [-1,1]) -> (1,16,1+(T-1)//4,H/8,W/8) float32``; frozen, batch size 1."""

    @abc.abstractmethod
    def encode(self, video: torch.Tensor) -> torch.Tensor: ...

    @property
    @abc.abstractmethod
    def fingerprint(self) -> str:
        """Identifies the weights and dtype (goes into the cache file and the server's meta)."""

    def latent_shape(self, h: int, w: int) -> tuple[int, int, int]:
        return (LATENT_CHANNELS, h // SPATIAL_STRIDE, w // SPATIAL_STRIDE)


def _causal_pad(x: torch.Tensor, p: int) -> torch.Tensor:
    """Pad the time axis (dim 2) on the past side by repeating the first frame ``p`` times."""
    if p == 0:
        return x
    return torch.cat([x[:, :, :1].expand(-1, -1, p, -1, -1), x], dim=2)


class _CausalNet(nn.Module):
    """patchify 8x8 (per frame) -> causal temporal conv k=3 -> causal conv k=4 stride 4 with 3x3 spatial mixing
    -> 1x1 to 16 channels. Temporal receptive field of one output slice: 6 frames."""

    def __init__(self, width: int):
        super().__init__()
        self.patch = nn.Conv3d(3, width, kernel_size=(1, 8, 8), stride=(1, 8, 8))
        self.t1 = nn.Conv3d(width, width, kernel_size=(3, 1, 1))
        self.t2 = nn.Conv3d(width, width, kernel_size=(4, 3, 3), stride=(4, 1, 1), padding=(0, 1, 1))
        self.out = nn.Conv3d(width, LATENT_CHANNELS, kernel_size=1)
        self.act = nn.GELU(approximate="tanh")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.act(self.patch(x))
        x = self.act(self.t1(_causal_pad(x, 2))) + x
        x = self.act(self.t2(_causal_pad(x, 3)))
        return self.out(x)


class BuiltinCausalEncoder(VideoEncoder):
    """The default substrate: frozen random features with the CV4x8x8 contract. ``seed`` fixes the weights."""

    def __init__(self, width: int = 48, seed: int = 0, dtype: str = "float32"):
        self.width, self.seed, self.dtype = int(width), int(seed), str(dtype)
        self._dt = _torch_dtype(dtype)
        net = _CausalNet(self.width)
        g = torch.Generator().manual_seed(self.seed)
        with torch.no_grad():
            for name, p in net.named_parameters():
                if name.endswith("bias"):
                    p.copy_(0.1 * torch.randn(p.shape, generator=g))
                else:
                    fan_in = p[0].numel()
                    p.copy_(torch.randn(p.shape, generator=g) * (2.0 / fan_in) ** 0.5)
        self.net = net.eval().to(self._dt).requires_grad_(False)
        h = hashlib.sha256()
        for name, p in sorted(self.net.state_dict().items()):
            h.update(name.encode())
            h.update(p.float().numpy().tobytes())
        self._fp = f"builtin-w{self.width}-s{self.seed}-{self.dtype}-{h.hexdigest()[:16]}"

    @property
    def fingerprint(self) -> str:
        return self._fp

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        check_clip(video)
        with torch.inference_mode():
            return self.net(video.to(self._dt)).float()


class CosmosTokenizerEncoder(VideoEncoder):
    """A local TorchScript Cosmos-Tokenizer CV4x8x8 ``encoder.jit``.

    ``dtype`` ``"bfloat16"`` (as in the thesis) or ``"float32"``; ``device`` as torch spells it. Each new input
    shape gets ``warmup`` (>= 3) calls before its first result is used. A TorchScript module that returns a tuple
    (the continuous tokenizer's convention) yields its first element."""

    def __init__(self, path: str, dtype: str = "bfloat16", device: str = "cpu", warmup: int = 3):
        if warmup < 3:
            raise ValueError(f"warmup must be >= 3 (Cosmos is bitwise reproducible only after 3 warm-up calls "
                             f"per input shape), got {warmup}")
        import os
        if not os.path.isfile(path):
            raise FileNotFoundError(f"Cosmos encoder {path!r} not found; pass the path of a local encoder.jit "
                                    "(e.g. --encoder cosmos:/models/Cosmos-Tokenizer-CV4x8x8/encoder.jit)")
        self.path, self.dtype, self.device, self.warmup = path, str(dtype), str(device), int(warmup)
        self._dt = _torch_dtype(dtype)
        self.module = torch.jit.load(path, map_location=self.device).eval().to(self._dt)
        self._warm: set[tuple[int, ...]] = set()
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        self._fp = f"cosmos-{self.dtype}-{h.hexdigest()[:16]}"

    @property
    def fingerprint(self) -> str:
        return self._fp

    def _call(self, x: torch.Tensor) -> torch.Tensor:
        out = self.module(x)
        if isinstance(out, (tuple, list)):
            out = out[0]
        return out

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        check_clip(video)
        x = video.to(device=self.device, dtype=self._dt)
        with torch.inference_mode():
            shape = tuple(x.shape)
            if shape not in self._warm:
                for _ in range(self.warmup):
                    self._call(x)
                self._warm.add(shape)
            out = self._call(x)
        t, h, w = video.shape[2:]
        want = (1, LATENT_CHANNELS, 1 + (t - 1) // TEMPORAL_STRIDE, h // SPATIAL_STRIDE, w // SPATIAL_STRIDE)
        if tuple(out.shape) != want:
            raise ValueError(f"{self.path} returned {tuple(out.shape)} for input {tuple(video.shape)}; a CV4x8x8 "
                             f"encoder must return {want}")
        return out.float().cpu()


def _torch_dtype(name: str):
    table = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}
    if name not in table:
        raise ValueError(f"encoder dtype {name!r} is not supported; use 'float32' or 'bfloat16'")
    return table[name]
