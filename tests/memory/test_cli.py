"""The memory verbs as real processes (`python -m dynamem.memory.cli`) and the serve-flag helpers."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest
from dynamem.memory import cli
from dynamem.memory.banks import MultiBankConfig
from dynamem.memory.cache import read_cache
from dynamem.memory.middleware import DynaMem
from membackbones import RecordingBackbone


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "dynamem.memory.cli", *args], capture_output=True, text=True,
                       timeout=120, check=False)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_cache_and_inspect_verbs(episode_file, tmp_path):
    out = run_cli("memory", "cache", episode_file, "-o", str(tmp_path / "c.h5"), "--memory", "tokenmerge", "--quiet")
    assert out["episodes"] == 2 and out["writes"] >= 10 and out["bank"] == "tokenmerge"
    attrs, caches = read_cache(str(tmp_path / "c.h5"))
    assert json.loads(attrs["config"])["bank"]["type"] == "tokenmerge"
    png = tmp_path / "o.png"
    info = run_cli("memory", "inspect", str(tmp_path / "c.h5"), "--episode", "1", "-o", str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert info["writes"] == caches[1].write_steps.tolist()


def test_inspect_refuses_a_missing_episode(episode_file, tmp_path):
    run_cli("memory", "cache", episode_file, "-o", str(tmp_path / "c.h5"), "--episodes", "0", "--quiet")
    p = subprocess.run([sys.executable, "-m", "dynamem.memory.cli", "memory", "inspect", str(tmp_path / "c.h5"),
                        "--episode", "3"], capture_output=True, text=True, timeout=60, check=False)
    assert p.returncode != 0 and "has 1 episode" in p.stderr


def serve_args(*argv):
    p = argparse.ArgumentParser()
    cli.add_serve_args(p)
    return p.parse_args(list(argv))


def test_wrap_from_args():
    inner = RecordingBackbone("latents")
    assert cli.wrap_from_args(inner, serve_args()) is inner
    assert cli.wrap_from_args(inner, serve_args("--memory", "none")) is inner
    w = cli.wrap_from_args(inner, serve_args("--memory", "multibank", "--zero-memory"))
    assert isinstance(w, DynaMem) and w.inner is inner
    assert isinstance(w.config.bank, MultiBankConfig) and w.config.zero_memory
    w = cli.wrap_from_args(inner, serve_args("--memory", "dynamem", "--encoder", "cosmos:/m/encoder.jit"))
    assert w.config.encoder.path == "/m/encoder.jit" and w.config.encoder.dtype == "bfloat16"
    with pytest.raises(SystemExit):
        serve_args("--memory", "lstm")


def test_memory_config_file_and_toml_table(tmp_path):
    f = tmp_path / "mem.json"
    f.write_text(json.dumps({"bank": {"type": "multibank", "n_banks": 2}, "anchors": {"debounce": 3}}))
    w = cli.wrap_from_args(RecordingBackbone(None), serve_args("--memory-config", str(f)))
    assert w.config.bank == MultiBankConfig(n_banks=2) and w.config.anchors.debounce == 3
    args = serve_args()
    cli.merge_config(args, {"memory": "slot", "zero_memory": True, "window": 9})
    w = cli.wrap_from_args(RecordingBackbone(None), args)
    assert w.config.bank.name == "slot" and w.config.zero_memory and w.config.window == 9
    with pytest.raises(ValueError, match="unknown key"):
        cli.config_from_args(argparse.Namespace(memory=None, memory_config=None, _memory_table={"nope": 1}))


def test_cache_verb_takes_the_servers_meta_config(episode_file, tmp_path):
    """A server's meta.memory (minus mode and fingerprint) is its MemoryConfig: sim_eval's replay builds its cache
    from it in process (config_from_meta), a user passes it to the verb as --memory-config; both match the
    server's config and encoder."""
    from dynamem.memory.cache import cache_encoder, config_from_meta
    from dynamem.memory.config import EncoderConfig, MemoryConfig

    cfg = MemoryConfig(bank=MultiBankConfig(n_banks=2, n_slots=4), encoder=EncoderConfig(width=16))
    meta = DynaMem(RecordingBackbone(None), cfg).describe()["memory"]
    assert config_from_meta(meta) == cfg
    assert cache_encoder(config_from_meta(meta)).fingerprint == meta["encoder_fingerprint"]
    f = tmp_path / "meta.json"
    derived = ("mode", "encoder_fingerprint", "step_keys")
    f.write_text(json.dumps({k: v for k, v in meta.items() if k not in derived}))
    run_cli("memory", "cache", episode_file, "-o", str(tmp_path / "c.h5"), "--memory-config", str(f), "--quiet",
            "--episodes", "0")
    attrs, _ = read_cache(str(tmp_path / "c.h5"))
    assert MemoryConfig.from_json(attrs["config"]) == cfg
    assert attrs["encoder"] == meta["encoder_fingerprint"]


def test_cache_verb_refuses_a_file_without_complete_demos(episode_file, tmp_path):
    """Every demo lacks the 'complete' attribute (a file from another tool, or a collect killed mid-append):
    the verb says what to fix instead of caching nothing or the half-written demo."""
    import shutil

    import h5py

    f = tmp_path / "incomplete.h5"
    shutil.copy(episode_file, f)
    with h5py.File(f, "a") as h:
        for g in h["data"].values():
            del g.attrs["complete"]
    p = subprocess.run([sys.executable, "-m", "dynamem.memory.cli", "memory", "cache", str(f), "-o",
                        str(tmp_path / "c.h5")], capture_output=True, text=True, timeout=60, check=False)
    assert p.returncode != 0 and "none of its 2 demo(s) is complete" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "c.h5").exists()
