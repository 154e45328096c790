"""The whole memvla pipeline on a real robosuite demo (slow: one scripted-expert episode is rendered):
`dynamem collect` -> `dynamem memory cache` -> `dynamem train` -> `dynamem serve memvla --memory dynamem`, and the
served actions equal the training path's bit for bit on that demo's observations."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("robosuite")
torch.set_num_threads(1)

from mvhelpers import train_cli
from serverprocs import make_client, start_server

pytestmark = pytest.mark.slow


def _cli(*args, timeout=900):
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", *args], check=False, capture_output=True, text=True,
                       timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return r


def test_collect_cache_train_serve(tmp_path):
    from dynamem.memvla.train import load_training_data, sample_obs
    from dynamem.server.adapters.memvla import MemVLAPolicy
    from dynamem.sim_eval.demos import DemoReader

    demos, cache = str(tmp_path / "pp.h5"), str(tmp_path / "pp.cache.h5")
    cfg = tmp_path / "memory.json"
    cfg.write_text(json.dumps({"bank": {"type": "dynamem", "capacity": 32}, "encoder": {"width": 16}}))
    _cli("collect", "PickPlace", "--episodes", "1", "--image-size", "64", "--cameras", "agentview", "-o", demos,
         "--no-progress")
    _cli("memory", "cache", demos, "-o", cache, "--memory-config", str(cfg), "--quiet")
    train_cli(demos, cache, tmp_path / "run", "--steps", "2", "--batch-size", "4", "--dim", "32")
    ckpt = str(tmp_path / "run" / "model.safetensors")

    with DemoReader(demos) as r:
        d = r[0]
    keys = ("observation/image", "observation/state", "observation/prev_action",
            *(k for k in d.obs if k.startswith("privileged/")))      # the scene vector's keys
    n = min(60, len(d))
    obs = [{**{k: d.obs[k][t] for k in keys}, "prompt": d.instruction} for t in range(n)]
    sp = start_server("memvla", "--arg", f"checkpoint={ckpt}", "--arg", "threads=1", "--memory", "dynamem",
                      "--memory-config", str(cfg), "--max-batch", "1", env={"OMP_NUM_THREADS": "1"})
    try:
        c = make_client(sp, timeout_s=30.0)
        c.begin("pp-0")
        served = [c.act(o).actions for o in obs]
        c.end()
        c.close()
    finally:
        sp.stop()
    data = load_training_data([demos], [cache])
    assert int(data.episodes[0].reads.version[n - 1]) >= 1         # the bank was written within the steps served
    pol = MemVLAPolicy(ckpt, threads=1)
    for t in range(n):
        a = pol.act(sample_obs(data.episodes[0], t, zeroed=False)).actions
        assert a.tobytes() == np.asarray(served[t]).tobytes(), t
