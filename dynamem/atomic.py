"""Files that are either the old version or the whole new one: write beside, then rename.

Every file that a later run trusts by its existence (a checkpoint, a cache, a demo part, a results summary, a run
plan, a video, a report) is written through :func:`atomic_path`: the writer fills a hidden temporary file in the
same folder, and only a clean finish renames it onto the real name with :func:`os.replace`, which is atomic on one
filesystem. A process killed or failing halfway leaves the previous file untouched (or no file at all), never half
a file that a resumed study or eval would take for a finished one; on an exception the temporary file is removed.

The temporary name is ``.STEM.PID.partSUFFIX``: hidden, unique per process (two workers writing the same target
do not share a temporary file), and it keeps the target's suffix, because some writers pick the format from it
(imageio's MP4, matplotlib's PNG). :func:`is_partial` recognises such a name, so a folder scan can skip or sweep
up what a killed writer left behind.

A process that stops (Ctrl-C, a scheduler's SIGTERM, an out-of-memory kill) is covered by the rename alone. A
machine that stops (a power cut, a kernel panic, a node reclaimed by the cluster) is covered too: the temporary
file's data is flushed to the disk (``os.fsync``) before the rename, and the folder's entry after it, so the new
name never points at a file whose blocks were not yet written (ext4 and XFS may otherwise keep the rename and lose
the data, leaving an empty file under the real name). The flushes cost a few milliseconds a file; the writes
here are checkpoints, caches, demo files and summaries, not per-step traffic.

The file gets the permissions a plain ``open(path, "w")`` would give it (0666 less the process's umask), whatever
the writer library chose: safetensors creates its file 0600, which would leave a checkpoint unreadable to a policy
server or a colleague running as another user of a shared cluster folder.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_PARTIAL = re.compile(r"^\..+\.\d+\.part(\.[^.]*)?$")


def _umask() -> int:
    """The process's umask, read without changing it (Linux: /proc/self/status; elsewhere set and put back)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def partial_path(path: str | os.PathLike[str]) -> Path:
    """The temporary name that :func:`atomic_path` writes ``path`` through in this process."""
    p = Path(path)
    return p.with_name(f".{p.stem}.{os.getpid()}.part{p.suffix}")


def is_partial(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a temporary file of :func:`atomic_path` (what a killed writer leaves behind)."""
    return bool(_PARTIAL.match(Path(path).name))


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, make_parents: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a clean exit rename it onto ``path``, on an exception remove it.

    The caller writes the whole file to the yielded path (any library that takes a file name will do). The folder
    is made unless ``make_parents`` is false. A writer that raises leaves the old ``path`` exactly as it was.
    """
    target = Path(path)
    if make_parents:
        target.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(target)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        _fsync(tmp)
        os.replace(tmp, target)
        _fsync(target.parent)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    """Flush ``path`` (a file the writer has closed, or a folder) to the disk. A file opened read-only is enough:
    fsync flushes the inode's dirty pages whoever wrote them."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_text(path: str | os.PathLike[str], text: str, *, make_parents: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; -> the path."""
    with atomic_path(path, make_parents=make_parents) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes(path: str | os.PathLike[str], data: bytes, *, make_parents: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; -> the path."""
    with atomic_path(path, make_parents=make_parents) as tmp:
        tmp.write_bytes(data)
    return Path(path)
