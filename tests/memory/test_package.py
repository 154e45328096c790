"""Import weight and CLI registration of dynamem.memory."""

from __future__ import annotations

import subprocess
import sys


def test_import_does_not_pull_torch_or_h5py():
    code = ("import sys, dynamem.memory as m; from dynamem.memory import MemoryConfig, AnchorDetector, "
            "AppendOnlyBank; MemoryConfig(); heavy = [x for x in ('torch', 'h5py', 'matplotlib') if x in "
            "sys.modules]; print(heavy); sys.exit(1 if heavy else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stdout + r.stderr


def test_main_cli_has_the_memory_verbs_and_serve_flags():
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "memory", "cache", "--help"], capture_output=True,
                       text=True, timeout=60, check=False)
    assert r.returncode == 0 and "EPISODES.h5" in r.stdout and "--memory" in r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "serve", "--help"], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 0 and "--zero-memory" in r.stdout and "cosmos:PATH" in r.stdout, r.stderr
