"""Scripted experts: the contract and the motion helpers they share.

Contract (experts also run on the policy server as the ``scripted`` backbones, which see only the observation
dict):

    expert = task_cls.make_expert(memoryless=False)   # one object per episode
    expert.reset()                                    # at episode start
    action = expert.act(obs)                          # (7,) float32 in [-1, 1], every step

``act`` may read ONLY keys of ``obs`` — ``observation/state`` (eef pos 3, eef axis-angle 3, gripper qpos 2),
``observation/prev_action``, ``prompt`` and the task's ``privileged/*`` keys — plus the expert's own
internal state. It must not touch the simulator. The *memoryless* variant is the same expert with its
memory removed (e.g. it forgets which mat the block came from, or how many presses it made); it is how
``bench/experts.py`` shows a task needs memory.

Numpy only (no robosuite): experts must run inside the policy server.

Action convention (CONTRIBUTING.md): OSC_POSE delta, 3 position (1.0 = 5 cm goal offset) + 3 rotation
(1.0 = 0.5 rad, world frame axis-angle) + gripper (-1 open, +1 close).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "CLOSE",
    "DOWN_ROTATION",
    "HOME_YAW",
    "OPEN",
    "ButtonPressSkill",
    "PickPlaceSkill",
    "ScriptedExpert",
    "WaypointExpert",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "rotation_error",
]

OPEN = -1.0
CLOSE = 1.0

# Gripper pointing straight down, fingers closing along world y (the Panda's home orientation).
DOWN_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
# WaypointExpert yaw of the Panda's home wrist. From home, joint 7 sits about 2.1 rad below its upper limit (2.90),
# so joint 7 alone cannot reach a yaw much below -27 deg, and the other joints make up the rest only on some layouts.
# A cube (symmetric under quarter turns) grasped a quarter turn from the folded yaw keeps the wrist within 45 deg of
# home on every layout.
HOME_YAW = np.pi / 2


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(3,) axis-angle -> (3, 3) rotation matrix (Rodrigues)."""
    aa = np.asarray(aa, dtype=float)
    theta = float(np.linalg.norm(aa))
    if theta < 1e-9:
        return np.eye(3)
    k = aa / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (3,) axis-angle, robust near 0 and pi."""
    r = np.asarray(r, dtype=float)
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    if theta < 1e-6:
        return np.zeros(3)
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        m = (r + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(m), 0.0, None))
        i = int(np.argmax(axis))
        axis = m[:, i] / max(np.sqrt(m[i, i]), 1e-9)
        return axis / np.linalg.norm(axis) * theta
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * np.sin(theta))
    return w * theta


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-frame axis-angle that rotates ``current`` onto ``target`` (both (3, 3)).

    Rotation matrices, not quaternions: quaternion differences misbehave when the two quaternions have
    opposite signs (robosuite's ``T.get_orientation_error`` does).
    """
    return matrix_to_axis_angle(target @ current.T)


class ScriptedExpert(abc.ABC):
    """Base class of every scripted expert (see the module docstring for the contract)."""

    def __init__(self, memoryless: bool = False):
        self.memoryless = bool(memoryless)

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget everything about the previous episode."""

    @abc.abstractmethod
    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """(7,) float32 action in [-1, 1] from the observation dict and internal state only."""


class WaypointExpert(ScriptedExpert):
    """Helpers for phase-machine experts: P-control towards a point while holding the gripper down.

    Subclasses implement ``reset`` and ``act`` and call :meth:`move` / :meth:`reached`.
    """

    pos_gain = 1.0 / 0.025  # action 1.0 at 2.5 cm error (experts: 50/50 seeds, docs/sim_eval.md)
    rot_gain = 1.0 / 0.5 * 0.6
    # Large rotation commands on top of full-speed translation drive the Panda's redundant joints into odd
    # postures (joint 5/6 limits) from which OSC cannot recover; cap the rotation command.
    max_rot = 0.4
    max_pos = 1.0
    # Added to every yaw this expert asks for. Experts that grasp or push with a quarter-turn-symmetric choice set
    # it to HOME_YAW so the wrist stays near the Panda's home yaw, away from joint 7's limits (see HOME_YAW).
    yaw_offset = 0.0

    @staticmethod
    def eef(obs: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(eef pos (3,), eef rotation (3, 3), gripper qpos (2,)) from ``observation/state``."""
        s = np.asarray(obs["observation/state"], dtype=float)
        return s[:3], axis_angle_to_matrix(s[3:6]), s[6:8]

    def move(self, obs: Mapping[str, Any], target: np.ndarray, grip: float, yaw: float = 0.0,
             max_pos: float | None = None) -> np.ndarray:
        pos, rot, _ = self.eef(obs)
        err = np.asarray(target, dtype=float) - pos
        lim = self.max_pos if max_pos is None else max_pos
        a = np.zeros(7, dtype=np.float32)
        a[:3] = np.clip(err * self.pos_gain, -lim, lim)
        c, s = np.cos(yaw + self.yaw_offset), np.sin(yaw + self.yaw_offset)
        target_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ DOWN_ROTATION
        a[3:6] = np.clip(rotation_error(rot, target_rot) * self.rot_gain, -self.max_rot, self.max_rot)
        a[6] = grip
        return a

    def yaw_error(self, obs: Mapping[str, Any], yaw: float) -> float:
        """Angle (rad) between the gripper's orientation and "down, rotated by ``yaw``"."""
        _, rot, _ = self.eef(obs)
        c, s = np.cos(yaw + self.yaw_offset), np.sin(yaw + self.yaw_offset)
        target_rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ DOWN_ROTATION
        return float(np.linalg.norm(rotation_error(rot, target_rot)))

    def reached(self, obs: Mapping[str, Any], target: np.ndarray, tol: float = 0.01) -> bool:
        pos, _, _ = self.eef(obs)
        return bool(np.linalg.norm(np.asarray(target, dtype=float) - pos) < tol)

    @staticmethod
    def gripper_width(obs: Mapping[str, Any]) -> float:
        s = np.asarray(obs["observation/state"], dtype=float)
        return float(s[6] - s[7])


