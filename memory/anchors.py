"""R5* anchor detection (DynaMem thesis, §4.3; docs/memory.md): when DynaMem writes to memory.

An anchor fires at the union of three causal, proprioception-only events, each debounced over ``debounce``
frames:

(i)   **gripper-command flip** — the commanded gripper (last dim of the previously executed action,
      ``observation/prev_action[-1]``; -1 open, +1 close) crosses ``gripper_threshold``;
(ii)  **end-effector motion stop/start** — the eef translation per control step, ``|p_t - p_{t-1}|``, crosses
      ``motion_threshold`` (both directions are events: a drawer-closing keyframe sits at a motion *start*);
(iii) **wrist-rotation onset** — the eef rotation angle per step (from the axis-angle part of
      ``observation/state``, through quaternions so that the axis-angle wrap at pi makes no spurious jump)
      crosses ``rotation_threshold`` upwards (onsets only).

Debounce: each channel keeps an *accepted* binary state (initially open / stopped / not rotating). A change is
accepted once the raw signal has disagreed with it for ``debounce`` consecutive frames; the **event frame** is the
first of those frames, so the event at frame e is known at step e + debounce - 1 (causal).

Stored frame: the memory entry for an event at frame e is the latent containing frame e + ``offset`` (the camera
has settled on the post-event scene). Latents live on the encoder's stride-``grid`` frame grid (sliding-window
contract, :mod:`dynamem.memory.window`), so the write happens at grid frame ``w = grid * ceil((e + offset) /
grid)``, the first grid frame whose latent covers frame e + offset. Events landing on the same write step give one
write. Writes scheduled past the end of an episode never happen.

Cost: the detector is incremental — O(1) work and O(1) state per step, no history re-scan — and does its
per-step work in plain-Python float arithmetic (numpy on 8 scalars costs more in call overhead than the maths).
Feed it floats (``state.tolist()``); see ``bench/memory.py`` for the figure against a vectorised NumPy re-scan
(:func:`rescan_anchors_numpy`, also the reference the tests compare against).

Default thresholds are set for a Panda under OSC_POSE at 20 Hz (docs/sim_eval.md) and calibrated with
``bench/anchors.py`` on the sim_eval scripted experts: their P-controllers cruise at 10-20 mm per step and never
halt between waypoints, but slow below ~8 mm per step when they arrive (grasp, place, press, pull), and button
presses are reversals with a single slow frame. With a 2 mm/step "stop" threshold only 60% of stage boundaries had
a write within +-10 frames (5 tasks x 3 seeds); with 8 mm/step, 95%. So "stopped" here means "slower than
16 cm/s": arrival and departure of a motion segment.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["CHANNELS", "AnchorConfig", "AnchorDetector", "anchors_for_episode", "is_write_step",
           "rescan_anchors_numpy"]

CHANNELS = ("gripper", "motion", "wrist")
"""Event channel names; ``AnchorDetector.events`` holds ``(event_frame, channel_index)``."""


@dataclass(frozen=True)
class AnchorConfig:
    """Thresholds of rule R5*. All per control step (20 Hz default), all causal.

    - ``gripper_threshold``: gripper command above it = closed (commands are -1 open / +1 close; 0 at step 0).
    - ``motion_threshold``: eef translation per step (m) above which the arm counts as moving (8 mm/step =
      16 cm/s at 20 Hz; see the module docstring for the calibration).
    - ``rotation_threshold``: eef rotation per step (rad) above which the wrist counts as rotating (0.02 rad/step
      = 0.4 rad/s; OSC_POSE rotations by a scripted expert run at >= 0.05 rad/step).
    - ``debounce``: frames a raw change must persist before it is accepted (per channel).
    - ``offset``: the stored frame trails the event frame by this many frames (>= debounce - 1, so it is causal).
    - ``grid``: the encoder's temporal stride; writes land on grid frames (see module docstring). 1 = any frame.
    """

    gripper_threshold: float = 0.0
    motion_threshold: float = 0.008
    rotation_threshold: float = 0.02
    debounce: int = 5
    offset: int = 5
    grid: int = 4

    def __post_init__(self):
        if self.debounce < 1:
            raise ValueError(f"anchors.debounce must be >= 1, got {self.debounce}")
        if self.offset < self.debounce - 1:
            raise ValueError(f"anchors.offset ({self.offset}) must be >= debounce - 1 ({self.debounce - 1}): "
                             "the stored frame cannot precede the step at which the event is known")
        if self.grid < 1:
            raise ValueError(f"anchors.grid must be >= 1, got {self.grid}")
        if self.motion_threshold <= 0 or self.rotation_threshold <= 0:
            raise ValueError("anchors.motion_threshold and anchors.rotation_threshold must be > 0")

    def write_step(self, event_frame: int) -> int:
        """The grid frame at which the event at ``event_frame`` is written."""
        g = self.grid
        return -(-(event_frame + self.offset) // g) * g

    def to_dict(self) -> dict:
        return asdict(self)


class AnchorDetector:
    """Incremental R5* detector for one episode. ``step(...)`` once per control step, in order.

    >>> det = AnchorDetector()
    >>> fired = det.step(x, y, z, ax, ay, az, gripper_cmd)   # True on steps that write memory

    ``t`` is the index of the last step fed (-1 before the first). ``events`` lists ``(event_frame, channel)``
    for every accepted event (channel indexes :data:`CHANNELS`); ``last_anchor_step`` is the last step that fired.
    """

    __slots__ = (
        "_deb",
        "_g_acc",
        "_g_n",
        "_g_thr",
        "_grid",
        "_m_acc",
        "_m_n",
        "_m_thr2",
        "_off",
        "_pending",
        "_px",
        "_py",
        "_pz",
        "_qw",
        "_qx",
        "_qy",
        "_qz",
        "_r_acc",
        "_r_n",
        "_r_thr",
        "config",
        "events",
        "last_anchor_step",
        "t",
    )

    def __init__(self, config: AnchorConfig | None = None):
        self.config = config or AnchorConfig()
        c = self.config
        self._g_thr = float(c.gripper_threshold)
        self._m_thr2 = float(c.motion_threshold) ** 2          # compare squared: no sqrt per step
        # rotation angle > phi  <=>  1 - |<q_prev, q>| > 1 - cos(phi / 2): no acos per step
        self._r_thr = 1.0 - math.cos(float(c.rotation_threshold) / 2.0)
        self._deb = int(c.debounce)
        self._off = int(c.offset)
        self._grid = int(c.grid)
        self.t = -1
        self.events: list[tuple[int, int]] = []
        self.last_anchor_step = -1
        self._pending: deque[int] = deque()
        self._px = self._py = self._pz = 0.0
        self._qw, self._qx, self._qy, self._qz = 1.0, 0.0, 0.0, 0.0
        self._g_acc = self._m_acc = self._r_acc = False
        self._g_n = self._m_n = self._r_n = 0

    def step(self, x: float, y: float, z: float, ax: float, ay: float, az: float, grip: float) -> bool:
        """Feed step t+1: eef position (m), eef axis-angle (rad), gripper command. Returns True if an anchor
        fires at this step (the bank gets a write of the latent ending at this frame)."""
        t = self.t + 1
        self.t = t
        # wrist orientation as a unit quaternion
        th2 = ax * ax + ay * ay + az * az
        if th2 > 1e-24:
            th = math.sqrt(th2)
            s = math.sin(0.5 * th) / th
            qw = math.cos(0.5 * th)
            qx = s * ax
            qy = s * ay
            qz = s * az
        else:
            qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
        if t == 0:
            moving = rotating = False
        else:
            dx = x - self._px
            dy = y - self._py
            dz = z - self._pz
            moving = dx * dx + dy * dy + dz * dz > self._m_thr2
            d = qw * self._qw + qx * self._qx + qy * self._qy + qz * self._qz
            rotating = 1.0 - (d if d >= 0.0 else -d) > self._r_thr
        self._px = x
        self._py = y
        self._pz = z
        self._qw = qw
        self._qx = qx
        self._qy = qy
        self._qz = qz
        closed = grip > self._g_thr
        deb = self._deb
        confirmed = False
        # (i) gripper-command flips, both directions
        if closed != self._g_acc:
            n = self._g_n + 1
            if n >= deb:
                self._g_acc = closed
                self._g_n = 0
                self.events.append((t - deb + 1, 0))
                confirmed = True
            else:
                self._g_n = n
        elif self._g_n:
            self._g_n = 0
        # (ii) motion stop/start transitions, both directions
        if moving != self._m_acc:
            n = self._m_n + 1
            if n >= deb:
                self._m_acc = moving
                self._m_n = 0
                self.events.append((t - deb + 1, 1))
                confirmed = True
            else:
                self._m_n = n
        elif self._m_n:
            self._m_n = 0
        # (iii) wrist-rotation onsets (the state machine tracks stops too, only onsets are events)
        if rotating != self._r_acc:
            n = self._r_n + 1
            if n >= deb:
                self._r_acc = rotating
                self._r_n = 0
                if rotating:
                    self.events.append((t - deb + 1, 2))
                    confirmed = True
            else:
                self._r_n = n
        elif self._r_n:
            self._r_n = 0
        pending = self._pending
        if confirmed:
            # every event confirmed now has event frame t - deb + 1, so one write step
            g = self._grid
            w = -(-(t - deb + 1 + self._off) // g) * g
            if not pending or pending[-1] != w:
                pending.append(w)
        if pending and pending[0] == t:
            pending.popleft()
            self.last_anchor_step = t
            return True
        return False

    def step_obs(self, state, prev_action) -> bool:
        """Convenience: ``state`` (8,) eef pos 3 + axis-angle 3 + gripper 2; ``prev_action`` (7,)."""
        s = state.tolist() if isinstance(state, np.ndarray) else list(state)
        return self.step(s[0], s[1], s[2], s[3], s[4], s[5], float(prev_action[-1]))

    @property
    def pending_writes(self) -> tuple[int, ...]:
        return tuple(self._pending)

    def nbytes(self) -> int:
        return 16 * len(self.events) + 8 * len(self._pending) + 256


def is_write_step(t: int, anchor: bool, initial_write: bool) -> bool:
    """THE rule of when a bank is written, online (middleware, per step) and offline (cache, per recorded step):
    at every anchor, and at step 0 (the initial state, its causal window the first frame repeated) when the bank
    asks for it (``bank.initial_write``). An anchor at step 0 and the initial write are one write."""
    return bool(anchor) or (bool(initial_write) and int(t) == 0)


def anchors_for_episode(states: np.ndarray, gripper: np.ndarray,
                        config: AnchorConfig | None = None) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Run the incremental detector over a recorded episode: (T,) bool anchor flags and the accepted events."""
    det = AnchorDetector(config)
    s = np.asarray(states).tolist()
    g = np.asarray(gripper).tolist()
    out = np.zeros(len(s), dtype=bool)
    for t, (row, gc) in enumerate(zip(s, g)):
        out[t] = det.step(row[0], row[1], row[2], row[3], row[4], row[5], gc)
    return out, det.events


