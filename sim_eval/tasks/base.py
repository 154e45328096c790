"""Framework for the memory tasks: a robosuite task base class, a registry, and the gymnasium face.

How to write a task
===================

1. Subclass :class:`MemoryTask` (a real robosuite ``ManipulationEnv``: Panda, BASIC composite controller
   with an OSC_POSE arm, a table at ``TABLE_TOP``) and register it::

       @register_task("PutBackBlock")
       class PutBackBlockTask(MemoryTask):
           default_horizon = 400
           def _build_objects(self): ...
           ...

   Do not name the class like a robosuite env (robosuite's ``EnvMeta`` registers every subclass by class
   name; ``PickPlace`` would shadow robosuite's own), hence the ``...Task`` suffix.
   Task options are keyword arguments of ``__init__(self, config, **options)``; set them as attributes
   *before* calling ``super().__init__(config)`` because robosuite's constructor already calls
   ``_load_model`` and ``_reset_internal``.

2. Hooks (all called by the base class; names without ``_`` are the public task API):

   - ``_build_objects() -> list[MujocoObject]`` — create the objects (see ``tasks/objects.py``: spring
     buttons, flat marks, blocks). Called once (``hard_reset=False``: the model is compiled once).
   - ``_setup_task_references()`` — look up ids (``self.sim.model.body_name2id``) after the sim exists.
   - ``_sample_layout(rng) -> dict`` — draw the episode's layout from ``rng`` (a ``np.random.Generator``
     seeded from the episode seed). Everything random MUST come from ``rng`` so the seed fixes the layout.
   - ``_apply_layout(layout)`` — write it into the sim (``set_joint_qpos`` for free objects,
     ``objects.place_static`` for static ones), and reset the task's own counters.
   - ``_on_substep()`` — optional, runs every physics substep (500 Hz) during ``step``; buttons count
     presses here (``objects.PressCounter``) so a short press is never missed.
   - ``instruction() -> str`` — the language instruction of this episode (``obs["prompt"]``).
   - ``instructions(**options) -> tuple[str, ...]`` (classmethod) — every instruction an episode can give under
     those task options, without building the env (a study checks a given policy's prompt vocabulary with it).
   - ``stage_names() -> tuple[str, ...]`` — ordered stages of this episode (may depend on the layout,
     e.g. PressButtonN has N + 1 stages).
   - ``stage_flags() -> np.ndarray (K,) bool`` — every stage predicate evaluated on the *current* state
     (plus the task's event counters). Do not encode the ordering here: the shared scorer
     (``sim_eval.scoring.StageTracker``) enforces strict order and "checked from the previous stage's
     completion".
   - ``fail_flag() -> bool`` — the fail predicate on the current state / counters.
   - ``privileged_obs() -> dict[str, np.ndarray]`` — simulator state for experts, float32 arrays of a
     FIXED shape for every episode (the observation space is built from them). They appear in the
     observation as ``privileged/<key>``.
   - ``make_expert(memoryless=False)`` (classmethod) — a ``sim_eval.experts.ScriptedExpert`` that acts
     from the observation dict only (``expert.reset()``; ``expert.act(obs) -> (7,) float32``), reading
     ``observation/state``, ``prompt`` and ``privileged/*`` — never the simulator, because the ``scripted``
     backbones run experts on the policy server. ``memoryless=True`` is the same expert with its memory
     removed. Reusable pieces: ``WaypointExpert.move`` (P-control, gripper down, yaw), ``PickPlaceSkill``,
     ``ButtonPressSkill``.
   - class attributes: ``default_horizon``; ``agentview_pos`` / ``agentview_target`` (camera pose).

3. Use it through :func:`make_task` (``make_task("PutBackBlock", image_size=64, cameras=("agentview",))``),
   which returns a :class:`TaskEnv` (``gymnasium.Env``): ``reset(seed=...) -> (obs, info)``,
   ``step(a) -> (obs, reward, terminated, truncated, info)``. ``info`` carries per-step stage progress:
   ``stage`` (stages completed so far), ``num_stages``, ``stage_flags`` (K,), ``fail``, ``success``,
   ``stage_steps`` (completion step of each completed stage), ``instruction``, ``seed``.
   ``terminated`` is True when every stage completed or the fail predicate held; ``truncated`` at the
   horizon. Reward = 1 for each stage newly completed (so the return is the number of completed stages).

Observation (CONTRIBUTING.md): ``observation/image`` (agentview) and ``observation/wrist_image``
(H, W, 3) uint8, right side up; ``observation/state`` (8,) float32 = eef pos 3 + eef axis-angle 3 + gripper
qpos 2 (from the OSC reference site ``grip_site``); ``observation/joint_pos`` (7,) float32;
``observation/prev_action`` (7,) float32 (the previously *executed*, i.e. clipped, action; zeros at step 0);
``prompt`` str; ``privileged/*`` float32 when ``TaskConfig.privileged``.

Rendering is the cost on a CPU (~30 ms per 128 px camera with shadows and reflections off, ~55-60 with
them, ~16 with multisampling off too): ``TaskConfig.fast_render`` turns shadows and reflections off,
``TaskConfig.antialias=False`` (default) turns off 4x MSAA, and cameras are rendered by us once per step (not
through robosuite's observables) and flipped right side up.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from dynamem.protocol.observation import (
    IMAGE_KEY,
    JOINT_POS_KEY,
    PREV_ACTION_KEY,
    PROMPT_KEY,
    STATE_KEY,
    WRIST_IMAGE_KEY,
)

from .._robosuite import import_robosuite, missing_sim_message

import_robosuite()  # quietly (its import-time warnings are not about our tasks); ImportError says what is missing
try:
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
except ImportError as exc:  # pragma: no cover - the sim extra cannot load
    raise ImportError(missing_sim_message(exc, "dynamem.sim_eval.tasks")) from exc

__all__ = [
    "CAMERA_KEYS",
    "TABLE_TOP",
    "MemoryTask",
    "TaskConfig",
    "TaskEnv",
    "get_task_class",
    "layout_rng",
    "make_task",
    "register_task",
    "task_names",
]

TABLE_OFFSET = np.array([0.0, 0.0, 0.8])
TABLE_FULL_SIZE = (0.8, 0.8, 0.05)
TABLE_TOP = float(TABLE_OFFSET[2])  # z of the table surface (the arena's table_offset is the top)

# robosuite camera name -> observation key
CAMERA_KEYS = {"agentview": IMAGE_KEY, "robot0_eye_in_hand": WRIST_IMAGE_KEY}
PROMPT_MAX_LEN = 512
PROMPT_CHARSET = "".join(chr(c) for c in range(32, 127))


@dataclass(frozen=True)
class TaskConfig:
    """Options shared by every task (task-specific options are keyword arguments of the task class).

    Attributes:
        image_size: square image side in pixels (128 default, 256 by option; tests use 64).
        cameras: robosuite camera names to render, each mapped to an observation key by ``CAMERA_KEYS``;
            ``()`` renders nothing (experts and benchmarks of the experts need no pixels).
        horizon: steps before truncation (None: the task's ``default_horizon``).
        privileged: include ``privileged/*`` keys (experts need them; policies should not see them).
        fast_render: turn off shadows and reflections (half the render cost, nothing a task needs).
        antialias: keep robosuite's 4x multisampling. Off by default: it costs ~45% of a 128 px render on
            llvmpipe (~30 -> ~16 ms) and only softens edges.
        initialization_noise: robosuite's joint noise magnitude at reset (drawn from the episode seed).
    """

    image_size: int = 128
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    horizon: int | None = None
    privileged: bool = True
    fast_render: bool = True
    antialias: bool = False
    initialization_noise: float = 0.02

    def __post_init__(self):
        if self.image_size < 16 or self.image_size > 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        unknown = [c for c in self.cameras if c not in CAMERA_KEYS]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; choose from {sorted(CAMERA_KEYS)}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")


def _look_at_quat(pos, target) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from ``pos`` at ``target`` with world z up."""
    import mujoco

    p, t = np.asarray(pos, float), np.asarray(target, float)
    z = (p - t) / np.linalg.norm(p - t)  # a MuJoCo camera looks along its -z axis
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.stack([x, y, z], axis=1).flatten())
    return q


# --------------------------------------------------------------------------------------------- registry
_REGISTRY: dict[str, type[MemoryTask]] = {}


def layout_rng(seed: int) -> np.random.Generator:
    """The generator an episode's layout is drawn from (``TaskEnv.reset(seed=...)``): the layout stream of the
    episode seed, independent of the robot's joint-noise stream. Scripts that redraw a seed's layout without a
    simulator use this, so they cannot drift from the environment."""
    return np.random.default_rng([int(seed), 1])


def register_task(name: str) -> Callable[[type], type]:
    """Class decorator: register a :class:`MemoryTask` subclass under ``name`` (sets ``cls.task_name``)."""

    def deco(cls: type) -> type:
        if not (isinstance(cls, type) and issubclass(cls, MemoryTask)):
            raise TypeError(f"@register_task({name!r}) must decorate a MemoryTask subclass, got {cls!r}")
        if name in _REGISTRY and _REGISTRY[name].__qualname__ != cls.__qualname__:
            raise ValueError(f"task name {name!r} is already registered by {_REGISTRY[name].__qualname__}")
        cls.task_name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def task_names() -> list[str]:
    """Registered task names, sorted."""
    return sorted(_REGISTRY)


def get_task_class(name: str) -> type[MemoryTask]:
    try:
        return _REGISTRY[name]
    except KeyError:
        close = difflib.get_close_matches(name, list(_REGISTRY), n=3, cutoff=0.4)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"Task {name!r} does not exist.{hint} Registered tasks: {task_names()}") from None


def make_task(name: str, render_mode: str | None = None, **kwargs: Any) -> TaskEnv:
    """Build the gymnasium env of task ``name``.

    ``kwargs`` are split: fields of :class:`TaskConfig` (``image_size``, ``cameras``, ``horizon``, ...) go to
    the config, everything else to the task class as task options (e.g. ``n_presses`` for PressButtonN).
    """
    cls = get_task_class(name)
    fields = {f.name for f in dataclasses.fields(TaskConfig)}
    cfg_kwargs = {k: v for k, v in kwargs.items() if k in fields}
    if "cameras" in cfg_kwargs:
        cfg_kwargs["cameras"] = tuple(cfg_kwargs["cameras"])
    options = {k: v for k, v in kwargs.items() if k not in fields}
    return TaskEnv(cls, TaskConfig(**cfg_kwargs), options, render_mode=render_mode)


# --------------------------------------------------------------------------------------------- task base
class MemoryTask(ManipulationEnv):
    """robosuite side of a task. See the module docstring for the hooks to implement."""

    task_name: ClassVar[str] = ""
    default_horizon: ClassVar[int] = 300
    # The stock robosuite agentview (0.5, 0, 1.35) crops the near edge of the table at 128 px; this pose sees
    # the whole workspace and the robot. A task may override both (world frame, m).
    agentview_pos: ClassVar[tuple[float, float, float]] = (0.6, 0.0, 1.55)
    agentview_target: ClassVar[tuple[float, float, float]] = (-0.05, 0.0, 0.8)

    def __init__(self, config: TaskConfig | None = None, **options: Any):
        from robosuite.controllers import load_composite_controller_config

        if options:
            raise TypeError(f"{type(self).__name__} got unknown option(s) {sorted(options)}")
        self.config = config or TaskConfig()
        self.table_full_size = TABLE_FULL_SIZE
        self.table_offset = TABLE_OFFSET.copy()
        self.layout: dict[str, Any] = {}
        # Seeded again by TaskEnv.reset; these defaults only serve robosuite's constructor-time reset.
        self._layout_rng = np.random.default_rng(0)
        horizon = self.config.horizon or self.default_horizon
        super().__init__(
            robots="Panda",
            controller_configs=load_composite_controller_config(controller="BASIC", robot="Panda"),
            gripper_types="default",
            initialization_noise={"magnitude": float(self.config.initialization_noise), "type": "gaussian"},
            use_camera_obs=False,  # we render ourselves (once per step, flipped, fast settings)
            has_renderer=False,
            has_offscreen_renderer=bool(self.config.cameras),
            render_camera=None,
            control_freq=20,
            lite_physics=True,
            horizon=horizon,
            ignore_done=True,  # TaskEnv owns termination/truncation
            hard_reset=False,  # a hard reset recompiles the model: ~2 s per episode
            camera_names=list(self.config.cameras) or "agentview",
            camera_heights=self.config.image_size,
            camera_widths=self.config.image_size,
            seed=0,
        )

    # ----- hooks (override) ------------------------------------------------------------------------------
    def _build_objects(self) -> list:
        raise NotImplementedError

    def _setup_task_references(self) -> None:
        pass

    def _sample_layout(self, rng: np.random.Generator) -> dict[str, Any]:
        raise NotImplementedError

    def _apply_layout(self, layout: dict[str, Any]) -> None:
        raise NotImplementedError

    def _on_substep(self) -> None:
        pass

    def instruction(self) -> str:
        raise NotImplementedError

    @classmethod
    def instructions(cls, **options: Any) -> tuple[str, ...]:
        """Every instruction an episode of this task can give under these task options (without building the
        env): what a prompt-conditioned model must know to serve the task."""
        raise NotImplementedError(f"task {cls.task_name or cls.__name__} does not list its instructions()")

    def stage_names(self) -> tuple[str, ...]:
        raise NotImplementedError

    def stage_flags(self) -> np.ndarray:
        raise NotImplementedError

    def fail_flag(self) -> bool:
        return False

    def privileged_obs(self) -> dict[str, np.ndarray]:
        return {}

    @classmethod
    def make_expert(cls, memoryless: bool = False):
        raise NotImplementedError(f"{cls.__name__} has no scripted expert")

    @classmethod
    def hidden_variant(cls, first_obs: Mapping[str, Any]) -> int:
        """The part of an episode's hidden variable that its stage names do not spell out, read from the
        observation of step 0 (the ``privileged/*`` keys as a demo records them), e.g. PutBackBlock's home mat.

        A training label only (``dynamem train --inject belief`` supervises the memory heads with it); no policy
        input. Default 0: the stage names (which drawer, how many presses) already carry it."""
        return 0

    # ----- robosuite plumbing ----------------------------------------------------------------------------
    def _load_model(self):
        from robosuite.models.arenas import TableArena
        from robosuite.models.tasks import ManipulationTask

        super()._load_model()
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)
        arena = TableArena(
            table_full_size=self.table_full_size, table_friction=(1.0, 5e-3, 1e-4), table_offset=self.table_offset
        )
        arena.set_origin([0, 0, 0])
        self.task_objects = list(self._build_objects())
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=self.task_objects,
        )

    def _initialize_sim(self, xml_string=None):
        super()._initialize_sim(xml_string)
        m = self.sim.model
        cid = m.camera_name2id("agentview")
        m._model.cam_pos[cid] = self.agentview_pos
        m._model.cam_quat[cid] = _look_at_quat(self.agentview_pos, self.agentview_target)
        if self.config.fast_render:
            # Shadows and reflections double the llvmpipe render cost and carry no task information.
            self.sim.model._model.light_castshadow[:] = 0
            self.sim.model._model.mat_reflectance[:] = 0.0
        if not self.config.antialias:
            # Read when the offscreen context is created (robosuite does that in the first reset, after this).
            self.sim.model._model.vis.quality.offsamples = 0

    def _setup_references(self):
        super()._setup_references()
        robot = self.robots[0]
        self._eef_site_id = robot.eef_site_id["right"]
        self._arm_qpos_idx = np.asarray(robot._ref_joint_pos_indexes)
        self._grip_qpos_idx = np.asarray(robot._ref_gripper_joint_pos_indexes["right"])
        self._setup_task_references()

    def _reset_internal(self):
        super()._reset_internal()
        self.layout = self._sample_layout(self._layout_rng)
        self._apply_layout(self.layout)
        self.sim.forward()

    def _pre_action(self, action, policy_step=False):
        super()._pre_action(action, policy_step)
        self._on_substep()

    def reward(self, action=None):
        return 0.0  # TaskEnv rewards stage completions

    def _check_success(self):
        return bool(np.all(self.stage_flags()))

    # ----- helpers for tasks -----------------------------------------------------------------------------
    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self._eef_site_id])

    def eef_rot(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self._eef_site_id]).reshape(3, 3)

    def gripper_qpos(self) -> np.ndarray:
        return np.array(self.sim.data.qpos[self._grip_qpos_idx])

    def body_pos(self, body_id: int) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[body_id])

    def set_free_body(self, obj, pos, quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([np.asarray(pos, float), quat_wxyz]))

    def is_grasping(self, obj) -> bool:
        return bool(self._check_grasp(gripper=self.robots[0].gripper["right"], object_geoms=obj))

    def touching(self, obj) -> bool:
        """Any contact between the gripper (fingers/pads) and ``obj``."""
        return bool(self.check_contact(self.robots[0].gripper["right"], obj))

    def proprio(self) -> dict[str, np.ndarray]:
        from ..experts import matrix_to_axis_angle

        state = np.concatenate([self.eef_pos(), matrix_to_axis_angle(self.eef_rot()), self.gripper_qpos()])
        return {
            STATE_KEY: state.astype(np.float32),
            JOINT_POS_KEY: np.array(self.sim.data.qpos[self._arm_qpos_idx], dtype=np.float32),
        }

    def render_view(self, camera: str, size: int) -> np.ndarray:
        img = self.sim.render(camera_name=camera, width=size, height=size, depth=False)
        return np.ascontiguousarray(img[::-1])  # MuJoCo's framebuffer is bottom-up


# --------------------------------------------------------------------------------------------- gym face
def _gym():
    try:
        import gymnasium
    except ImportError as exc:  # pragma: no cover
        raise ImportError("TaskEnv needs gymnasium: pip install 'dynamem[sim]'") from exc
    return gymnasium


class TaskEnv(_gym().Env):
    """gymnasium face of a :class:`MemoryTask` (the robosuite env is ``self.task``)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task_cls: type[MemoryTask], config: TaskConfig | None = None,
                 options: dict[str, Any] | None = None, render_mode: str | None = None):
        from gymnasium import spaces

        from ..scoring import StageTracker

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task_cls = task_cls
        self.config = config or TaskConfig()
        self.options = dict(options or {})
        self.render_mode = render_mode
        self.task = task_cls(self.config, **self.options)
        self._tracker_cls = StageTracker
        self._prev_action = np.zeros(7, dtype=np.float32)
        self.seed_value: int | None = None
        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)

        obs = self._observe()
        sp: dict[str, Any] = {}
        for k, v in obs.items():
            if k == "prompt":
                sp[k] = spaces.Text(max_length=PROMPT_MAX_LEN, min_length=1, charset=PROMPT_CHARSET)
            elif v.dtype == np.uint8:
                sp[k] = spaces.Box(0, 255, shape=v.shape, dtype=np.uint8)
            else:
                sp[k] = spaces.Box(-np.inf, np.inf, shape=v.shape, dtype=np.float32)
        self.observation_space = spaces.Dict(sp)
        self.tracker = StageTracker(len(self.task.stage_names()))

    @property
    def task_name(self) -> str:
        return self.task_cls.task_name

    @property
    def horizon(self) -> int:
        return int(self.task.horizon)

    def make_expert(self, memoryless: bool = False):
        return self.task_cls.make_expert(memoryless=memoryless)

    # ----- gymnasium API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self.seed_value = int(seed)
        # Two independent streams from the episode seed: robot joint noise (robosuite's self.rng) and layout.
        self.task.rng = np.random.default_rng([self.seed_value, 0])
        self.task._layout_rng = layout_rng(self.seed_value)
        self.task.reset()
        self._prev_action = np.zeros(7, dtype=np.float32)
        self.tracker = self._tracker_cls(len(self.task.stage_names()))
        self._steps = 0
        obs = self._observe()
        flags = np.asarray(self.task.stage_flags(), dtype=bool)
        return obs, self._info(flags, bool(self.task.fail_flag()))

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float32).reshape(7), -1.0, 1.0)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {action!r}")
        self.task.step(a.astype(np.float64))
        self._prev_action = a
        self._steps += 1
        flags = np.asarray(self.task.stage_flags(), dtype=bool)
        fail = bool(self.task.fail_flag())
        reward = float(self.tracker.update(flags, fail))
        terminated = self.tracker.done
        truncated = (not terminated) and self._steps >= self.horizon
        return self._observe(), reward, terminated, truncated, self._info(flags, fail)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        cam = self.config.cameras[0] if self.config.cameras else "agentview"
        return self.task.render_view(cam, self.config.image_size)

    def close(self):
        self.task.close()

    # ----- internals -------------------------------------------------------------------------------------
    def _observe(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        for cam in self.config.cameras:
            obs[CAMERA_KEYS[cam]] = self.task.render_view(cam, self.config.image_size)
        obs.update(self.task.proprio())
        obs[PREV_ACTION_KEY] = self._prev_action.copy()
        obs[PROMPT_KEY] = self.task.instruction()
        if self.config.privileged:
            for k, v in self.task.privileged_obs().items():
                obs[f"privileged/{k}"] = np.asarray(v, dtype=np.float32).copy()
        return obs

    def _info(self, flags: np.ndarray, fail: bool) -> dict[str, Any]:
        tr = self.tracker
        return {
            "stage": tr.completed,
            "num_stages": tr.num_stages,
            "stage_names": self.task.stage_names(),
            "stage_flags": flags,
            "stage_steps": tuple(tr.completion_steps),
            "fail": fail,
            "failed": tr.failed,
            "success": tr.completed == tr.num_stages and not tr.failed,
            "instruction": self.task.instruction(),
            "seed": self.seed_value,
        }

    def score(self):
        """:class:`sim_eval.scoring.EpisodeScore` of the current episode so far."""
        return self.tracker.score()

    def sim_state(self) -> np.ndarray:
        """Flattened MuJoCo state (time, qpos, qvel) for the ``states`` dataset of demo files."""
        return np.asarray(self.task.sim.get_state().flatten(), dtype=np.float64)
