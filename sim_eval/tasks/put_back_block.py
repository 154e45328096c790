"""PutBackBlock — keep one early observation (RMBench put_back_block, MemoryBench put_block_back).

Layout: a row of 4 identical mats, a centre pad in front of them, a spring button beside the pad; the block
starts on mat i. The seed draws i, a small shift of the whole layout, the side of the button and the block's
yaw. Stages: lift the block off mat i -> block resting on the centre pad, released -> exactly one press while
the block is on the centre -> block resting on mat i (<= 3 cm), released.
Fail: the block released on another mat; more than one press.

Once the block sits on the centre pad the scene no longer says where it came from, so the expert must
remember mat i. Its memoryless version forgets and picks one of the 4 mats at random: ceiling 25%.
"""

from __future__ import annotations

import zlib

import numpy as np

from ..experts import HOME_YAW, ButtonPressSkill, PickPlaceSkill, WaypointExpert
from . import objects
from .base import TABLE_TOP, MemoryTask, register_task
from .pick_place import BLOCK_HALF, resting_on, yaw_of, yaw_quat

NUM_MATS = 4
MAT_HALF = 0.04
CENTRE_HALF = 0.05
HOME_TOL = 0.03  # "block resting on mat i (<= 3 cm)"
OTHER_MAT_TOL = MAT_HALF + 0.01  # on another mat = centre within the mat (plus a margin)
LIFT = 0.03


@register_task("PutBackBlock")
class PutBackBlockTask(MemoryTask):
    default_horizon = 450

    def __init__(self, config=None, **options):
        self.counter = objects.PressCounter()
        self.presses_on_centre = 0
        super().__init__(config, **options)

    def _build_objects(self):
        grey = (0.55, 0.55, 0.6, 1.0)
        self.mats = [objects.flat_mark(f"mat{j}", (MAT_HALF, MAT_HALF), rgba=grey) for j in range(NUM_MATS)]
        self.centre = objects.flat_mark("centre", (CENTRE_HALF, CENTRE_HALF), rgba=(0.95, 0.95, 0.95, 1.0))
        self.button = objects.spring_button("button", cap_rgba=(0.85, 0.1, 0.1, 1.0))
        self.block = objects.block("block", BLOCK_HALF, rgba=(0.95, 0.55, 0.1, 1.0))
        return [*self.mats, self.centre, self.button, self.block]

    def _setup_task_references(self):
        self.block_id = self.sim.model.body_name2id(self.block.root_body)
        self.button_qadr = self.sim.model.get_joint_qpos_addr(self.button.joints[0])

    def _sample_layout(self, rng):
        shift = rng.uniform([-0.03, -0.03], [0.03, 0.03])
        mats = np.array([[0.12, y] for y in (-0.225, -0.075, 0.075, 0.225)]) + shift
        centre = np.array([-0.03, 0.0]) + shift
        side = 1.0 if rng.random() < 0.5 else -1.0
        button = centre + [0.0, side * 0.17]
        i = int(rng.integers(NUM_MATS))
        block_xy = mats[i] + rng.uniform(-0.01, 0.01, size=2)
        return {"mats": mats, "centre": centre, "button": button, "mat_index": i, "block_xy": block_xy,
                "block_yaw": float(rng.uniform(-np.pi / 4, np.pi / 4))}

    def _apply_layout(self, layout):
        for mat, xy in zip(self.mats, layout["mats"]):
            objects.place_static(self.sim, mat, [*xy, TABLE_TOP])
        objects.place_static(self.sim, self.centre, [*layout["centre"], TABLE_TOP])
        objects.place_static(self.sim, self.button, [*layout["button"], TABLE_TOP])
        self.set_free_body(self.block, [*layout["block_xy"], TABLE_TOP + BLOCK_HALF], yaw_quat(layout["block_yaw"]))
        self.counter.reset()
        self.presses_on_centre = 0

    def _block_on_centre(self) -> bool:
        return resting_on(self.body_pos(self.block_id), self.layout["centre"], tol=CENTRE_HALF - 0.01)

    def _on_substep(self):
        if self.counter.update(float(self.sim.data.qpos[self.button_qadr])) and self._block_on_centre():
            self.presses_on_centre += 1

    def instruction(self) -> str:
        return self.instructions()[0]

    @classmethod
    def instructions(cls, **options):
        return (("move the block to the white pad, press the red button once, then put the block back on the "
                 "mat it came from"),)

    def stage_names(self):
        return ("lift block off its mat", "block on centre, released", "one press while block on centre",
                "block back on its mat, released")

    def stage_flags(self):
        pos = self.body_pos(self.block_id)
        released = not self.touching(self.block)
        home = self.layout["mats"][self.layout["mat_index"]]
        return np.array([
            pos[2] > TABLE_TOP + BLOCK_HALF + LIFT,
            self._block_on_centre() and released,
            self.presses_on_centre >= 1,
            resting_on(pos, home, tol=HOME_TOL) and released,
        ])

    def fail_flag(self):
        if self.counter.count > 1:
            return True
        pos = self.body_pos(self.block_id)
        i = self.layout["mat_index"]
        on_other = any(
            resting_on(pos, xy, tol=OTHER_MAT_TOL) for j, xy in enumerate(self.layout["mats"]) if j != i
        )
        return bool(on_other and not self.touching(self.block))

    def privileged_obs(self):
        quat = np.array(self.sim.data.body_xquat[self.block_id])
        rest = TABLE_TOP + BLOCK_HALF
        return {
            "block_pos": self.body_pos(self.block_id),
            "block_yaw": np.array([yaw_of(quat)]),
            # where each mat / the pad would hold the block's centre; the mat index is NOT given
            "mat_pos": np.array([[x, y, rest] for x, y in self.layout["mats"]]),
            "centre_pos": np.array([*self.layout["centre"], rest]),
            "button_pos": np.array([*self.layout["button"], TABLE_TOP + objects.BUTTON_TOP_Z]),
            "button_q": np.array([self.sim.data.qpos[self.button_qadr]]),
        }

    @classmethod
    def make_expert(cls, memoryless: bool = False):
        return PutBackBlockExpert(memoryless=memoryless)

    @classmethod
    def hidden_variant(cls, first_obs):
        """The home mat: the mat nearest the block at step 0 (what the expert remembers)."""
        block = np.asarray(first_obs["privileged/block_pos"], float).reshape(-1)
        mats = np.asarray(first_obs["privileged/mat_pos"], float).reshape(-1, 3)
        return int(np.argmin(np.linalg.norm(mats[:, :2] - block[:2], axis=1)))


