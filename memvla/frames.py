"""Prepped training frames in one memory-mapped file per demo file, shared by every training process on a machine
(``dynamem train --frames-cache DIR``; the study's ``frames_cache = true``).

A streamed run (``--stream-frames``) inflates each sampled frame's HDF5 chunk and runs ``prep_image`` on every
batch: about a quarter of a training step at the study's network. Holding the prepped frames instead costs 48 KiB a
step (float32 at 64 px) in each process, so two arms of the five-task run (191,153 samples) would hold 9 GiB each.
Here the prepped frames are written once, by whichever process comes first (the others wait on a lock), to
``DIR/<demo file>-<hash>-<side>px.npy`` with a JSON sidecar, and every process maps the same file (copy-on-write,
never written): the pages live once, in the OS page cache, and a step reads its batch by indexing. The values are ``prep_image``'s
output itself, so the weights are bit for bit those of a held or streamed run
(``test_mapped_frames_train_bit_for_bit_as_held_ones``).

The sidecar records the demo file's inode, size and modification time and each demo's name and length, and on
every use the first and last frames are prepped again and compared bit for bit with the file (which catches a
changed ``prep_image`` or frames rewritten in place); a file that no longer matches (demos appended, collected
again) is rebuilt. The data file is allocated in full before it is written (a disk that fills up fails with
ENOSPC, not a SIGBUS from the mapping), and it is complete before its sidecar is written (both atomically), so a
run killed while building leaves nothing that a later run would trust; a killed builder's temporary file is
removed by the next builder.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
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
    return {"format": FORMAT, "source": str(demo_path.resolve()), "inode": st.st_ino, "size": st.st_size,
            "mtime_ns": st.st_mtime_ns, "image_size": int(side), "demos": [[str(n), int(t)] for n, t in demos]}


def _size(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def _no_room(demo_path: Path, folder: Path, need: int, free: int) -> OSError:
    return OSError(f"the prepped frames of {demo_path} take {_size(need)} and {folder} has {_size(free)} free; "
                   "make that much room there or give --frames-cache another folder, or "
                   "train without --frames-cache (a study: frames_cache = false, with stream_frames = true to read "
                   "the frames from the demo files instead)")


def _build(demo_path: Path, demos: Sequence[tuple[str, int]], prep: Callable, data_path: Path) -> list[int]:
    """Write every demo's prepped frames, in order, to ``data_path`` (atomically); returns the per-frame shape."""
    import h5py
    import torch

    total = sum(t for _, t in demos)
    shape: list[int] | None = None
    mm = None
    try:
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
                            raise _no_room(demo_path, data_path.parent, need, free)
                        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(total, *shape))
                        with open(tmp, "r+b") as fh:     # the blocks now: ENOSPC here, never a SIGBUS mid-write
                            try:
                                os.posix_fallocate(fh.fileno(), 0, os.fstat(fh.fileno()).st_size)
                            except OSError as exc:
                                raise _no_room(demo_path, data_path.parent, need,
                                               shutil.disk_usage(data_path.parent).free) from exc
                    mm[row:row + len(x)] = x
                    row += len(x)
            assert mm is not None and row == total
            mm.flush()
    finally:
        mm = None       # never keep a mapping of the removed temporary file alive through a traceback
    assert shape is not None
    return shape


def _matches(demo_path: Path, demos: Sequence[tuple[str, int]], prep: Callable, arr: np.ndarray,
             shape: list[int]) -> bool:
    """The mapped file's first and last frames equal ``prep`` of the demo file's, bit for bit (and its shape is
    the sidecar's): a changed ``prep_image`` or frames rewritten in place show here."""
    import h5py
    import torch

    if arr.dtype != np.float32 or list(arr.shape[1:]) != list(shape) or arr.shape[0] != sum(t for _, t in demos):
        return False
    (first, _), (last, n_last) = demos[0], demos[-1]
    with h5py.File(demo_path, "r", rdcc_nbytes=0) as f, torch.no_grad():
        a = prep(torch.from_numpy(np.ascontiguousarray(f[f"data/{first}/{IMAGE_KEY}"][:1]))).numpy()
        b = prep(torch.from_numpy(np.ascontiguousarray(f[f"data/{last}/{IMAGE_KEY}"][n_last - 1:n_last]))).numpy()
    return bool(np.array_equal(a[0], arr[0]) and np.array_equal(b[0], arr[-1]))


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
        try:                                     # one builder per file; the others wait and then map it
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"frames cache: waiting for another process to finish {data_path}")
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            have = json.loads(meta_path.read_text()) if meta_path.exists() and data_path.exists() else None
        except (OSError, ValueError):
            have = None
        arr = None
        if have is not None and {k: v for k, v in have.items() if k != "frame_shape"} == want:
            # copy-on-write: torch takes the arrays as they are, and the pages stay the page cache's, shared,
            # until something writes to one (nothing here does)
            arr = np.load(data_path, mmap_mode="c")
            if not _matches(demo_path, demos, prep, arr, have.get("frame_shape", [])):
                log(f"frames cache {data_path} does not hold what prep_image makes of {demo_path} now; rebuilding it")
                arr = None
        elif have is not None:
            log(f"frames cache {meta_path} is stale (its demo file or demo list changed); rebuilding it")
        if arr is None:
            meta_path.unlink(missing_ok=True)       # never a sidecar beside a data file being rewritten
            for left in cache_dir.glob(f".{base}.*.part.npy"):   # a killed builder's (we hold the lock)
                left.unlink(missing_ok=True)
            n = sum(t for _, t in demos)
            log(f"frames cache: prepping {n} frames of {demo_path} into {data_path}")
            shape = _build(demo_path, demos, prep, data_path)
            write_text(meta_path, json.dumps({**want, "frame_shape": shape}))
            arr = np.load(data_path, mmap_mode="c")
        fcntl.flock(lock, fcntl.LOCK_UN)
    out, row = {}, 0
    for name, length in demos:
        out[name] = arr[row:row + length]
        row += length
    return out
