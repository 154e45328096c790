"""Prepped training frames in one memory-mapped file per demo file, shared by every training process on a machine
(``dynamem train --frames-cache DIR``; the study's ``frames_cache = true``).

A streamed run (``--stream-frames``) inflates each sampled frame's HDF5 chunk and runs ``prep_image`` on every
batch: about a quarter of a training step at the study's network. Holding the prepped frames instead costs 48 KiB a
step (float32 at 64 px) in each process, so two arms of the five-task run (191,153 samples) would hold 9 GiB each.
Here the prepped frames are written once, by whichever process comes first (the others wait on a lock), to
``DIR/<demo file>-<hash>-<side>px.f32`` with a JSON sidecar, and every process maps the same file read-only: the
pages live once, in the OS page cache, and a step reads its batch by indexing. The values are ``prep_image``'s
output itself, so the weights are bit for bit those of a held or streamed run
(``test_mapped_frames_train_bit_for_bit_as_held_ones``).

The sidecar records the demo file's size and modification time and each demo's name and length; a file that no
longer matches (demos appended, collected again) is rebuilt. The data file is complete before its sidecar is
written (both atomically), so a run killed while building leaves nothing that a later run would trust.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from dynamem.atomic import atomic_path, write_text

__all__ = ["FORMAT", "map_prepped"]

FORMAT = "dynamem-prepped-frames/1"
IMAGE_KEY = "obs/observation/image"
_CHUNK = 256        # frames inflated and prepped at a time while building


def _base(demo_path: Path, side: int) -> str:
    digest = hashlib.sha1(str(demo_path.resolve()).encode()).hexdigest()[:10]
    return f"{demo_path.stem}-{digest}-{side}px"


def _want(demo_path: Path, demos: Sequence[tuple[str, int]], side: int) -> dict:
    st = demo_path.stat()
    return {"format": FORMAT, "source": str(demo_path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
            "image_size": int(side), "demos": [[str(n), int(t)] for n, t in demos]}


def _build(demo_path: Path, demos: Sequence[tuple[str, int]], prep: Callable, data_path: Path) -> list[int]:
    """Write every demo's prepped frames, in order, to ``data_path`` (atomically); returns the per-frame shape."""
    import h5py
    import torch

    total = sum(t for _, t in demos)
    shape: list[int] | None = None
    mm = None
    with atomic_path(data_path) as tmp, h5py.File(demo_path, "r", rdcc_nbytes=0) as f, torch.no_grad():
        row = 0
        for name, length in demos:
            ds = f[f"data/{name}/{IMAGE_KEY}"]
            if ds.shape[0] != length:
                raise ValueError(f"{demo_path}:{name} has {ds.shape[0]} frames, the training data {length}")
            for i in range(0, length, _CHUNK):
                x = prep(torch.from_numpy(np.ascontiguousarray(ds[i:i + _CHUNK]))).numpy()
                if mm is None:
                    shape = list(x.shape[1:])
                    need = total * int(np.prod(shape)) * 4
                    free = shutil.disk_usage(data_path.parent).free
                    if need > free:
                        raise OSError(f"the prepped frames of {demo_path} take {need / 2**30:.1f} GiB and "
                                      f"{data_path.parent} has {free / 2**30:.1f} GiB free; give --frames-cache a "
                                      "folder with room, or read the frames with --stream-frames instead")
                    mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(total, *shape))
                mm[row:row + len(x)] = x
                row += len(x)
        assert mm is not None and row == total
        mm.flush()
        del mm
    assert shape is not None
    return shape


def map_prepped(demo_path: str | Path, demos: Sequence[tuple[str, int]], prep: Callable, side: int,
                cache_dir: str | Path, log: Callable[[str], None] = print) -> dict[str, np.ndarray]:
    """``demos``: (name, length) of the demo file's episodes in training order; ``prep``: the network's
    ``prep_image`` ((B, H, W, 3) uint8 torch -> (B, 3, h, w) float32); ``side``: its image size (part of the
    file name, so two sizes never share a file). Returns each demo's (T, 3, h, w) float32 frames, a view of
    the mapped file (built first if it is missing or stale)."""
    demo_path = Path(demo_path)
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    base = _base(demo_path, side)
    data_path, meta_path = cache_dir / f"{base}.npy", cache_dir / f"{base}.json"
    want = _want(demo_path, demos, side)
    with open(cache_dir / f"{base}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)        # one builder per file; the others wait and then map it
        try:
            have = json.loads(meta_path.read_text()) if meta_path.exists() and data_path.exists() else None
        except (OSError, ValueError):
            have = None
        if have is None or {k: v for k, v in have.items() if k != "frame_shape"} != want:
            if have is not None:
                log(f"frames cache {meta_path} is stale (its demo file changed); rebuilding it")
            meta_path.unlink(missing_ok=True)       # never a sidecar beside a data file being rewritten
            n = sum(t for _, t in demos)
            log(f"frames cache: prepping {n} frames of {demo_path} into {data_path}")
            shape = _build(demo_path, demos, prep, data_path)
            write_text(meta_path, json.dumps({**want, "frame_shape": shape}))
        # copy-on-write: torch takes the arrays as they are, and the pages stay the page cache's, shared, until
        # something writes to one (nothing here does)
        arr = np.load(data_path, mmap_mode="c")
        fcntl.flock(lock, fcntl.LOCK_UN)
    if arr.shape[0] != sum(t for _, t in demos):
        raise ValueError(f"{data_path} holds {arr.shape[0]} frames, its sidecar {sum(t for _, t in demos)}; "
                         f"delete both and train again")
    out, row = {}, 0
    for name, length in demos:
        out[name] = arr[row:row + length]
        row += length
    return out