# ---------------------------------------------------------------------------------------------------------------
# Reference: a straightforward vectorised NumPy re-scan of the whole history. Same rule, O(t) per step; used by
# the tests as an independent implementation and by bench/memory.py as the baseline.

def _raw_signals_numpy(states: np.ndarray, gripper: np.ndarray, c: AnchorConfig):
    states = np.asarray(states, dtype=np.float64)
    pos, aa = states[:, 0:3], states[:, 3:6]
    th = np.sqrt(np.sum(aa * aa, axis=1))
    small = th * th <= 1e-24
    safe = np.where(small, 1.0, th)
    s = np.where(small, 0.0, np.sin(0.5 * th) / safe)
    q = np.concatenate([np.where(small, 1.0, np.cos(0.5 * th))[:, None], s[:, None] * aa], axis=1)
    dp = np.diff(pos, axis=0)
    moving = np.concatenate([[False], np.sum(dp * dp, axis=1) > float(c.motion_threshold) ** 2])
    dots = np.abs(np.sum(q[1:] * q[:-1], axis=1))
    rotating = np.concatenate([[False], 1.0 - dots > 1.0 - math.cos(float(c.rotation_threshold) / 2.0)])
    closed = np.asarray(gripper, dtype=np.float64) > float(c.gripper_threshold)
    return closed, moving, rotating


