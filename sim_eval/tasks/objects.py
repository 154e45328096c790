"""Shared MJCF objects for the memory tasks: spring buttons, flat marks (mats, pads, targets), blocks.

The factories import robosuite inside the function; :class:`PressCounter` (the RMBench press rule) is plain
Python and is unit-tested on its own. (Importing this module still imports the ``tasks`` package, which
registers every task and therefore needs robosuite.)

Spring button (docs/sim_eval.md): a fixed housing with a cap on a vertical slide joint. The joint has a spring
(``stiffness``, ``springref=0``) and damping, so the cap returns by itself when released. The joint range is
[-12 mm, 0]; a press counts when the joint goes below ``PRESS_BELOW`` (-5 mm) and the button re-arms when it
comes back above ``REARM_ABOVE`` (-1 mm). With a 20 g cap and 400 N/m the gravity sag is 0.5 mm, well
inside the re-arm band, and pushing it past -5 mm takes ~2 N, which the OSC arm does easily with closed
fingers. Counting is done every physics substep (``MemoryTask._on_substep``), so even a brief press is seen.

Buttons and marks carry no free joint: they are static bodies that a task moves each reset by writing
``sim.model.body_pos`` (legal in MuJoCo for bodies without joints, and needed because ``hard_reset=False``
never recompiles the model).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

PRESS_BELOW = -0.005  # m: joint below this = pressed (a press is counted on the way down)
REARM_ABOVE = -0.001  # m: joint above this = released (re-armed for the next press)

# Button geometry (m). Heights are measured from the body origin, which sits on the table surface.
BUTTON_BASE_HALF = (0.035, 0.035, 0.01)  # housing box half-sizes
BUTTON_CAP_RADIUS = 0.022
BUTTON_CAP_HALF_HEIGHT = 0.008
BUTTON_CAP_REST_Z = 0.034  # cap centre at rest: housing top (0.02) + 6 mm gap + cap half height
BUTTON_TRAVEL = 0.012
BUTTON_TOP_Z = BUTTON_CAP_REST_Z + BUTTON_CAP_HALF_HEIGHT  # 0.042: top surface of the cap at rest


@dataclass
class PressCounter:
    """Counts presses of one spring button from its joint position (RMBench rule, with hysteresis).

    ``update(q)`` returns True exactly at the sample where a new press is counted.
    """

    press_below: float = PRESS_BELOW
    rearm_above: float = REARM_ABOVE
    count: int = 0
    armed: bool = True
    pressed: bool = field(default=False)

    def reset(self) -> None:
        self.count = 0
        self.armed = True
        self.pressed = False

    def update(self, q: float) -> bool:
        if self.armed and q < self.press_below:
            self.count += 1
            self.armed = False
            self.pressed = True
            return True
        if not self.armed and q > self.rearm_above:
            self.armed = True
            self.pressed = False
        return False


def _xml_object(xml: str, name: str):
    """Build a robosuite MujocoXMLObject (no free joint) from an MJCF string."""
    from robosuite.models.objects import MujocoXMLObject

    fd, path = tempfile.mkstemp(suffix=".xml", prefix=f"dynamem_{name}_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(xml)
        return MujocoXMLObject(path, name=name, joints=None, obj_type="all", duplicate_collision_geoms=True)
    finally:
        os.unlink(path)


def _rgba(c) -> str:
    return " ".join(f"{float(v):.3f}" for v in c)


def spring_button(name: str, cap_rgba=(0.85, 0.1, 0.1, 1.0), base_rgba=(0.25, 0.25, 0.28, 1.0),
                  stiffness: float = 400.0, damping: float = 2.0):
    """A spring button object. Its slide joint is ``f"{name}_press"`` (``obj.joints[0]``).

    The cap body is ``f"{name}_cap"``; the top of the cap rests at ``BUTTON_TOP_Z`` above the body origin.
    """
    bx, by, bz = BUTTON_BASE_HALF
    xml = f"""<mujoco model="{name}">
  <worldbody>
    <body>
      <body name="object">
        <geom name="housing" type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" rgba="{_rgba(base_rgba)}"
              group="0" friction="1 0.005 0.0001"/>
        <body name="cap" pos="0 0 {BUTTON_CAP_REST_Z}">
          <inertial pos="0 0 0" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
          <joint name="press" type="slide" axis="0 0 1" range="{-BUTTON_TRAVEL} 0" limited="true"
                 stiffness="{stiffness}" springref="0" damping="{damping}" armature="0.001"/>
          <geom name="cap" type="cylinder" size="{BUTTON_CAP_RADIUS} {BUTTON_CAP_HALF_HEIGHT}"
                rgba="{_rgba(cap_rgba)}" group="0" friction="1 0.005 0.0001"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"""
    obj = _xml_object(xml, name)
    return obj


def flat_mark(name: str, half_size=(0.05, 0.05), rgba=(0.2, 0.5, 0.9, 1.0), thickness: float = 0.002):
    """A thin visual-only plate lying on the table (mat, pad, target). No collision: blocks rest on the table.

    Body origin on the table surface; the plate occupies z in [0, thickness].
    """
    hx, hy = half_size
    xml = f"""<mujoco model="{name}">
  <worldbody>
    <body>
      <body name="object">
        <geom name="plate" type="box" size="{hx} {hy} {thickness / 2}" pos="0 0 {thickness / 2}"
              rgba="{_rgba(rgba)}" group="1" contype="0" conaffinity="0" mass="1e-6"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""
    return _xml_object(xml, name)


def block(name: str, half: float = 0.02, rgba=(0.9, 0.6, 0.1, 1.0), density: float = 500.0):
    """A free-floating cube (free joint ``obj.joints[0]``), friction high enough for a firm Panda grasp."""
    from robosuite.models.objects import BoxObject

    return BoxObject(
        name=name,
        size=[half, half, half],
        rgba=list(rgba),
        density=density,
        friction=[1.5, 0.005, 0.0001],
        solref=[0.01, 1.0],
    )


def place_static(sim, obj, pos) -> None:
    """Move a jointless object to ``pos`` (world, (3,)); takes effect at the next ``sim.forward()``."""
    bid = sim.model.body_name2id(obj.root_body)
    sim.model.body_pos[bid] = np.asarray(pos, dtype=float)
