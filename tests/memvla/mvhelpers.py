"""Tiny demo files in the `dynamem collect` layout and their offline caches, for the memvla tests.

The demos are the synthetic recorded episodes of :mod:`dynamem.memory.synthetic` (frames in which gripper, position
and stage are visible, designed so the R5* detector fires), written with every dataset and attribute
``dynamem collect`` writes: a real collect needs a successful expert episode (hundreds of rendered steps), which
takes minutes on the shared CPU, while these two files take well under a second.
"""

from __future__ import annotations

import json

import numpy as np

MEM_CONFIGS = {
    "dynamem": {"bank": {"type": "dynamem", "capacity": 8}, "encoder": {"width": 16}},
    "multibank": {"bank": {"type": "multibank", "n_banks": 2, "n_slots": 4}, "encoder": {"width": 16}},
    "tokenmerge": {"bank": {"type": "tokenmerge", "capacity": 6}, "encoder": {"width": 16}},
    "slot": {"bank": {"type": "slot", "n_slots": 4, "dim": 64}, "encoder": {"width": 16}},
}
PROMPTS = ("press the red button two times, then press the green button",
           "pick up the orange block and place it on the blue square")


def write_demo_file(path: str, n: int = 2, size: int = 64, seed0: int = 0) -> None:
    """``n`` synthetic demos, alternating the two prompts; demo_1 marks steps 100..139 as memory-critical."""
    import h5py
    from dynamem.memory.synthetic import synthetic_episode

    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Synthetic", "type": 1, "env_kwargs": {"image_size": size}})
        data.attrs["task"] = "Synthetic"
        data.attrs["failed_seeds"] = np.zeros(0, dtype=np.int64)
        for i in range(n):
            ep, actions = synthetic_episode(size=size, seed=seed0 + i, name=f"demo_{i}")
            T = len(ep)
            g = data.create_group(f"demo_{i}")
            g.create_dataset("obs/observation/image", data=ep.frames)
            g.create_dataset("obs/observation/state", data=ep.states)
            g.create_dataset("obs/observation/prev_action", data=ep.prev_actions)
            g.create_dataset("actions", data=actions.astype(np.float32))
            g.create_dataset("states", data=np.zeros((T, 3)))
            g.create_dataset("rewards", data=np.zeros(T, np.float32))
            dones = np.zeros(T, np.uint8)
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
            stage = np.searchsorted(np.asarray(ep.stage_steps), np.arange(T), side="right").astype(np.int16)
            g.create_dataset("stage_flags", data=np.zeros((T, 2), bool))
            g.create_dataset("stage", data=stage)
            g.create_dataset("fail", data=np.zeros(T, bool))
            if i == 1:
                crit = np.zeros(T, bool)
                crit[100:140] = True
                g.create_dataset("memory_critical", data=crit)
            g.attrs["seed"] = seed0 + i
            g.attrs["instruction"] = PROMPTS[i % 2]
            g.attrs["stage_names"] = json.dumps(["grasp", "release"])
            g.attrs["stage_steps"] = np.asarray(ep.stage_steps, dtype=np.int64)
            g.attrs["num_samples"] = T
            g.attrs["success"] = True
            g.attrs["complete"] = True


def make_dataset(tmp_path, bank: str = "dynamem", n: int = 2):
    """-> (demo path, cache path, memory config path, MemoryConfig)."""
    from dynamem.memory.cache import build_cache_file
    from dynamem.memory.config import MemoryConfig

    demos = tmp_path / f"demos_{bank}.h5"
    write_demo_file(str(demos), n)
    cfg_path = tmp_path / f"memory_{bank}.json"
    cfg_path.write_text(json.dumps(MEM_CONFIGS[bank]))
    cfg = MemoryConfig.from_json(cfg_path.read_text())
    cache = tmp_path / f"cache_{bank}.h5"
    build_cache_file(str(demos), str(cache), cfg)
    return str(demos), str(cache), str(cfg_path), cfg


def episode_obs(demos: str, i: int) -> list[dict]:
    """The client-side observations of demo i (what a robot would send), prompt included."""
    from dynamem.sim_eval.demos import DemoReader

    with DemoReader(demos) as r:
        d = r[i]
    keys = ("observation/image", "observation/state", "observation/prev_action")
    return [{**{k: d.obs[k][t] for k in keys}, "prompt": d.instruction} for t in range(len(d))]


def train_cli(demos: str, cache: str, out, *extra: str, timeout: float = 300) -> dict:
    """Run the real `dynamem train` verb in a subprocess; -> its summary (the last stdout line, JSON)."""
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "dynamem.cli", "train", "--demos", demos, "--cache", cache, "--out", str(out),
           "--no-progress", "--threads", "1", *extra]
    r = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])
