"""The relabel pass behind ``dynamem train --upweight``: mark the steps of each demo where memory decides.

For each demo, the task's scripted expert and its *memoryless* version (the same phase machine with its memory
removed, :mod:`dynamem.sim_eval.experts`) are both fed the recorded observations; a step is memory-critical when the
memoryless expert's action differs from the recorded (full-expert) action by more than ``tol`` in any dimension.
That is where a policy without memory goes wrong: the put-back target after the press (PutBackBlock), the
press-again-or-confirm choice after each press (PressButtonN, BinFill), the drawer to re-open (ReopenDrawer),
and every step after the two have diverged. PickPlace marks nothing.

Writes a (T,) bool dataset ``memory_critical`` into every demo group (replacing an older one), so re-running is
idempotent; the demos' other data are not touched. Needs the demos' ``privileged/*`` keys (``dynamem collect``
records them) and the sim_eval tasks (robosuite) importable.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["KEY", "is_relabelled", "memory_critical", "relabel_file"]

KEY = "memory_critical"


def memory_critical(task: str, obs: dict[str, np.ndarray], actions: np.ndarray, prompt: str,
                    tol: float = 1e-3, expert_record: str | bytes | None = None) -> np.ndarray:
    """One demo's observations ``{key: (T, ...)}`` and recorded actions (T, A) -> (T,) bool. ``expert_record``: the
    file's ``data.attrs["expert"]`` (None: written before experts were recorded), so the memoryless expert is the
    one that wrote the demo (an expert that grasps at another wrist yaw would differ on every step)."""
    from dynamem.sim_eval.collect import recorded_expert

    memoryless = recorded_expert(task, expert_record, memoryless=True)
    memoryless.reset()
    T = len(actions)
    keys = [k for k in obs if k.startswith("privileged/") or k in ("observation/state", "observation/prev_action")]
    out = np.zeros(T, bool)
    for t in range(T):
        o = {k: obs[k][t] for k in keys}
        o["prompt"] = prompt
        a = np.asarray(memoryless.act(o), np.float32)
        out[t] = bool(np.abs(a - actions[t]).max() > tol)
    return out


def _read_obs(group, h5py) -> dict[str, np.ndarray]:
    obs: dict[str, np.ndarray] = {}

    def visit(key, node):
        if isinstance(node, h5py.Dataset):
            obs[key] = node[()]

    group.visititems(visit)
    return obs


def is_relabelled(path: str | Path) -> bool:
    """True when every complete demo of ``path`` already has ``memory_critical``."""
    from dynamem.memory.cache import DemoFile

    with DemoFile(path) as demos:
        return all(KEY in demos.group(n) for n in demos.names)


def relabel_file(path: str | Path, tol: float = 1e-3) -> dict:
    """Write ``memory_critical`` into every complete demo of ``path``; -> {"demos", "steps", "marked"}."""
    import h5py
    from dynamem.memory.cache import DemoFile

    path = Path(path)
    with h5py.File(path, "r") as f:
        task = f["data"].attrs.get("task") or json.loads(f["data"].attrs["env_args"])["env_name"]
        task = task.decode() if isinstance(task, bytes) else str(task)
        record = f["data"].attrs.get("expert")
    with DemoFile(path) as demos:
        names = list(demos.names)
    steps = marked = 0
    with h5py.File(path, "r+") as f:
        for name in names:
            g = f["data"][name]
            obs = _read_obs(g["obs"], h5py)
            prompt = g.attrs["instruction"]
            prompt = prompt.decode() if isinstance(prompt, bytes) else str(prompt)
            crit = memory_critical(task, obs, np.asarray(g["actions"][()], np.float32), prompt, tol, record)
            if KEY in g:
                del g[KEY]
            g.create_dataset(KEY, data=crit)
            steps += len(crit)
            marked += int(crit.sum())
        f.flush()
    return {"file": str(path), "task": task, "demos": len(names), "steps": steps, "marked": marked}