class PickPlaceSkill:
    """Reusable phase machine: hover over a cube, descend, grasp, lift, carry, lower, release, retreat.

    Driven by :meth:`step` with the *current* cube position/yaw and the place point (cube centre at rest),
    all read from privileged observation keys by the owning expert. ``done`` turns True after the retreat.
    """

    PHASES = ("hover", "descend", "close", "lift", "carry", "lower", "open", "retreat", "done")

    def __init__(self, hover: float = 0.10, carry_height: float = 0.12, close_steps: int = 8,
                 open_steps: int = 6):
        self.hover, self.carry_height = hover, carry_height
        self.close_steps, self.open_steps = close_steps, open_steps
        self.reset()

    def reset(self) -> None:
        self.phase = "hover"
        self.t = 0
        self._release_pos: np.ndarray | None = None

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def step(self, ex: WaypointExpert, obs, cube_pos, cube_yaw: float, place_pos,
             place_yaw: float = 0.0) -> np.ndarray:
        cube_pos = np.asarray(cube_pos, float)
        place_pos = np.asarray(place_pos, float)
        # A cube is symmetric under 90 degree turns: grasp with the smallest wrist rotation.
        yaw = (cube_yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
        self.t += 1
        p = self.phase
        if p == "hover":
            tgt = cube_pos + [0, 0, self.hover]
            # descend only once the wrist is turned to the cube: turning while low tilts the cube
            if (ex.reached(obs, tgt, 0.015) and ex.yaw_error(obs, yaw) < 0.08) or self.t > 80:
                self._next("descend")
            return ex.move(obs, tgt, OPEN, yaw)
        if p == "descend":
            tgt = cube_pos + [0, 0, 0.002]
            if ex.reached(obs, tgt, 0.008) or self.t > 60:
                self._next("close")
            return ex.move(obs, tgt, OPEN, yaw, max_pos=0.6)
        if p == "close":
            if self.t >= self.close_steps:
                self._next("lift")
            return ex.move(obs, cube_pos + [0, 0, 0.002], CLOSE, yaw, max_pos=0.3)
        if p == "lift":
            pos, _, _ = ex.eef(obs)
            tgt = np.array([pos[0], pos[1], place_pos[2] + self.carry_height])
            if pos[2] > tgt[2] - 0.02:
                self._next("carry")
            return ex.move(obs, tgt, CLOSE, yaw)
        if p == "carry":
            tgt = place_pos + [0, 0, self.carry_height]
            if ex.reached(obs, tgt, 0.015):
                self._next("lower")
            return ex.move(obs, tgt, CLOSE, place_yaw)
        if p == "lower":
            tgt = place_pos + [0, 0, 0.004]
            if ex.reached(obs, tgt, 0.008) or self.t > 60:
                self._next("open")
            return ex.move(obs, tgt, CLOSE, place_yaw, max_pos=0.5)
        if p == "open":
            if self.t >= self.open_steps:
                self._next("retreat")
            pos, _, _ = ex.eef(obs)
            return ex.move(obs, pos, OPEN, place_yaw)
        if p == "retreat":
            tgt = place_pos + [0, 0, self.hover]
            if ex.reached(obs, tgt, 0.02):
                self._next("done")
            return ex.move(obs, tgt, OPEN, place_yaw)
        pos, _, _ = ex.eef(obs)
        return ex.move(obs, pos, OPEN, place_yaw)


class ButtonPressSkill:
    """Press one spring button (``tasks/objects.spring_button``) with closed fingers.

    Hover over the cap, push until the cap joint reads below ``DOWN_Q`` (or give up after 60 steps), come
    back up until the cap has re-armed. Driven by :meth:`step` with the cap's resting top (world, (3,)) and
    its current joint position (m), both from privileged observation keys.
    """

    HOVER = 0.07
    PUSH = 0.014  # aim this far below the cap's resting top
    DOWN_Q = -0.007  # cap depressed enough (a press counts below -5 mm)

    def __init__(self):
        self.phase, self.t = "hover", 0

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def step(self, ex: WaypointExpert, obs, top: np.ndarray, q: float) -> np.ndarray:
        self.t += 1
        top = np.asarray(top, float)
        hover = top + [0, 0, self.HOVER]
        if self.phase == "hover":
            if ex.reached(obs, hover, 0.012) and self.t > 2:
                self.phase, self.t = "push", 0
            return ex.move(obs, hover, CLOSE)
        if self.phase == "push":
            if q < self.DOWN_Q or self.t > 60:
                self.phase, self.t = "up", 0
            return ex.move(obs, top - [0, 0, self.PUSH], CLOSE, max_pos=0.5)
        if self.phase == "up":
            if q > -0.0005 and ex.reached(obs, hover, 0.02):
                self.phase, self.t = "done", 0
            return ex.move(obs, hover, CLOSE)
        return ex.move(obs, hover, CLOSE)
