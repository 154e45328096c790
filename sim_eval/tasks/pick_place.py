"""PickPlace — the control task: no memory needed (RMA tasks 22/26 as controls).

Layout: one block and one marked target on the table, both positions (and the block's yaw) drawn from the
seed. Stages: lift (block centre > 5 cm above its resting height) -> place (block resting on the target,
<= 3 cm, released). No fail condition. Its memoryless expert is the same expert (nothing to forget), so
the memoryless ceiling is ~100%.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..experts import HOME_YAW, PickPlaceSkill, WaypointExpert
from . import objects
from .base import TABLE_TOP, MemoryTask, register_task

BLOCK_HALF = 0.02
LIFT_HEIGHT = 0.05
PLACE_TOL = 0.03


def yaw_of(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def resting_on(pos: np.ndarray, xy: np.ndarray, tol: float = PLACE_TOL, half: float = BLOCK_HALF) -> bool:
    """Block centre within ``tol`` of ``xy`` horizontally and resting on the table (not held up)."""
    return bool(np.linalg.norm(pos[:2] - np.asarray(xy)[:2]) <= tol and pos[2] < TABLE_TOP + half + 0.01)


@register_task("PickPlace")
class PickPlaceTask(MemoryTask):
    default_horizon = 250

    def _build_objects(self):
        self.block = objects.block("block", BLOCK_HALF, rgba=(0.95, 0.55, 0.1, 1.0))
        self.target = objects.flat_mark("target", (0.045, 0.045), rgba=(0.15, 0.45, 0.95, 1.0))
        return [self.block, self.target]

    def _setup_task_references(self):
        self.block_id = self.sim.model.body_name2id(self.block.root_body)

    def _sample_layout(self, rng):
        while True:
            # x >= -0.06: closer to the base the Panda's wrist (joint 6) runs into its limit
            block_xy = rng.uniform([-0.06, -0.18], [0.14, 0.18])
            target_xy = rng.uniform([-0.06, -0.18], [0.14, 0.18])
            if np.linalg.norm(block_xy - target_xy) > 0.15:
                break
        return {"block_xy": block_xy, "block_yaw": float(rng.uniform(-np.pi / 4, np.pi / 4)),
                "target_xy": target_xy}

    def _apply_layout(self, layout: dict[str, Any]):
        bx, by = layout["block_xy"]
        self.set_free_body(self.block, [bx, by, TABLE_TOP + BLOCK_HALF], yaw_quat(layout["block_yaw"]))
        tx, ty = layout["target_xy"]
        objects.place_static(self.sim, self.target, [tx, ty, TABLE_TOP])

    def instruction(self) -> str:
        return self.instructions()[0]

    @classmethod
    def instructions(cls, **options):
        return ("pick up the orange block and place it on the blue square",)

    def stage_names(self):
        return ("lift block", "block on target, released")

    def stage_flags(self):
        pos = self.body_pos(self.block_id)
        lifted = pos[2] > TABLE_TOP + BLOCK_HALF + LIFT_HEIGHT
        placed = resting_on(pos, self.layout["target_xy"]) and not self.touching(self.block)
        return np.array([lifted, placed])

    def privileged_obs(self):
        pos = self.body_pos(self.block_id)
        quat = np.array(self.sim.data.body_xquat[self.block_id])
        t = self.layout["target_xy"]
        return {
            "block_pos": pos,
            "block_yaw": np.array([yaw_of(quat)]),
            "target_pos": np.array([t[0], t[1], TABLE_TOP + BLOCK_HALF]),
        }

    @classmethod
    def make_expert(cls, memoryless: bool = False):
        return PickPlaceExpert(memoryless=memoryless)


class PickPlaceExpert(WaypointExpert):
    """Reads ``privileged/block_pos``, ``privileged/block_yaw``, ``privileged/target_pos``.

    Nothing to remember, so ``memoryless`` changes nothing (that is the point of the control task).
    The grasp is a quarter turn from the shared skill's folded yaw (``HOME_YAW``): from the folded yaw alone the
    wrist hit joint 7's limit on 7 of seeds 0-49 (blocks turned clockwise by 27 deg or more) and waited out the hover; with
    the offset no episode comes near it and an episode takes 92 steps on average instead of 122 (docs/sim_eval.md).
    """

    yaw_offset = HOME_YAW

    def reset(self):
        self.skill = PickPlaceSkill()

    def act(self, obs):
        a = self.skill.step(self, obs, obs["privileged/block_pos"], float(obs["privileged/block_yaw"][0]),
                            obs["privileged/target_pos"])
        return a.astype(np.float32)
