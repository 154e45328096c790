"""PressButtonN — count your own actions (RMBench press_button; RMA "pour twice").

Layout: one red spring button (the counter) and one green spring button (confirm), positions drawn from the
seed; N in {1..4} drawn from the seed (or fixed by the ``n_presses`` option) and given in the instruction.
Stages: press k for k = 1..N (the red button's press count reaches k) -> confirm (a green press while the
count equals N). Fail: count > N, or a confirm press while the count is not N (early confirm).

Nothing in the observation tells how many presses were made (a released button looks the same after 1 or
3 presses), so the expert must count. Its memoryless version cannot: after each press it confirms with
probability 1/N (the best a stateless policy can do), success ~ ((N-1)/N)^(N-1)/N, i.e. 100/25/15/11%.
"""

from __future__ import annotations

import re
import zlib
from typing import Any

import numpy as np

from ..experts import CLOSE, ButtonPressSkill, WaypointExpert
from . import objects
from .base import TABLE_TOP, MemoryTask, register_task

WORDS = {1: "once", 2: "twice", 3: "three times", 4: "four times"}
COUNTS = range(min(WORDS), max(WORDS) + 1)   # N drawn uniformly from these (each has its prompt in WORDS)
assert set(COUNTS) == set(WORDS)


def _check_n(n_presses: int | None) -> None:
    if n_presses is not None and n_presses not in WORDS:
        raise ValueError(f"n_presses must be one of {sorted(WORDS)} or None (drawn from the seed), got {n_presses!r}")


@register_task("PressButtonN")
class PressButtonNTask(MemoryTask):
    default_horizon = 400

    def __init__(self, config=None, n_presses: int | None = None, **options: Any):
        _check_n(n_presses)
        self.n_presses_option = n_presses
        self.counter = objects.PressCounter()
        self.confirm_counter = objects.PressCounter()
        self.confirm_ok = False
        self.bad_confirm = False
        super().__init__(config, **options)

    def _build_objects(self):
        self.button = objects.spring_button("button", cap_rgba=(0.85, 0.1, 0.1, 1.0))
        self.confirm = objects.spring_button("confirm", cap_rgba=(0.1, 0.75, 0.2, 1.0))
        return [self.button, self.confirm]

    def _setup_task_references(self):
        m = self.sim.model
        self.button_qadr = m.get_joint_qpos_addr(self.button.joints[0])
        self.confirm_qadr = m.get_joint_qpos_addr(self.confirm.joints[0])

    def _sample_layout(self, rng):
        n = int(rng.integers(COUNTS.start, COUNTS.stop))
        if self.n_presses_option is not None:
            n = int(self.n_presses_option)
        while True:
            b = rng.uniform([-0.10, -0.20], [0.12, 0.20])
            c = rng.uniform([-0.10, -0.20], [0.12, 0.20])
            if np.linalg.norm(b - c) > 0.18:
                break
        return {"n": n, "button_xy": b, "confirm_xy": c}

    def _apply_layout(self, layout):
        objects.place_static(self.sim, self.button, [*layout["button_xy"], TABLE_TOP])
        objects.place_static(self.sim, self.confirm, [*layout["confirm_xy"], TABLE_TOP])
        self.counter.reset()
        self.confirm_counter.reset()
        self.confirm_ok = False
        self.bad_confirm = False

    def _on_substep(self):
        self.counter.update(float(self.sim.data.qpos[self.button_qadr]))
        if self.confirm_counter.update(float(self.sim.data.qpos[self.confirm_qadr])):
            if self.counter.count == self.layout["n"] and self.confirm_counter.count == 1:
                self.confirm_ok = True
            else:
                self.bad_confirm = True

    @property
    def n(self) -> int:
        return int(self.layout["n"])

    def instruction(self) -> str:
        return self._instruction(self.n)

    @staticmethod
    def _instruction(n: int) -> str:
        return f"press the red button {WORDS[n]}, then press the green button"

    @classmethod
    def instructions(cls, n_presses: int | None = None, **options):
        _check_n(n_presses)
        return tuple(cls._instruction(n) for n in ([n_presses] if n_presses is not None else COUNTS))

    def stage_names(self):
        return tuple(f"press {k}" for k in range(1, self.n + 1)) + ("confirm with count == N",)

    def stage_flags(self):
        c = self.counter.count
        return np.array([c >= k for k in range(1, self.n + 1)] + [self.confirm_ok])

    def fail_flag(self):
        return bool(self.counter.count > self.n or self.bad_confirm)

    def privileged_obs(self):
        top = TABLE_TOP + objects.BUTTON_TOP_Z
        return {
            "button_pos": np.array([*self.layout["button_xy"], top]),
            "confirm_pos": np.array([*self.layout["confirm_xy"], top]),
            # current depression of each cap (m, <= 0): what a camera could see, not the count
            "button_q": np.array([self.sim.data.qpos[self.button_qadr]]),
            "confirm_q": np.array([self.sim.data.qpos[self.confirm_qadr]]),
        }

    @classmethod
    def make_expert(cls, memoryless: bool = False):
        return PressButtonNExpert(memoryless=memoryless)


def parse_count(prompt: str) -> int:
    for n, w in WORDS.items():
        if re.search(rf"\b{w}\b", prompt):
            return n
    raise ValueError(f"no press count in instruction {prompt!r}")


class PressButtonNExpert(WaypointExpert):
    """Counts its own presses (the memory); reads N from ``prompt``, buttons from ``privileged/*``.

    Memoryless: no count; after each press it confirms with probability 1/N (stateless). Its random draws
    come from a generator seeded by the first observation, so a run is reproducible.
    """

    def reset(self):
        self.presses = 0
        self.press: ButtonPressSkill | None = None
        self.target = "button"
        self.finished = False
        self.rng: np.random.Generator | None = None

    def act(self, obs):
        n = parse_count(str(obs["prompt"]))
        if self.rng is None:
            self.rng = np.random.default_rng(zlib.crc32(np.asarray(obs["privileged/button_pos"]).tobytes()))
        if self.finished:
            top = np.asarray(obs["privileged/confirm_pos"], float)
            return self.move(obs, top + [0, 0, 0.12], CLOSE).astype(np.float32)
        if self.press is None:
            self.press = ButtonPressSkill()
        key = self.target
        a = self.press.step(self, obs, obs[f"privileged/{key}_pos"], float(obs[f"privileged/{key}_q"][0]))
        if self.press.done:
            self.press = None
            if key == "confirm":
                self.finished = True
            else:
                self.presses += 1
                if self.memoryless:
                    go_confirm = bool(self.rng.random() < 1.0 / n)
                    self.presses = 0  # forget
                else:
                    go_confirm = self.presses >= n
                self.target = "confirm" if go_confirm else "button"
        return a.astype(np.float32)
