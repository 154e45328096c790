"""BinFill — count with a hidden result (RoboMME BinFill).

Layout: red and other-coloured cubes on a jittered grid in the middle of the table, an opaque bin on one side and
a yellow spring button on the other (the side drawn from the seed). The instruction asks for N red cubes in the
bin, N in {2, 3, 4} (drawn from the seed, or fixed by the ``n_cubes`` option). The table holds N + s red cubes,
s spares drawn uniformly from 1..5 (the ``spares`` option; ``spares=2`` is the layout before 2026-12-23, s in
{1, 2}), and one or two green/blue ones, so the right number is never "all the red cubes".

Stages (2N + 1): for i = 1..N: a red cube lifted > 5 cm -> the i-th red cube dropped in the bin and released;
then the button pressed while the bin holds exactly N. Fail: a press before N cubes are in (early press), a cube
of the wrong colour in the bin, or more than N red cubes in the bin.

The count is hidden: a cube that lands in the bin (inside the walls, below the rim, not touching the gripper) is
taken out of the scene at once (parked far off the table and made invisible), so the bin always looks empty and
the scene after k cubes looks like a fresh layout with k fewer red cubes. Only a memory of the first frames (or
of one's own drops) tells how many are in. The expert remembers how many red cubes it saw at the start; the
number binned is that minus the red cubes still on the table. Its memoryless version cannot count: after each
cube it presses with probability 1/N (the rule of PressButtonN's memoryless expert), which succeeds with
probability ((N-1)/N)^(N-1)/N: 25 / 15 / 11% for N = 2 / 3 / 4, ~17% on average. The task's bound for any
memoryless policy is 1/S for S spare counts (20% at the default S = 5): the red cubes left on the table are in
view and the prompt gives N, so with r red cubes left the bin holds N - (r - s); it holds N exactly when r = s,
and the current frame alone cannot tell which of the S spare counts the layout drew ("N in, s spares" and "N - 1
in, s - 1 spares" look alike). Pressing at a fixed r is right for one spare count in S, and no mixture does better
(more only from weaker cues, such as which cells the remaining cubes sit in). With S = 2, the layout before
2026-12-23, that bound was 50% and a control arm trained without memory reached it; scripts/memvla_binfill_spares.py
splits a run's outcomes by spare count.
"""

from __future__ import annotations

import re
import zlib
from typing import Any

import numpy as np

from ..experts import CLOSE, HOME_YAW, OPEN, ButtonPressSkill, PickPlaceSkill, WaypointExpert
from . import objects
from .base import TABLE_TOP, MemoryTask, register_task
from .pick_place import yaw_of, yaw_quat

WORDS = {2: "two", 3: "three", 4: "four"}
COUNTS = range(min(WORDS), max(WORDS) + 1)   # N drawn uniformly from these (each has its prompt in WORDS)
assert set(COUNTS) == set(WORDS)
CUBE_HALF = 0.02
MAX_SPARES = 5  # the default spare counts: s in 1..5
MAX_RED = 4 + MAX_SPARES  # the most red cubes (N = 4, s = 5): with 2 others, 11 of the 12 grid cells
MAX_OTHER = 2
OTHER_RGBA = ((0.15, 0.7, 0.25, 1.0), (0.15, 0.35, 0.9, 1.0))  # green, blue
RED_RGBA = (0.85, 0.08, 0.08, 1.0)
LIFT_HEIGHT = 0.05
BIN_SIZE = (0.16, 0.16, 0.06)  # outer x, y, z (m)
BIN_WALL = 0.01
# Cube grid: 4 x 3 cells, 10 cm apart, so that open fingers (8 cm span) never land on a neighbour.
GRID_X = (-0.20, -0.10, 0.0, 0.10)
GRID_Y = (-0.10, 0.0, 0.10)
GRID_JITTER = 0.012
PARK_ORIGIN = np.array([2.0, 2.0, CUBE_HALF])  # on the floor, far outside every camera


def _bin_object(name: str):
    """robosuite's Bin, opaque and without a free joint (a static body moved with ``objects.place_static``)."""
    from robosuite.models.objects.composite import Bin

    class StaticBin(Bin):
        def _get_geom_attrs(self):
            attrs = super()._get_geom_attrs()
            attrs["joints"] = None
            return attrs

    return StaticBin(name, bin_size=BIN_SIZE, wall_thickness=BIN_WALL, transparent_walls=False)


