"""dynamem.atomic: a file is the old version or the whole new one, including when the writer is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dynamem.atomic import atomic_path, is_partial, partial_path, write_bytes, write_text


def test_a_write_lands_whole_in_a_new_folder_and_leaves_nothing_beside_it(tmp_path):
    path = tmp_path / "new" / "folder" / "summary.json"
    assert write_text(path, '{"a": 1}') == path
    assert path.read_text() == '{"a": 1}'
    assert [p.name for p in path.parent.iterdir()] == ["summary.json"]
    write_bytes(path, b"second")
    assert path.read_bytes() == b"second" and len(list(path.parent.iterdir())) == 1


def test_a_writer_that_fails_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(b"old weights")
    with pytest.raises(OSError, match="disk full"), atomic_path(path) as tmp:
        tmp.write_bytes(b"half of the new")
        raise OSError("disk full")
    assert path.read_bytes() == b"old weights"
    assert [p.name for p in tmp_path.iterdir()] == ["model.safetensors"]
    fresh = tmp_path / "fresh.h5"
    with pytest.raises(KeyboardInterrupt), atomic_path(fresh) as tmp:
        tmp.write_bytes(b"x")
        raise KeyboardInterrupt
    assert not fresh.exists() and [p.name for p in tmp_path.iterdir()] == ["model.safetensors"]


def test_the_temporary_name_is_hidden_per_process_and_keeps_the_suffix(tmp_path):
    tmp = partial_path(tmp_path / "seed000003-success.mp4")
    assert tmp.parent == tmp_path and tmp.name == f".seed000003-success.{os.getpid()}.part.mp4"
    assert is_partial(tmp) and is_partial(partial_path(tmp_path / "Makefile"))
    for name in ("seed_3.h5", "model.safetensors", ".hidden", "a.part", ".a.part.h5", "x.123.part.h5"):
        assert not is_partial(tmp_path / name), name
    with pytest.raises(FileNotFoundError), atomic_path(tmp_path / "no" / "such" / "x", make_parents=False) as t:
        t.write_text("x")


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    from dynamem.atomic import atomic_path
    with atomic_path(sys.argv[1]) as tmp:
        with open(tmp, "wb") as f:
            f.write(b"half of the new demo")
            f.flush()
            print(tmp, flush=True)
            time.sleep(60)
""")


def test_a_writer_killed_halfway_leaves_the_old_file_and_collect_sweeps_its_temporary(tmp_path):
    """SIGKILL runs no cleanup: the target stays the old file, the hidden temporary stays behind, and the next
    ``dynamem collect`` on that output removes it before it looks for finished demos."""
    from dynamem.sim_eval.collect import _parts_dir

    out = tmp_path / "demos.h5"
    parts = tmp_path / "demos.h5.parts"
    parts.mkdir()
    target = parts / "seed_7.h5"
    target.write_bytes(b"a finished demo")
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(target)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().strip()
        assert line and is_partial(line), line
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        proc.kill()
        proc.stdout.close()
    assert target.read_bytes() == b"a finished demo"
    assert sorted(p.name for p in parts.iterdir()) == sorted(["seed_7.h5", os.path.basename(line)])
    assert _parts_dir(out) == parts
    assert [p.name for p in parts.iterdir()] == ["seed_7.h5"]


def test_the_data_reaches_the_disk_before_the_rename_and_the_folder_entry_after_it(tmp_path, monkeypatch):
    """A power cut must not leave the real name on a file whose blocks were never written: the temporary file is
    fsynced (with its full contents) before ``os.replace``, the folder after it; a failing writer renames nothing
    and flushes no folder entry. The spies record what the real calls see and then make them."""
    from dynamem import atomic

    events: list[tuple[str, str, bytes | None]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        where = os.readlink(f"/proc/self/fd/{fd}")
        events.append(("fsync", where, Path(where).read_bytes() if os.path.isfile(where) else None))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(src), None))
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    path = tmp_path / "run.json"
    write_text(path, '{"steps": 4000}')
    tmp = str(partial_path(path))
    assert events == [("fsync", tmp, b'{"steps": 4000}'), ("replace", tmp, None), ("fsync", str(tmp_path), None)]
    events.clear()
    with pytest.raises(OSError, match="disk full"), atomic_path(path) as t:
        t.write_bytes(b"half")
        raise OSError("disk full")
    assert events == [] and path.read_text() == '{"steps": 4000}'


def test_a_written_file_gets_the_umask_permissions_whatever_the_writer_chose(tmp_path):
    """A writer library that creates its file 0600 (safetensors does) still leaves a file that a plain open()
    would have made: 0644 under umask 022, so a server or colleague running as another user can read a
    checkpoint; a stricter umask (077) is kept. A real safetensors checkpoint is checked too."""
    old = os.umask(0o022)
    try:
        path = tmp_path / "x.bin"
        with atomic_path(path) as tmp:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o600))
        assert path.stat().st_mode & 0o777 == 0o644
        os.umask(0o077)
        write_text(path, "private")
        assert path.stat().st_mode & 0o777 == 0o600
        os.umask(0o022)
        torch = pytest.importorskip("torch")
        from dynamem.memvla.checkpoint import save_checkpoint
        from dynamem.memvla.model import MemVLAConfig, MemVLANet

        torch.manual_seed(0)
        ckpt = tmp_path / "model.safetensors"
        save_checkpoint(ckpt, MemVLANet(MemVLAConfig(prompts=("pick",))))
        assert ckpt.stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)
