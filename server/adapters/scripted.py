"""The scripted experts as backbones: ``dynamem serve scripted`` and ``dynamem serve scripted-memoryless``.

- ``scripted``: the task's scripted expert (``TaskClass.make_expert()`` from ``dynamem.sim_eval.tasks``), run on
  the server from the observation dict (it reads ``privileged/*`` keys); one expert per episode, kept in
  ``ctx.state["scripted"]``. The task comes from the client's ``begin(task=...)`` (or the ``--arg task=``
  factory argument as a default). An expert is closed-loop per step, so the chunk is one action long: with
  ``ActionChunkBroker(replan=5)`` the client still asks every step (``min(replan, chunk_len)``).
- ``scripted-memoryless``: the same with the expert's memory removed (``make_expert(memoryless=True)``); it
  scores near each task's memoryless ceiling, the first "memory matters" signal through the pipeline.

The experts need robosuite (the ``sim`` extra); they are imported when the first episode begins (or at start-up
with ``--arg task=``), so importing this module imports no robosuite. The spec declares the optional marker key
``privileged/`` (``dynamem.sim_eval.backbones.PRIVILEGED_MARKER``): rollout clients send ``privileged/*`` keys
only to servers whose spec has it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from dynamem.protocol import ActionChunk, ArraySpec, BadRequest, BasePolicy, EpisodeContext, PolicySpec
from dynamem.sim_eval.backbones import PRIVILEGED_MARKER

from . import register_backbone

__all__ = ["ACTION_DIM", "ScriptedPolicy", "make_scripted", "make_scripted_memoryless", "sim_spec"]

ACTION_DIM = 7


def sim_spec(privileged: bool) -> PolicySpec:
    """The spec of the sim backbones: proprio state (+ prompt), one 7-D action per chunk at 20 Hz;
    ``privileged``: also the ``privileged/`` marker (the backbone reads simulator state)."""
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
        self._spec = sim_spec(privileged=True)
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


@register_backbone("scripted")
def make_scripted(task: str | None = None) -> ScriptedPolicy:
    """``dynamem serve scripted [--arg task=PickPlace]``."""
    return ScriptedPolicy(memoryless=False, task=task)


@register_backbone("scripted-memoryless")
def make_scripted_memoryless(task: str | None = None) -> ScriptedPolicy:
    """``dynamem serve scripted-memoryless [--arg task=PickPlace]``."""
    return ScriptedPolicy(memoryless=True, task=task)