def _check_n(n_cubes: int | None) -> None:
    if n_cubes is not None and n_cubes not in WORDS:
        raise ValueError(f"n_cubes must be one of {sorted(WORDS)} or None (drawn from the seed), got {n_cubes!r}")


@register_task("BinFill")
class BinFillTask(MemoryTask):
    default_horizon = 700

    def __init__(self, config=None, n_cubes: int | None = None, spares: int = MAX_SPARES, **options: Any):
        _check_n(n_cubes)
        if isinstance(spares, bool) or not isinstance(spares, int) or not 1 <= spares <= MAX_SPARES:
            raise ValueError(f"spares must be an int in 1..{MAX_SPARES} (spare red cubes drawn from 1..spares), "
                             f"got {spares!r}")
        self.n_cubes_option = n_cubes
        self.spares_option = spares
        self.counter = objects.PressCounter()
        self.binned_red = 0
        self.binned_other = 0
        self.press_ok = False
        self.early_press = False
        self.on_table: list[bool] = []
        super().__init__(config, **options)

    @property
    def max_red(self) -> int:
        """Red cube bodies built: N + s at most (N <= 4). The scene arrays (privileged/cube_*) have max_red +
        MAX_OTHER rows, so spares=2 gives the 8 rows of the layout before 2026-12-23 (models trained on it can
        serve it)."""
        return max(WORDS) + self.spares_option

    # ----- model ---------------------------------------------------------------------------------------------
    def _build_objects(self):
        self.reds = [objects.block(f"red{j}", CUBE_HALF, rgba=RED_RGBA) for j in range(self.max_red)]
        self.others = [objects.block(f"other{j}", CUBE_HALF, rgba=OTHER_RGBA[j]) for j in range(MAX_OTHER)]
        self.cubes = self.reds + self.others
        self.bin = _bin_object("bin")
        self.button = objects.spring_button("button", cap_rgba=(0.95, 0.85, 0.1, 1.0))
        return [*self.cubes, self.bin, self.button]

    def _setup_task_references(self):
        m = self.sim.model
        self.cube_bid = [m.body_name2id(c.root_body) for c in self.cubes]
        self.cube_geoms = [np.flatnonzero(m.geom_bodyid == b) for b in self.cube_bid]
        if not hasattr(self, "cube_rgba"):
            # robosuite calls this at every reset, by then with parked (transparent) cubes: keep the first copy.
            self.cube_rgba = [np.array(m.geom_rgba[g]) for g in self.cube_geoms]
        self.button_qadr = m.get_joint_qpos_addr(self.button.joints[0])

    def _sample_layout(self, rng):
        return self.draw_layout(rng, self.n_cubes_option, self.spares_option)

    @staticmethod
    def draw_layout(rng: np.random.Generator, n_cubes: int | None = None, spares: int = MAX_SPARES) -> dict[str, Any]:
        """One episode's layout from ``rng`` (no simulator): N asked (``n_cubes``, else drawn from 2-4), N + s red
        cubes (s uniform in 1..``spares``, independent of N), the distractors, bin and button.
        ``draw_layout(layout_rng(seed))`` is the layout ``TaskEnv.reset(seed=seed)`` builds."""
        n = int(rng.integers(COUNTS.start, COUNTS.stop)) if n_cubes is None else int(n_cubes)
        n_red = n + int(rng.integers(1, spares + 1))
        n_other = int(rng.integers(1, MAX_OTHER + 1))
        side = float(rng.choice([-1.0, 1.0]))
        cells = np.array([(x, y) for x in GRID_X for y in GRID_Y])
        picked = rng.choice(len(cells), size=n_red + n_other, replace=False)
        xy = cells[picked] + rng.uniform(-GRID_JITTER, GRID_JITTER, size=(len(picked), 2))
        yaw = rng.uniform(-np.pi / 4, np.pi / 4, size=len(picked))
        return {
            "n": n,
            "n_red": n_red,
            "n_other": n_other,
            "cube_xy": xy,  # first n_red rows are red
            "cube_yaw": yaw,
            "bin_xy": np.array([rng.uniform(-0.06, 0.06), side * 0.26]),
            "button_xy": np.array([rng.uniform(-0.12, 0.0), -side * 0.27]),
        }

    def _apply_layout(self, layout):
        m = self.sim.model
        used = [*range(layout["n_red"]), *range(self.max_red, self.max_red + layout["n_other"])]
        self.on_table = [False] * len(self.cubes)
        for j in range(len(self.cubes)):
            self._park(j)
        for row, j in enumerate(used):
            (x, y), yaw = layout["cube_xy"][row], layout["cube_yaw"][row]
            self.set_free_body(self.cubes[j], [x, y, TABLE_TOP + CUBE_HALF], yaw_quat(yaw))
            m.geom_rgba[self.cube_geoms[j]] = self.cube_rgba[j]
            self.on_table[j] = True
        objects.place_static(self.sim, self.bin, [*layout["bin_xy"], TABLE_TOP + BIN_SIZE[2] / 2])
        objects.place_static(self.sim, self.button, [*layout["button_xy"], TABLE_TOP])
        self.counter.reset()
        self.binned_red = 0
        self.binned_other = 0
        self.press_ok = False
        self.early_press = False

    def _park(self, j: int) -> None:
        """Take cube ``j`` out of the scene: on the floor far away, invisible, at rest."""
        self.set_free_body(self.cubes[j], PARK_ORIGIN + [0.12 * j, 0.0, 0.0])
        self.sim.data.set_joint_qvel(self.cubes[j].joints[0], np.zeros(6))
        self.sim.model.geom_rgba[self.cube_geoms[j], 3] = 0.0
        self.on_table[j] = False

    # ----- events --------------------------------------------------------------------------------------------
    def _on_substep(self):
        if self.counter.update(float(self.sim.data.qpos[self.button_qadr])):
            if self.binned_red == self.n and self.binned_other == 0 and self.counter.count == 1:
                self.press_ok = True
            elif not self.press_ok:
                self.early_press = True

    def in_bin(self, pos: np.ndarray) -> bool:
        """Cube centre inside the bin walls and below the rim."""
        inner = BIN_SIZE[0] / 2 - BIN_WALL
        d = np.abs(pos[:2] - self.layout["bin_xy"])
        return bool(np.all(d < inner) and pos[2] < TABLE_TOP + BIN_SIZE[2])

    def _post_action(self, action):
        out = super()._post_action(action)
        # Once per control step: a cube that landed in the bin and was let go is counted and taken away.
        moved = False
        for j, c in enumerate(self.cubes):
            if self.on_table[j] and self.in_bin(self.body_pos(self.cube_bid[j])) and not self.touching(c):
                if j < self.max_red:
                    self.binned_red += 1
                else:
                    self.binned_other += 1
                self._park(j)
                moved = True
        if moved:
            self.sim.forward()
        return out

    # ----- task API ------------------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(self.layout["n"])

    def instruction(self) -> str:
        return self._instruction(self.n)

    @staticmethod
    def _instruction(n: int) -> str:
        return f"put {WORDS[n]} red cubes in the bin, then press the yellow button"

    @classmethod
    def instructions(cls, n_cubes: int | None = None, **options):
        _check_n(n_cubes)
        return tuple(cls._instruction(n) for n in ([n_cubes] if n_cubes is not None else COUNTS))

    def stage_names(self):
        names = []
        for i in range(1, self.n + 1):
            names += [f"lift red cube {i}", f"red cube {i} in the bin"]
        return (*names, "press the button with N cubes in")

    def red_lifted(self) -> bool:
        for j in range(self.max_red):
            if self.on_table[j]:
                pos = self.body_pos(self.cube_bid[j])
                if pos[2] > TABLE_TOP + CUBE_HALF + LIFT_HEIGHT:
                    return True
        return False

    def stage_flags(self):
        lifted = self.red_lifted()
        flags = []
        for i in range(1, self.n + 1):
            flags += [lifted, self.binned_red >= i]
        return np.array([*flags, self.press_ok])

    def fail_flag(self):
        return bool(self.early_press or self.binned_other > 0 or self.binned_red > self.n)

    def privileged_obs(self):
        # Only what is on the table, packed to the front in a fixed order: a parked cube leaves no empty slot
        # behind, so the number already binned is not readable here either.
        k = len(self.cubes)
        pos, yaw, red, valid = np.zeros((k, 3)), np.zeros(k), np.zeros(k), np.zeros(k)
        row = 0
        for j in range(k):
            if self.on_table[j]:
                pos[row] = self.body_pos(self.cube_bid[j])
                yaw[row] = yaw_of(np.array(self.sim.data.body_xquat[self.cube_bid[j]]))
                red[row] = float(j < self.max_red)
                valid[row] = 1.0
                row += 1
        return {
            "cube_pos": pos,
            "cube_yaw": yaw,
            "cube_red": red,
            "cube_valid": valid,
            "bin_pos": np.array([*self.layout["bin_xy"], TABLE_TOP + BIN_SIZE[2]]),
            "button_pos": np.array([*self.layout["button_xy"], TABLE_TOP + objects.BUTTON_TOP_Z]),
            "button_q": np.array([self.sim.data.qpos[self.button_qadr]]),
        }

    @classmethod
    def make_expert(cls, memoryless: bool = False):
        return BinFillExpert(memoryless=memoryless)


