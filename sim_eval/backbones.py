"""Built-in backbones that make the evaluation pipeline real without a trained model.

The server reaches these by name only (``server/adapters/__init__.py`` maps ``scripted``,
``scripted-memoryless`` and ``replay`` to the factories below), so the server never imports sim_eval at
package import, and sim_eval never imports the server.

- ``scripted``: the task's scripted expert (``TaskClass.make_expert()``), run on the server from the
  observation dict (it reads ``privileged/*`` keys); one expert per episode, kept in
  ``ctx.state["scripted"]``. The task comes from the client's ``begin(task=...)`` (or the ``task=`` factory
  argument as a default). An expert is closed-loop per step, so the chunk is one action long: with
  ``ActionChunkBroker(replan=5)`` the client still asks every step (``min(replan, chunk_len)``).
- ``scripted-memoryless``: the same with the expert's memory removed (``make_expert(memoryless=True)``);
  it scores near each task's memoryless ceiling, the first "memory matters" signal through the pipeline.
- ``replay``: serves the recorded actions of one demo of an HDF5 file written by ``dynamem collect``
  (``--arg path=demos.h5``), one action per act. Which demo: begin ``options={"demo": "demo_3"}`` (or an
  index), else the demo whose recorded seed (and task, when given) matches the begin's ``seed``.

Backbones that read privileged simulator state say so in their spec with the optional marker key
``privileged/`` (:data:`PRIVILEGED_MARKER`); rollout clients send ``privileged/*`` keys only to such servers.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from dynamem.protocol import ActionChunk, ArraySpec, BadRequest, BasePolicy, EpisodeContext, PolicySpec

__all__ = [
    "PRIVILEGED_MARKER",
    "ReplayPolicy",
    "ScriptedPolicy",
    "list_demos",
    "load_demo_actions",
    "make_replay",
    "make_scripted",
    "make_scripted_memoryless",
    "wants_privileged",
]

PRIVILEGED_MARKER = "privileged/"
ACTION_DIM = 7


def wants_privileged(spec: PolicySpec) -> bool:
    """True when a server's spec declares that its backbone reads ``privileged/*`` observation keys."""
    return any(k.startswith(PRIVILEGED_MARKER) for k in spec.observation)


def _spec(privileged: bool) -> PolicySpec:
    obs = {"observation/state": ArraySpec((8,), "float32"), "prompt": ArraySpec((), "str", required=False)}
    if privileged:
        obs[PRIVILEGED_MARKER] = ArraySpec((None,), "float32", required=False)
    return PolicySpec(observation=obs, action_dim=ACTION_DIM, chunk_len=1, control_hz=20.0)


class ScriptedPolicy(BasePolicy):
    """The task's scripted expert behind the BasePolicy contract (see the module docstring).

    ``act`` returns a (1, 7) float32 chunk. Per-episode state (the expert object) lives in
    ``ctx.state["scripted"]``; used outside a server (``ctx=None``) it keeps one implicit episode.
    """

    def __init__(self, memoryless: bool = False, task: str | None = None):
        self.memoryless = bool(memoryless)
        self.default_task = task
        self._spec = _spec(privileged=True)
        self._local: dict[str, Any] = {}
        if task is not None:
            self._task_class(task)  # fail at start-up, not at the first episode

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def describe(self) -> dict:
        return {"backbone": "scripted-memoryless" if self.memoryless else "scripted",
                "memoryless": self.memoryless, "default_task": self.default_task}

    @staticmethod
    def _task_class(name: str):
        from dynamem.sim_eval.tasks import get_task_class  # robosuite: only on servers hosting experts

        try:
            return get_task_class(name)
        except ValueError as exc:
            raise BadRequest(str(exc)) from None

    def _new_expert(self, task: str | None):
        name = task or self.default_task
        if not name:
            raise BadRequest("the scripted backbone needs the task: begin the episode with task=<TaskName> "
                             "(or start the server with --arg task=<TaskName>)")
        expert = self._task_class(name).make_expert(memoryless=self.memoryless)
        expert.reset()
        return {"task": name, "expert": expert, "steps": 0}

    def setup_episode(self, ctx: EpisodeContext | None = None) -> None:
        state = self._new_expert(ctx.task if ctx is not None else None)
        (ctx.state if ctx is not None else self._local)["scripted"] = state

    def release(self, ctx: EpisodeContext) -> None:
        ctx.state.pop("scripted", None)

    def act(self, obs, ctx: EpisodeContext | None = None) -> ActionChunk:
        holder = ctx.state if ctx is not None else self._local
        state = holder.get("scripted")
        if state is None:
            state = holder["scripted"] = self._new_expert(ctx.task if ctx is not None else None)
        missing = [k for k in ("observation/state",) if k not in obs]
        if missing or not any(k.startswith(PRIVILEGED_MARKER) for k in obs):
            raise BadRequest("the scripted expert acts from privileged simulator state: send the task's "
                             "'privileged/*' observation keys (TaskConfig(privileged=True))")
        try:
            a = np.asarray(state["expert"].act(obs), dtype=np.float32).reshape(1, ACTION_DIM)
        except KeyError as exc:
            raise BadRequest(f"the {state['task']} expert needs observation key {exc.args[0]!r}; is this "
                             f"episode really {state['task']}?") from None
        state["steps"] += 1
        return ActionChunk(np.clip(a, -1.0, 1.0), {"scripted": {"task": state["task"]}})