class PutBackBlockExpert(WaypointExpert):
    """Remembers the mat the block started on (nearest mat at its first observation).

    Memoryless: at the put-back it no longer knows and picks a mat uniformly at random (from a generator
    seeded by the first observation, so runs are reproducible). Grasps and the press keep the wrist a quarter turn
    from the shared skills' yaw (``HOME_YAW``, as PickPlace's expert): without it joint 7 hit its limit on 9 of
    seeds 0-49 and an episode took 255 steps on average, with it none and 229 (docs/sim_eval.md).
    """

    yaw_offset = HOME_YAW

    def reset(self):
        self.home: int | None = None
        self.stage = "to_centre"
        self.skill = PickPlaceSkill()
        self.press = ButtonPressSkill()
        self.rng: np.random.Generator | None = None

    def act(self, obs):
        block = np.asarray(obs["privileged/block_pos"], float)
        mats = np.asarray(obs["privileged/mat_pos"], float)
        if self.home is None:
            self.home = int(np.argmin(np.linalg.norm(mats[:, :2] - block[:2], axis=1)))
            self.rng = np.random.default_rng(zlib.crc32(np.asarray(obs["privileged/centre_pos"]).tobytes()))
        yaw = float(obs["privileged/block_yaw"][0])
        if self.stage == "to_centre":
            a = self.skill.step(self, obs, block, yaw, obs["privileged/centre_pos"])
            if self.skill.done:
                self.stage = "press"
            return a.astype(np.float32)
        if self.stage == "press":
            a = self.press.step(self, obs, obs["privileged/button_pos"], float(obs["privileged/button_q"][0]))
            if self.press.done:
                self.stage = "put_back"
                self.skill = PickPlaceSkill()
                if self.memoryless:
                    self.home = int(self.rng.integers(len(mats)))
            return a.astype(np.float32)
        a = self.skill.step(self, obs, block, yaw, mats[self.home])
        return a.astype(np.float32)