def _debounced_events_numpy(raw: np.ndarray, deb: int, onsets_only: bool) -> np.ndarray:
    """Event frames: starts of runs of length >= deb whose value differs from the previous such run (initial
    accepted value False)."""
    if raw.size == 0:
        return np.zeros(0, dtype=np.int64)
    r = raw.astype(np.int8)
    change = np.flatnonzero(np.diff(r)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [r.size]])
    vals = r[starts]
    long = (ends - starts) >= deb
    ls, lv = starts[long], vals[long]
    prev = np.concatenate([[0], lv[:-1]])
    ev = ls[lv != prev]
    if onsets_only:
        ev = ev[r[ev] == 1]
    return ev


def rescan_anchors_numpy(states: np.ndarray, gripper: np.ndarray, config: AnchorConfig | None = None
                         ) -> np.ndarray:
    """Anchor write steps over a whole history, vectorised: sorted unique write steps < len(states)."""
    c = config or AnchorConfig()
    closed, moving, rotating = _raw_signals_numpy(states, gripper, c)
    ev = np.concatenate([_debounced_events_numpy(closed, c.debounce, False),
                         _debounced_events_numpy(moving, c.debounce, False),
                         _debounced_events_numpy(rotating, c.debounce, True)])
    w = -(-(ev + c.offset) // c.grid) * c.grid
    w = np.unique(w)
    return w[w < len(states)]


def rescan_fires_now_numpy(states: np.ndarray, gripper: np.ndarray, config: AnchorConfig) -> bool:
    """The baseline's per-step question: re-scan the history [0..t] and say whether step t writes."""
    t = len(states) - 1
    w = rescan_anchors_numpy(states, gripper, config)
    return bool(w.size and w[-1] == t)