# --------------------------------------------------------------------------------------------- replay
def list_demos(path: str | Path) -> list[dict]:
    """Every demo of an HDF5 demo file: ``{"name", "index", "task", "seed", "length"}``, in file order."""
    h5py = _h5py()
    out = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: not a demo file (no 'data' group); write one with `dynamem collect`")
        data = f["data"]
        file_task = _file_task(data)
        complete = [n for n in _demo_names(data) if data[n].attrs.get("complete", True)]
        for i, name in enumerate(complete):
            g = data[name]
            task = _attr_str(g.attrs, ("task", "env_name", "env")) or file_task
            seed = g.attrs.get("seed")
            out.append({"name": name, "index": i, "task": task, "seed": None if seed is None else int(seed),
                        "length": int(g["actions"].shape[0])})
    return out


def load_demo_actions(path: str | Path, name: str) -> np.ndarray:
    """(T, 7) float32 recorded actions of demo ``name``."""
    h5py = _h5py()
    with h5py.File(path, "r") as f:
        return np.asarray(f["data"][name]["actions"][()], dtype=np.float32)


def _h5py():
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover
        raise ImportError("demo files need h5py: pip install 'dynamem[sim]'") from exc
    return h5py


def _demo_names(data) -> list[str]:
    names = [k for k in data.keys() if k.startswith("demo_")]
    return sorted(names, key=lambda n: int(n.split("_", 1)[1]) if n.split("_", 1)[1].isdigit() else 1 << 30)


def _attr_str(attrs, keys) -> str | None:
    for k in keys:
        if k in attrs:
            v = attrs[k]
            return v.decode() if isinstance(v, bytes) else str(v)
    return None


def _file_task(data) -> str | None:
    import json

    direct = _attr_str(data.attrs, ("task", "env_name", "env"))
    if direct:
        return direct
    raw = _attr_str(data.attrs, ("env_args",))
    if raw:
        try:
            return json.loads(raw).get("env_name")
        except (ValueError, AttributeError):
            return None
    return None


class ReplayPolicy(BasePolicy):
    """Serves the recorded actions of one demo per episode, one (1, 7) chunk per act.

    After the recording ends it holds still (zero motion, the last gripper command) and says so in the
    reply info (``replay.exhausted``).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise ValueError(f"replay: no demo file at {self.path}; record one with `dynamem collect`")
        self.demos = list_demos(self.path)
        if not self.demos:
            raise ValueError(f"replay: {self.path} holds no demos")
        self._cache: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()
        self._spec = _spec(privileged=False)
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

    def setup_episode(self, ctx: EpisodeContext | None = None) -> None:
        if ctx is None:
            return
        demo = self.choose(ctx.task, ctx.seed, ctx.options)
        ctx.state["replay"] = {"demo": demo["name"], "actions": self._actions(demo["name"]), "t": 0}

    def release(self, ctx: EpisodeContext) -> None:
        ctx.state.pop("replay", None)

    def act(self, obs, ctx: EpisodeContext | None = None) -> ActionChunk:
        holder = ctx.state if ctx is not None else self._local
        st = holder.get("replay")
        if st is None:
            if ctx is None:
                demo = self.demos[0]
                st = holder["replay"] = {"demo": demo["name"], "actions": self._actions(demo["name"]), "t": 0}
            else:
                raise BadRequest("replay: this episode has no demo (begin it with seed= or options={'demo':...})")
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


# --------------------------------------------------------------------------------------------- factories
def make_scripted(task: str | None = None) -> ScriptedPolicy:
    """``dynamem serve scripted [--arg task=PickPlace]``."""
    return ScriptedPolicy(memoryless=False, task=task)


def make_scripted_memoryless(task: str | None = None) -> ScriptedPolicy:
    """``dynamem serve scripted-memoryless [--arg task=PickPlace]``."""
    return ScriptedPolicy(memoryless=True, task=task)


def make_replay(path: str | None = None) -> ReplayPolicy:
    """``dynamem serve replay --arg path=demos.h5``."""
    if not path:
        raise ValueError("replay needs the demo file: --arg path=demos.h5")
    return ReplayPolicy(path)
