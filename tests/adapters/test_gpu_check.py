"""bench/gpu_check.py on a machine without CUDA or weights (this one: torch CPU, no LeRobot): it compares
nothing, says exactly that and what is missing, and still lists what it would compare (exit 0)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

SCRIPT = os.path.join(os.path.dirname(__file__), "..", "..", "bench", "gpu_check.py")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=120, check=False)


def test_nothing_compared_without_cuda_or_weights():
    import torch

    p = _run("--weights", "/no/such/checkpoint", "--openpi-url", "ws://127.0.0.1:9")
    assert p.returncode == 0, p.stderr
    assert p.stderr.startswith("gpu_check: no CUDA / no weights: nothing compared (")
    out = json.loads(p.stdout)
    assert out["compared"] is False and out["reason"] == "no CUDA / no weights: nothing compared"
    missing = " | ".join(out["missing"])
    if not torch.cuda.is_available():
        assert "no CUDA (torch " in missing
    assert "no weights ('/no/such/checkpoint'" in missing       # a path that is not there is not a hub id
    assert "openpi server" not in missing                       # that one was given
    assert any("in-process: LeRobot PI05Policy" in w for w in out["would_compare"])
    assert any("openpi-remote" in w for w in out["would_compare"])
    assert "Traceback" not in p.stderr


def test_no_arguments_names_every_missing_piece():
    p = _run()
    assert p.returncode == 0, p.stderr
    missing = json.loads(p.stdout)["missing"]
    assert any(m.startswith("no weights (--weights not given") for m in missing)
    assert any(m.startswith("no openpi server") for m in missing)
