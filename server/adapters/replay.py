"""The ``replay`` backbone: ``dynamem serve replay --arg path=demos.h5`` serves the recorded actions of a demo file.

One demo per episode, one action per act. Which demo: begin with ``options={"demo": "demo_3"}`` (a name, or a
position in the file's demo order), else the demo whose recorded seed (and task, when the begin names one)
matches the begin's ``seed``. Which demos the file holds and in which order is
:class:`dynamem.memory.cache.DemoFile`'s rule (complete demos, by number), the same as the offline memory
cache's and sim_eval's ``DemoReader``'s, so position 3 is the same demo to all of them. Needs h5py; no robosuite.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from dynamem.memory.cache import DemoFile
from dynamem.protocol import ActionChunk, BadRequest, BasePolicy, EpisodeContext, PolicySpec

from . import register_backbone
from .scripted import ACTION_DIM, sim_spec

__all__ = ["ReplayPolicy", "list_demos", "load_demo_actions", "make_replay"]


def list_demos(path: str | Path) -> list[dict]:
    """The demos of a demo file as ``{"name", "index", "task", "seed", "length"}``, in :class:`DemoFile` order."""
    out = []
    with DemoFile(path) as f:
        for i, name in enumerate(f.names):
            g = f.data[name]
            task = g.attrs.get("task", f.task)
            seed = g.attrs.get("seed")
            out.append({"name": name, "index": i, "task": task.decode() if isinstance(task, bytes) else task,
                        "seed": None if seed is None else int(seed), "length": int(g["actions"].shape[0])})
    return out


def load_demo_actions(path: str | Path, name: str) -> np.ndarray:
    """(T, 7) float32 recorded actions of demo ``name``."""
    with DemoFile(path) as f:
        return np.asarray(f.group(name)["actions"][()], dtype=np.float32)


class ReplayPolicy(BasePolicy):
    """Serves the recorded actions of one demo per episode, one (1, 7) chunk per act (see the module docstring).

    After the recording ends it holds still (zero motion, the last gripper command) and says so in the
    reply info (``replay.exhausted``).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise ValueError(f"replay: no demo file at {self.path}; record one with `dynamem collect`")
        self.demos = list_demos(self.path)
        if not self.demos:
            raise ValueError(f"replay: {self.path} holds no complete demos")
        self._cache: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()
        self._spec = sim_spec(privileged=False)
        self._local: dict[str, Any] = {}

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def describe(self) -> dict:
        return {"backbone": "replay", "path": str(self.path), "demos": len(self.demos)}

    def _actions(self, name: str) -> np.ndarray:
        with self._lock:
            if name not in self._cache:
                self._cache[name] = load_demo_actions(self.path, name)
            return self._cache[name]

    def choose(self, task: str | None, seed: int | None, options: Mapping[str, Any]) -> dict:
        """The demo an episode replays (see the module docstring)."""
        want = options.get("demo") if options else None
        if want is not None:
            for d in self.demos:
                if str(want) in (d["name"], str(d["index"])):
                    return d
            raise BadRequest(f"replay: no demo {want!r} in {self.path}; it has "
                             f"{[d['name'] for d in self.demos][:10]}...")
        if seed is None:
            raise BadRequest("replay: begin the episode with seed=<recorded seed> or options={'demo': name}")
        hits = [d for d in self.demos if d["seed"] == int(seed) and (task is None or d["task"] in (None, task))]
        if not hits:
            have = sorted({(d["task"], d["seed"]) for d in self.demos}, key=str)[:12]
            raise BadRequest(f"replay: no demo of task {task!r} with seed {seed} in {self.path}; recorded "
                             f"(task, seed) pairs include {have}")
        return hits[0]

    def _start(self, demo: dict) -> dict:
        return {"demo": demo["name"], "actions": self._actions(demo["name"]), "t": 0}

    def setup_episode(self, ctx: EpisodeContext | None = None) -> None:
        if ctx is None:
            return
        ctx.state["replay"] = self._start(self.choose(ctx.task, ctx.seed, ctx.options))

    def release(self, ctx: EpisodeContext) -> None:
        ctx.state.pop("replay", None)

    def act(self, obs, ctx: EpisodeContext | None = None) -> ActionChunk:
        holder = ctx.state if ctx is not None else self._local
        st = holder.get("replay")
        if st is None:
            if ctx is not None:
                raise BadRequest("replay: this episode has no demo (begin it with seed= or options={'demo':...})")
            st = holder["replay"] = self._start(self.demos[0])
        acts, t = st["actions"], st["t"]
        st["t"] = t + 1
        if t < len(acts):
            a = acts[t]
            exhausted = False
        else:
            a = np.zeros(ACTION_DIM, np.float32)
            a[-1] = acts[-1, -1] if len(acts) else -1.0
            exhausted = True
        return ActionChunk(a.reshape(1, ACTION_DIM).copy(),
                           {"replay": {"demo": st["demo"], "t": t, "exhausted": exhausted}})


@register_backbone("replay")
def make_replay(path: str | None = None) -> ReplayPolicy:
    """``dynamem serve replay --arg path=demos.h5`` (``dynamem replay demos.h5 --serve replay`` passes it)."""
    if not path:
        raise ValueError("replay needs the demo file: --arg path=demos.h5")
    return ReplayPolicy(path)
