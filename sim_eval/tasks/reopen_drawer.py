"""ReopenDrawer — re-visit a place seen before (MemoryBench reopen_drawer; RMA task 5).

Layout: an articulated cabinet with three identical drawers side by side (``tasks/cabinet.py``) and a red spring
button beside it; one drawer, drawn from the seed, starts pulled out. The cabinet position, the button's side and
position, and how far the drawer is out are drawn from the seed too.

Stages: close drawer i (joint < 1 cm) -> press the button (a press counted after the close) -> open drawer i
again (joint > 8 cm). Fail: any other drawer pulled out more than 3 cm.

Once the drawer is closed all three drawers look the same (the closed fronts tile the face, nothing marks the
one that was open), so from the button press on only a memory of the first frames tells which drawer to open.
The expert remembers which drawer it found open. Its memoryless version is the same expert without that
memory: at the re-open step it picks one of the three drawers uniformly, so it succeeds one time in three
(the memoryless ceiling in docs/sim_eval.md, 33%).
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from ..experts import CLOSE, HOME_YAW, OPEN, ButtonPressSkill, WaypointExpert
from . import objects
from .base import TABLE_TOP, MemoryTask, register_task
from .cabinet import CABINET, drawer_cabinet

NUM_DRAWERS = CABINET.num_drawers
CLOSED_BELOW = 0.01  # m: drawer joint below this = closed
OPEN_ABOVE = 0.08  # m: the re-open stage
OTHER_OPEN_FAIL = 0.03  # m: another drawer out by more than this = fail
CABINET_X = 0.12  # nominal x of the cabinet centre (its front is then ~1 cm in front of the table centre)
BUTTON_SIDE_GAP = 0.34  # |y| of the button from the cabinet centre line


@register_task("ReopenDrawer")
class ReopenDrawerTask(MemoryTask):
    default_horizon = 400

    def __init__(self, config=None, **options: Any):
        self.counter = objects.PressCounter()
        self._presses_at_step_start = 0
        self._press_event = False
        super().__init__(config, **options)

    def _build_objects(self):
        self.cabinet = drawer_cabinet("cabinet")
        self.button = objects.spring_button("button", cap_rgba=(0.85, 0.1, 0.1, 1.0))
        return [self.cabinet, self.button]

    def _setup_task_references(self):
        m = self.sim.model
        prefix = self.cabinet.naming_prefix
        self.slide_qadr = [m.get_joint_qpos_addr(f"{prefix}drawer{k}_slide") for k in range(NUM_DRAWERS)]
        self.slide_vadr = [m.get_joint_qvel_addr(f"{prefix}drawer{k}_slide") for k in range(NUM_DRAWERS)]
        self.handle_site = [m.site_name2id(f"{prefix}d{k}_handle") for k in range(NUM_DRAWERS)]
        self.button_qadr = m.get_joint_qpos_addr(self.button.joints[0])

    def _sample_layout(self, rng):
        cab = np.array([CABINET_X + rng.uniform(-0.02, 0.02), rng.uniform(-0.05, 0.05)])
        side = float(rng.choice([-1.0, 1.0]))
        button = np.array([rng.uniform(-0.15, -0.05), cab[1] + side * BUTTON_SIDE_GAP + rng.uniform(-0.02, 0.02)])
        return {
            "open_drawer": int(rng.integers(NUM_DRAWERS)),
            "open_q": float(rng.uniform(0.10, 0.13)),
            "cabinet_xy": cab,
            "button_xy": button,
        }

    def _apply_layout(self, layout):
        objects.place_static(self.sim, self.cabinet, [*layout["cabinet_xy"], TABLE_TOP])
        objects.place_static(self.sim, self.button, [*layout["button_xy"], TABLE_TOP])
        for k in range(NUM_DRAWERS):
            self.sim.data.qpos[self.slide_qadr[k]] = layout["open_q"] if k == layout["open_drawer"] else 0.0
            self.sim.data.qvel[self.slide_vadr[k]] = 0.0
        self.counter.reset()
        self._presses_at_step_start = 0
        self._press_event = False

    def _pre_action(self, action, policy_step=False):
        if policy_step:  # first physics substep of a control step
            self._presses_at_step_start = self.counter.count
        super()._pre_action(action, policy_step)

    def _on_substep(self):
        self.counter.update(float(self.sim.data.qpos[self.button_qadr]))

    # ----- task API ------------------------------------------------------------------------------------------
    def drawer_q(self) -> np.ndarray:
        """(NUM_DRAWERS,) drawer openings in m (0 closed)."""
        return np.array([self.sim.data.qpos[a] for a in self.slide_qadr])

    def pressed_this_step(self) -> bool:
        """A press was counted during the last control step (an event, so a press before the close is no help)."""
        return self.counter.count > self._presses_at_step_start

    @property
    def target(self) -> int:
        return int(self.layout["open_drawer"])

    def instruction(self) -> str:
        return self.instructions()[0]

    @classmethod
    def instructions(cls, **options):
        return ("close the open drawer, press the red button, then open that same drawer again",)

    def stage_names(self):
        return (f"close drawer {self.target}", "press the button", f"open drawer {self.target} again")

    def stage_flags(self):
        q = self.drawer_q()
        return np.array([q[self.target] < CLOSED_BELOW, self.pressed_this_step(), q[self.target] > OPEN_ABOVE])

    def fail_flag(self):
        q = self.drawer_q()
        return bool(any(q[k] > OTHER_OPEN_FAIL for k in range(NUM_DRAWERS) if k != self.target))

    def privileged_obs(self):
        # Simulator state a camera could see (drawer openings, handle and button positions), not the layout's
        # "open_drawer": once the drawer is closed that is exactly what must be remembered.
        return {
            "drawer_q": self.drawer_q(),
            "handle_pos": np.array([self.sim.data.site_xpos[s] for s in self.handle_site]),
            "button_pos": np.array([*self.layout["button_xy"], TABLE_TOP + objects.BUTTON_TOP_Z]),
            "button_q": np.array([self.sim.data.qpos[self.button_qadr]]),
        }

    @classmethod
    def make_expert(cls, memoryless: bool = False):
        return ReopenDrawerExpert(memoryless=memoryless)


class DrawerMove:
    """Grasp drawer ``k``'s bar from above and slide the drawer to opening ``q_target``, then let go and rise.

    Phases: hover above the bar -> descend around it (fingers open, along y) -> close -> pull/push along x until
    the joint is within 5 mm of the target -> open -> rise.
    """

    HOVER = 0.10
    CLOSE_STEPS = 8
    OPEN_STEPS = 6

    def __init__(self, k: int, q_target: float):
        self.k, self.q_target = int(k), float(q_target)
        self.phase, self.t = "hover", 0
        self._release: np.ndarray | None = None

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def step(self, ex: WaypointExpert, obs) -> np.ndarray:
        bar = np.asarray(obs["privileged/handle_pos"], float)[self.k]
        q = float(np.asarray(obs["privileged/drawer_q"])[self.k])
        self.t += 1
        if self.phase == "hover":
            tgt = bar + [0, 0, self.HOVER]
            if ex.reached(obs, tgt, 0.015) and self.t > 2:
                self._next("descend")
            return ex.move(obs, tgt, OPEN)
        if self.phase == "descend":
            if ex.reached(obs, bar, 0.006) or self.t > 60:
                self._next("grasp")
            return ex.move(obs, bar, OPEN, max_pos=0.6)
        if self.phase == "grasp":
            if self.t >= self.CLOSE_STEPS:
                self._next("slide")
            return ex.move(obs, bar, CLOSE, max_pos=0.3)
        if self.phase == "slide":
            # The bar moves with the drawer (-x when q grows): aim where the bar is at q_target.
            tgt = bar + [q - self.q_target, 0, 0]
            if abs(q - self.q_target) < 0.005 or self.t > 80:
                self._release = ex.eef(obs)[0]
                self._next("release")
            return ex.move(obs, tgt, CLOSE, max_pos=0.5)
        if self.phase == "release":
            if self.t >= self.OPEN_STEPS:
                self._next("rise")
            return ex.move(obs, self._release, OPEN)
        if self.phase == "rise":
            tgt = self._release + [0, 0, self.HOVER]
            if ex.reached(obs, tgt, 0.02):
                self._next("done")
            return ex.move(obs, tgt, OPEN)
        return ex.move(obs, ex.eef(obs)[0], OPEN)


class ReopenDrawerExpert(WaypointExpert):
    """Close the open drawer, press the button, re-open the drawer it remembers.

    Reads ``privileged/drawer_q``, ``privileged/handle_pos``, ``privileged/button_pos``, ``privileged/button_q``.
    Memory: the index of the drawer that was open in the first observation. Memoryless: at the re-open step it
    draws a drawer uniformly (a generator seeded from the first observation, so a run is reproducible).
    """

    def reset(self):
        self.phase = "start"
        self.remembered: int | None = None
        self.skill: Any = None
        self.rng: np.random.Generator | None = None

    # Every motion keeps the Panda's home wrist yaw (fingers closing along y), which the bar grasp needs;
    # the shared skills' yaw 0 would turn joint 7 a quarter turn towards its limit, and it hits that
    # limit over a button on the +y side of the table.
    yaw_offset = HOME_YAW

    def act(self, obs):
        if self.phase == "start":
            q = np.asarray(obs["privileged/drawer_q"], float)
            self.remembered = int(np.argmax(q))
            self.rng = np.random.default_rng(zlib.crc32(np.asarray(obs["privileged/button_pos"]).tobytes()))
            self.skill = DrawerMove(self.remembered, 0.0)
            self.phase = "close"
        if self.phase == "close":
            a = self.skill.step(self, obs)
            if self.skill.done:
                self.skill, self.phase = ButtonPressSkill(), "press"
            return a.astype(np.float32)
        if self.phase == "press":
            a = self.skill.step(self, obs, obs["privileged/button_pos"], float(obs["privileged/button_q"][0]))
            if self.skill.done:
                if self.memoryless:
                    self.remembered = None  # forget: every closed drawer looks the same
                    k = int(self.rng.integers(NUM_DRAWERS))
                else:
                    k = self.remembered
                self.skill, self.phase = DrawerMove(k, 0.12), "reopen"
            return a.astype(np.float32)
        if self.phase == "reopen":
            a = self.skill.step(self, obs)
            if self.skill.done:
                self.phase = "done"
            return a.astype(np.float32)
        return self.move(obs, self.eef(obs)[0], OPEN).astype(np.float32)