def parse_count(prompt: str) -> int:
    for n, w in WORDS.items():
        if re.search(rf"\bput {w}\b", prompt):
            return n
    raise ValueError(f"no cube count in instruction {prompt!r}")


class BinFillExpert(WaypointExpert):
    """Bin red cubes one at a time until N are in, then press the button.

    Reads ``prompt`` (N) and ``privileged/cube_*``, ``privileged/bin_pos``, ``privileged/button_*``.
    Memory: the number of red cubes on the table in the first observation (binned = that - red cubes left).
    Memoryless: no count; after each cube it presses with probability 1/N (a generator seeded from the first
    observation, so a run is reproducible).
    """

    DROP_CLEARANCE = 0.025  # cube bottom this far above the rim when the fingers open

    def reset(self):
        self.phase = "start"
        self.initial_red: int | None = None
        self.skill: Any = None
        self.cube_xy: np.ndarray | None = None
        self.rng: np.random.Generator | None = None

    # Cubes are symmetric under quarter turns, so grasp a quarter turn from the shared skill's choice: the
    # wrist then stays near the Panda's home yaw and joint 7 away from its limit on the +y side.
    yaw_offset = HOME_YAW

    @staticmethod
    def _reds(obs) -> np.ndarray:
        valid = np.asarray(obs["privileged/cube_valid"]) > 0.5
        red = np.asarray(obs["privileged/cube_red"]) > 0.5
        return np.flatnonzero(valid & red)

    def _decide(self, obs, n: int) -> None:
        reds = self._reds(obs)
        if self.memoryless:
            first = self.phase == "start"
            press = (not first) and bool(self.rng.random() < 1.0 / n)
        else:
            press = self.initial_red - len(reds) >= n
        if press or len(reds) == 0:
            self.skill, self.phase = ButtonPressSkill(), "press"
        else:
            self.cube_xy = np.asarray(obs["privileged/cube_pos"], float)[reds[0], :2]
            self.skill, self.phase = PickPlaceSkill(), "bin"

    def act(self, obs):
        n = parse_count(str(obs["prompt"]))
        if self.phase == "start":
            self.initial_red = len(self._reds(obs))
            self.rng = np.random.default_rng(zlib.crc32(np.asarray(obs["privileged/button_pos"]).tobytes()))
            self._decide(obs, n)
        if self.phase == "bin":
            reds = self._reds(obs)
            if len(reds) == 0:  # the cube was binned before the skill finished its retreat
                a = self.move(obs, self.eef(obs)[0] + [0, 0, 0.02], OPEN)
                self._decide(obs, n)
                return a.astype(np.float32)
            # Follow the chosen cube by position (rows shift when a cube leaves the table).
            cube_pos = np.asarray(obs["privileged/cube_pos"], float)
            j = reds[int(np.argmin(np.linalg.norm(cube_pos[reds, :2] - self.cube_xy, axis=1)))]
            if self.skill.phase in ("hover", "descend", "close", "lift"):
                self.cube_xy = cube_pos[j, :2]
            place = np.asarray(obs["privileged/bin_pos"], float) + [0, 0, CUBE_HALF + self.DROP_CLEARANCE]
            a = self.skill.step(self, obs, cube_pos[j], float(obs["privileged/cube_yaw"][j]), place)
            if self.skill.done:
                self._decide(obs, n)
            return a.astype(np.float32)
        if self.phase == "press":
            a = self.skill.step(self, obs, obs["privileged/button_pos"], float(obs["privileged/button_q"][0]))
            if self.skill.done:
                self.phase = "done"
            return a.astype(np.float32)
        top = np.asarray(obs["privileged/button_pos"], float)
        return self.move(obs, top + [0, 0, 0.12], CLOSE).astype(np.float32)
