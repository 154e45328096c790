"""An articulated cabinet: N identical drawers side by side, each on a slide joint, each with a vertical bar handle.

Frame of the object (its body origin sits on the table surface, centred under the cabinet): the drawers open
towards ``-x`` (the robot side), the row of drawers runs along ``y``, ``z`` is up. Drawer ``k`` (k = 0 is the
most negative ``y``) has the slide joint ``f"{name}_drawer{k}_slide"`` with ``q = 0`` closed and ``q > 0``
pulled out by ``q`` metres (range ``[0, DRAWER_TRAVEL]``).

Why this shape (the Panda must open and close every drawer with a top-down gripper, and identical drawers must
look identical once closed):

- side by side rather than stacked, so reaching one handle never passes another drawer's handle;
- the handle is a vertical bar on two posts, 5 cm in front of the drawer front. A gripper pointing down with
  its fingers closing along ``y`` straddles the bar from above and pinches it (a real grasp, not a hook), then
  pulls or pushes along ``x``; the posts are thinner than the bar, so they pass between the fingers;
- drawers never touch the carcass, so a drawer cannot jam: the joint limits (0 and ``travel``) are its only
  stops. MuJoCo's parent-child filter does not help here (the carcass is welded to the world, and the filter
  skips world-welded bodies), so the collision bits do it: carcass geoms have ``contype=2``, drawer geoms
  ``contype=4``, both ``conaffinity=1``; a pair collides when ``contype & conaffinity`` is non-zero either way
  round, so carcass-drawer and drawer-drawer pairs never collide while both still collide with the robot, the
  table and loose objects (all ``contype = conaffinity = 1``);
- the slide joints carry damping and a little friction loss, so a drawer stays where it was left and does not
  drift when the arm brushes the cabinet.

Nothing here is random: a task moves the cabinet each reset by writing ``sim.model.body_pos`` (the cabinet has no
free joint) and sets drawer openings with ``sim.data.qpos``.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

__all__ = ["CABINET", "CabinetGeometry", "drawer_cabinet"]


@dataclass(frozen=True)
class CabinetGeometry:
    """Dimensions of the cabinet (m). Defaults are sized for the Panda on robosuite's 0.8 m table."""

    num_drawers: int = 3
    drawer_width: float = 0.13  # inner width of one bay (y)
    wall: float = 0.012  # carcass wall / divider thickness
    depth: float = 0.22  # carcass depth (x)
    height: float = 0.13  # carcass height (z)
    travel: float = 0.16  # slide joint range: 0 (closed) .. travel (fully out)
    handle_offset: float = 0.05  # bar axis in front of the drawer front face (-x)
    handle_half_length: float = 0.035  # half length of the vertical bar
    handle_radius: float = 0.008
    handle_z: float = 0.07  # bar centre above the carcass bottom
    joint_damping: float = 8.0
    joint_frictionloss: float = 0.5

    @property
    def width(self) -> float:
        """Carcass width along y."""
        return self.num_drawers * self.drawer_width + (self.num_drawers + 1) * self.wall

    def drawer_y(self, k: int) -> float:
        """y of drawer ``k``'s centre line in the cabinet frame."""
        return -self.width / 2 + self.wall + self.drawer_width / 2 + k * (self.drawer_width + self.wall)

    @property
    def front_x(self) -> float:
        """x of the carcass front plane (the closed drawer fronts lie just in front of it)."""
        return -self.depth / 2

    def handle_local(self, k: int, q: float = 0.0) -> np.ndarray:
        """(3,) centre of drawer ``k``'s bar in the cabinet frame when its joint is at ``q``."""
        x = self.front_x - self.wall - self.handle_offset - q
        return np.array([x, self.drawer_y(k), self.handle_z])


CABINET = CabinetGeometry()


CARCASS_BITS = 'contype="2" conaffinity="1"'
DRAWER_BITS = 'contype="4" conaffinity="1"'


def _box(name: str, center, half, rgba, extra: str = CARCASS_BITS) -> str:
    c = " ".join(f"{v:.4f}" for v in center)
    h = " ".join(f"{v:.4f}" for v in half)
    r = " ".join(f"{v:.3f}" for v in rgba)
    return f'<geom name="{name}" type="box" pos="{c}" size="{h}" rgba="{r}" group="0" {extra}/>'


def _cylinder(name: str, center, size, rgba, extra: str = CARCASS_BITS) -> str:
    c = " ".join(f"{v:.4f}" for v in center)
    r = " ".join(f"{v:.3f}" for v in rgba)
    return (f'<geom name="{name}" type="cylinder" pos="{c}" size="{size[0]:.4f} {size[1]:.4f}" rgba="{r}" '
            f'group="0" friction="1.5 0.005 0.0001" {extra}/>')


