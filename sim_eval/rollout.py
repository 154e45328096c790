"""One closed-loop episode in simulation through a remote policy: the thin client's loop.

The four-line patch (docs/design.md), inside a real robosuite episode::

    broker.begin(episode_id, task=task, seed=seed)     # server creates the episode session
    action = broker.step(obs)                           # PolicyClient behind ActionChunkBroker(replan)
    obs, ... = env.step(action)
    broker.end()                                        # server frees the session

:class:`EpisodeRunner` keeps one env per task (built once; ``hard_reset=False`` makes resets cheap) and
returns a JSON-able record per episode (stages, CSR/TSR, steps, wall time, server timing, memory stats).
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from dynamem.protocol.observation import IMAGE_KEYS

from dynamem.atomic import atomic_path

__all__ = ["ARM_OPTIONS", "PAIRED_SEEDS", "VIDEO_MODES", "ArmSpec", "EpisodeRunner", "RolloutConfig",
           "paired_seeds", "write_video"]

log = logging.getLogger("dynamem.sim_eval")

# Built-in arm names -> act request options (the thesis's diagnostics; ``control`` is a different policy).
ARM_OPTIONS: dict[str, dict] = {"memory": {}, "zeroed": {"zero_memory": True}}
VIDEO_MODES = ("none", "first", "paired", "all")
# ``video = "paired"`` records every arm of each task's first PAIRED_SEEDS seeds: the seeds report.html shows
# side by side.
PAIRED_SEEDS = 3


@dataclass(frozen=True)
class ArmSpec:
    """One evaluation arm: the policy name clients discover and the options sent with every act."""

    name: str
    policy: str
    options: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"name": self.name, "policy": self.policy, "options": dict(self.options)}

    @classmethod
    def from_json(cls, m: Mapping) -> ArmSpec:
        return cls(str(m["name"]), str(m["policy"]), dict(m.get("options", {})))


@dataclass(frozen=True)
class RolloutConfig:
    """How episodes are rolled out (the same for every shard of a run).

    - ``image_size``, ``cameras``: the env's rendering (64 px in tests; 128 px default).
    - ``replan``: ActionChunkBroker replan period (the inner policy is asked every ``min(replan, H)`` steps).
    - ``lead``: 0 (sync: the sim waits for each chunk) or 1..replan-1 (async: the next chunk is asked for
      ``lead`` steps before it is due, while the current one executes; needs chunks of >= replan + lead
      actions). Episodes, step numbering and what the memory sees are the same either way.
    - ``horizon``: one step budget for every task (None: each task's own ``default_horizon``);
      ``horizons``: per-task overrides (win over ``horizon``).
    - ``task_options``: per-task options of ``make_task`` (e.g. ``{"PressButtonN": {"n_presses": 1}}``).
    - ``video``: ``none``, ``first`` (frames of an episode are kept until the run has both a success and a
      failure video for its (arm, task)), ``paired`` (every arm of each task's first :data:`PAIRED_SEEDS`
      seeds, so report.html's side-by-side view has all its partners), or ``all``.
    """

    image_size: int = 128
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    replan: int = 5
    lead: int = 0
    horizon: int | None = None
    horizons: Mapping[str, int] = field(default_factory=dict)
    task_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    video: str = "first"

    def __post_init__(self):
        if self.video not in VIDEO_MODES:
            raise ValueError(f"video must be one of {', '.join(VIDEO_MODES)}; got {self.video!r}")
        if self.replan < 1:
            raise ValueError(f"replan must be >= 1, got {self.replan}")
        if not 0 <= self.lead < self.replan:
            raise ValueError(f"lead must be 0 (sync) or 1..replan-1 (async: the next chunk is asked for lead steps "
                             f"before it is due), got lead {self.lead} with replan {self.replan}")

    def horizon_of(self, task: str) -> int | None:
        return int(self.horizons[task]) if task in self.horizons else self.horizon

    def to_json(self) -> dict:
        return {"image_size": self.image_size, "cameras": list(self.cameras), "replan": self.replan,
                "lead": self.lead, "horizon": self.horizon, "horizons": dict(self.horizons),
                "task_options": {k: dict(v) for k, v in self.task_options.items()}, "video": self.video}

    @classmethod
    def from_json(cls, m: Mapping) -> RolloutConfig:
        return cls(image_size=int(m["image_size"]), cameras=tuple(m["cameras"]), replan=int(m["replan"]),
                   lead=int(m.get("lead", 0)), horizon=m.get("horizon"), horizons=dict(m.get("horizons", {})),
                   task_options={k: dict(v) for k, v in m.get("task_options", {}).items()},
                   video=str(m.get("video", "first")))


def paired_seeds(seeds) -> frozenset[int]:
    """The seeds whose every arm ``video = "paired"`` records: the lowest :data:`PAIRED_SEEDS` of the plan."""
    return frozenset(sorted(int(s) for s in seeds)[:PAIRED_SEEDS])


def video_dir(run_dir: Path, arm: str, task: str) -> Path:
    return Path(run_dir) / "videos" / arm / task


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20) -> Path:
    """MP4 via imageio-ffmpeg, written to a hidden temp name and renamed (a kill leaves no half file)."""
    try:
        import imageio.v2 as imageio
    except ImportError as exc:  # pragma: no cover
        raise ImportError("videos need imageio[ffmpeg]: pip install 'dynamem[sim]'") from exc
    with atomic_path(path) as tmp:
        imageio.mimwrite(tmp, [np.asarray(f) for f in frames], fps=fps, macro_block_size=8)
    return path


class _Stat:
    __slots__ = ("n", "s", "vals")

    def __init__(self):
        self.n, self.s, self.vals = 0, 0.0, []

    def add(self, v: float) -> None:
        self.n += 1
        self.s += v
        self.vals.append(v)

    def mean(self) -> float | None:
        return self.s / self.n if self.n else None

    def p95(self) -> float | None:
        return float(np.percentile(self.vals, 95)) if self.vals else None


def _scalar_items(d: Mapping) -> dict:
    return {k: v for k, v in d.items() if isinstance(v, (int, float, bool, str)) or v is None}


class EpisodeRunner:
    """Runs episodes of any task through a remote policy; one env per task, reused across seeds."""

    def __init__(self, config: RolloutConfig):
        self.config = config
        self._envs: dict[str, Any] = {}

    def env(self, task: str):
        if task not in self._envs:
            from dynamem.sim_eval.tasks import make_task  # imports robosuite quietly

            c = self.config
            self._envs[task] = make_task(task, image_size=c.image_size, cameras=tuple(c.cameras),
                                         horizon=c.horizon_of(task), privileged=True,
                                         **dict(c.task_options.get(task, {})))
        return self._envs[task]

    def close(self) -> None:
        for env in self._envs.values():
            try:
                env.close()
            except Exception as exc:  # noqa: BLE001 - closing anyway
                log.debug("env close failed: %s", exc)
        self._envs.clear()

    def run(self, client, arm: ArmSpec, task: str, seed: int, *, episode_id: str | None = None,
            record_frames: bool = False, privileged: bool = True) -> tuple[dict, list[np.ndarray]]:
        """One episode; returns (record, frames). ``client`` is a connected PolicyClient for ``arm``.

        ``privileged``: send ``privileged/*`` keys (only servers whose spec asks for them get them).
        """
        from dynamem.client import ActionChunkBroker

        env = self.env(task)
        eid = episode_id or f"{arm.name}-{task}-{seed}-{uuid.uuid4().hex[:8]}"
        t_start = time.perf_counter()
        obs, info = env.reset(seed=int(seed))
        broker = ActionChunkBroker(client, replan=self.config.replan, lead=self.config.lead)
        broker.begin(eid, task=task, seed=int(seed), options={"arm": arm.name})
        frame_key = next((k for k in IMAGE_KEYS if k in obs), None)
        loop = _Loop(env, broker, frame_key if record_frames else None, privileged)
        try:
            obs, info = loop.run(obs, info)
        finally:
            try:
                broker.end()
            except Exception as exc:  # noqa: BLE001 - the outcome is known; a lost end only leaks a session
                log.warning("episode end failed: %s", exc)
        if loop.frame_key:
            loop.frames.append(obs[loop.frame_key])
        rec = _record(env, client, arm, task, seed, eid, info, loop, broker.queries, time.perf_counter() - t_start)
        return rec, loop.frames


class _Loop:
    """The closed loop of one episode: observation -> broker -> env step, until terminated or truncated;
    keeps the step timing, the server's timing and memory info of each fresh chunk, and the frames."""

    def __init__(self, env, broker, frame_key: str | None, privileged: bool):
        self.env, self.broker, self.frame_key, self.privileged = env, broker, frame_key, privileged
        self.frames: list[np.ndarray] = []
        self.stats = {key: _Stat() for key in ("rtt_ms", "queue_ms", "infer_ms", "memory_ms", "total_ms")}
        self.batch = _Stat()
        self.env_s = self.policy_s = 0.0
        self.anchors = self.steps = 0
        self.anchor_steps: list[int] = []
        self.memory_last: dict = {}
        self.memory_seen = 0
        """Control steps the server's memory consumed in the replies received (each reply's observed ones plus
        its own step): the steps 0..memory step, each once, when nothing was lost or doubled."""
        self.terminated = self.truncated = False

    def _observe_chunk(self, chunk) -> None:
        tm = chunk.info.get("timing", {})
        for key, stat in self.stats.items():
            if key in tm:
                stat.add(float(tm[key]))
        self.batch.add(float(chunk.info.get("batch_size", 1)))
        mem = chunk.info.get("memory") or {}
        if isinstance(mem, Mapping) and mem:
            self.memory_last = _scalar_items(mem)
            if "observed" in mem:
                self.memory_seen += int(mem["observed"]) + 1
            if "anchor_steps" in mem:        # anchors at this step and at the observed ones
                fired = [int(s) for s in mem["anchor_steps"]]
                self.anchors += len(fired)
                self.anchor_steps += fired
            elif mem.get("anchor") or mem.get("anchor_fired") or mem.get("wrote"):
                self.anchors += 1
                if "step" in mem:
                    self.anchor_steps.append(int(mem["step"]))

    def run(self, obs, info):
        """Step until the episode ends; returns the last (obs, info)."""
        while True:
            if self.frame_key:
                self.frames.append(obs[self.frame_key])
            send = obs if self.privileged else {k: v for k, v in obs.items() if not k.startswith("privileged/")}
            t0 = time.perf_counter()
            chunk = self.broker.act(send)
            t1 = time.perf_counter()
            self.policy_s += t1 - t0
            if self.broker.fresh:
                self._observe_chunk(chunk)
            obs, _, self.terminated, self.truncated, info = self.env.step(chunk.actions[0])
            self.env_s += time.perf_counter() - t1
            self.steps += 1
            if self.terminated or self.truncated:
                return obs, info


def _server_meta(client) -> dict:
    """The serving backbone's name and fingerprint, and the memory encoder's, from the server's meta."""
    try:
        meta = client.meta
    except Exception:  # noqa: BLE001 - a client without meta (a local policy) has none to give
        return {}
    out = {"backbone": getattr(meta, "backbone", None), "fingerprint": getattr(meta, "fingerprint", None)}
    mem = getattr(meta, "memory", None) or {}
    if isinstance(mem, Mapping) and mem.get("encoder_fingerprint"):
        out["memory_encoder"] = str(mem["encoder_fingerprint"])
    return {k: v for k, v in out.items() if v}


def _record(env, client, arm: ArmSpec, task: str, seed: int, eid: str, info: Mapping, loop: _Loop, queries: int,
            wall: float) -> dict:
    """The JSON-able record of one finished episode (sim_eval.results)."""
    score = env.score()
    st, steps = loop.stats, loop.steps
    memory = {"anchors": loop.anchors, **loop.memory_last} if loop.memory_last else {}
    if memory:
        memory["anchor_steps"] = sorted(set(loop.anchor_steps))
        if "observed" in loop.memory_last:
            memory["steps_seen"] = loop.memory_seen
    return {
        "arm": arm.name, "policy": arm.policy, "task": task, "seed": int(seed), "episode_id": eid,
        "instruction": info.get("instruction"), "stage_names": list(info.get("stage_names", ())),
        "stages_completed": int(score.completed), "num_stages": int(score.num_stages),
        "completion_steps": list(score.completion_steps), "csr": float(score.csr),
        "tsr": 100.0 if score.success else 0.0, "success": bool(score.success), "failed": bool(score.failed),
        "fail_step": score.fail_step, "terminated": bool(loop.terminated), "truncated": bool(loop.truncated),
        "steps": steps, "horizon": int(env.horizon), "wall_s": round(wall, 4),
        "env_ms_per_step": round(1e3 * loop.env_s / max(steps, 1), 3),
        "policy_ms_per_step": round(1e3 * loop.policy_s / max(steps, 1), 3),
        "queries": queries, "replan": int(getattr(loop.broker, "replan", 1)),
        "lead": int(getattr(loop.broker, "lead", 0)),
        "sim_wait_share": round(getattr(loop.broker, "waits", 0) / max(steps, 1), 4),
        "sim_wait_ms_per_step": round(1e3 * getattr(loop.broker, "wait_s", 0.0) / max(steps, 1), 3),
        "server": {"server_id": client.server_id, "rtt_ms": st["rtt_ms"].mean(), "rtt_ms_p95": st["rtt_ms"].p95(),
                   "queue_ms": st["queue_ms"].mean(), "infer_ms": st["infer_ms"].mean(),
                   "memory_ms": st["memory_ms"].mean(), "total_ms": st["total_ms"].mean(),
                   "mean_batch": loop.batch.mean(), "serving_s": st["rtt_ms"].s / 1e3,
                   **_server_meta(client)},
        "memory": memory,
        "options": dict(arm.options),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