def cabinet_xml(name: str, geo: CabinetGeometry = CABINET, body_rgba=(0.55, 0.42, 0.3, 1.0),
                front_rgba=(0.72, 0.58, 0.42, 1.0), handle_rgba=(0.75, 0.75, 0.78, 1.0)) -> str:
    """The MJCF text of the cabinet in robosuite's object layout (``body/body[@name='object']``)."""
    t, d, h, wd = geo.wall, geo.depth, geo.height, geo.width
    carcass = [
        _box("bottom", (0, 0, t / 2), (d / 2, wd / 2, t / 2), body_rgba),
        _box("top", (0, 0, h - t / 2), (d / 2, wd / 2, t / 2), body_rgba),
        _box("back", (d / 2 - t / 2, 0, h / 2), (t / 2, wd / 2, h / 2 - t), body_rgba),
    ]
    for j in range(geo.num_drawers + 1):
        y = -wd / 2 + t / 2 + j * (geo.drawer_width + t)
        carcass.append(_box(f"wall{j}", (0, y, h / 2), (d / 2, t / 2, h / 2 - t), body_rgba))

    inner_len = d - 2 * t - 0.006  # drawer box length behind its front
    box_h = 0.035  # half height of the drawer box walls
    bw = geo.drawer_width / 2 - 0.004
    drawers = []
    for k in range(geo.num_drawers):
        y = geo.drawer_y(k)
        fr = geo.front_x
        hx = -t - geo.handle_offset  # bar x relative to the drawer body (its origin is on the front plane)
        post_len = geo.handle_offset + 0.002
        zt = geo.handle_z + geo.handle_half_length - 0.006
        zb = geo.handle_z - geo.handle_half_length + 0.006
        parts = [
            # Front plate: covers the bay plus half of each neighbouring wall, so closed fronts tile the face.
            _box("front", (-t / 2, 0, h / 2), (t / 2, geo.drawer_width / 2 + t / 2 - 0.002, h / 2 - 0.002),
                 front_rgba),
            _box("floor", (inner_len / 2, 0, t + 0.004), (inner_len / 2, bw, 0.004), front_rgba),
            _box("side_l", (inner_len / 2, -bw + 0.003, t + box_h), (inner_len / 2, 0.003, box_h), front_rgba),
            _box("side_r", (inner_len / 2, bw - 0.003, t + box_h), (inner_len / 2, 0.003, box_h), front_rgba),
            _box("rear", (inner_len - 0.003, 0, t + box_h), (0.003, bw, box_h), front_rgba),
            _box("post_top", (hx / 2, 0, zt), (post_len / 2 + 0.001, 0.004, 0.005), handle_rgba),
            _box("post_bot", (hx / 2, 0, zb), (post_len / 2 + 0.001, 0.004, 0.005), handle_rgba),
            _cylinder("bar", (hx, 0, geo.handle_z), (geo.handle_radius, geo.handle_half_length), handle_rgba),
            f'<site name="handle" pos="{hx:.4f} 0 {geo.handle_z:.4f}" size="0.005" rgba="0 0 0 0"/>',
        ]
        # Drawer parts are named per drawer so the robosuite prefix keeps them unique.
        parts = [p.replace('name="', f'name="d{k}_', 1).replace(CARCASS_BITS, DRAWER_BITS) for p in parts]
        drawers.append(
            f"""
        <body name="drawer{k}" pos="{fr:.4f} {y:.4f} 0">
          <inertial pos="{inner_len / 2:.4f} 0 {t + box_h:.4f}" mass="0.6" diaginertia="0.004 0.004 0.004"/>
          <joint name="drawer{k}_slide" type="slide" axis="-1 0 0" range="0 {geo.travel:.4f}" limited="true"
                 damping="{geo.joint_damping}" frictionloss="{geo.joint_frictionloss}" armature="0.05"/>
          {"".join(parts)}
        </body>"""
        )
    return f"""<mujoco model="{name}">
  <worldbody>
    <body>
      <body name="object">
        {"".join(carcass)}
        {"".join(drawers)}
      </body>
      <site name="bottom_site" pos="0 0 0" rgba="0 0 0 0" size="0.005"/>
      <site name="top_site" pos="0 0 {h:.4f}" rgba="0 0 0 0" size="0.005"/>
      <site name="horizontal_radius_site" pos="{d / 2:.4f} {wd / 2:.4f} 0" rgba="0 0 0 0" size="0.005"/>
    </body>
  </worldbody>
</mujoco>"""


def drawer_cabinet(name: str = "cabinet", geo: CabinetGeometry = CABINET):
    """A robosuite ``MujocoXMLObject`` of the cabinet (no free joint; ``obj.joints`` are the drawer slides).

    Needs robosuite (``pip install 'dynamem[sim]'``).
    """
    try:
        from robosuite.models.objects import MujocoXMLObject
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError("the cabinet needs robosuite: pip install 'dynamem[sim]'") from exc

    fd, path = tempfile.mkstemp(suffix=".xml", prefix=f"dynamem_{name}_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(cabinet_xml(name, geo))
        return MujocoXMLObject(path, name=name, joints=None, obj_type="all", duplicate_collision_geoms=True)
    finally:
        os.unlink(path)
