"""R5* detector: events where the synthetic episode puts them, equal to an independent vectorised re-scan on
arbitrary streams, causal, O(1) state."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from dynamem.memory.anchors import (
    CHANNELS,
    AnchorConfig,
    AnchorDetector,
    anchors_for_episode,
    rescan_anchors_numpy,
)
from dynamem.memory.synthetic import designed_events, synthetic_episode
from hypothesis import given, settings
from hypothesis import strategies as st


def test_events_land_on_the_designed_frames():
    ep, _ = synthetic_episode(size=16)
    anchors, events = anchors_for_episode(ep.states, ep.gripper)
    want = designed_events()
    got = {name: sorted(e for e, ch in events if CHANNELS[ch] == name) for name in CHANNELS}
    assert got["gripper"] == want["gripper"]
    assert got["motion"] == want["motion"]
    # one wrist onset although the axis-angle flips sign at pi every step (a naive difference would fire)
    assert got["wrist"] == want["wrist"]
    aa = ep.states[:, 3:6]
    assert np.abs(np.diff(aa, axis=0)).max() > 6.0
    # every write lands on the stride-4 grid at the first grid frame covering event + 5
    c = AnchorConfig()
    assert set(np.flatnonzero(anchors)) == {c.write_step(e) for e, _ in events}
    assert all(w % 4 == 0 for w in np.flatnonzero(anchors))


def test_debounce_ignores_short_blips():
    det = AnchorDetector()
    fired = []
    for t in range(60):
        g = 1.0 if 10 <= t < 14 else -1.0        # a 4-frame blip: shorter than the 5-frame debounce
        fired.append(det.step(0, 0, 0, 0, 0, 0, g))
    assert not any(fired) and det.events == []
    det = AnchorDetector()
    fired = [det.step(0, 0, 0, 0, 0, 0, 1.0 if t >= 10 else -1.0) for t in range(40)]
    assert det.events == [(10, 0)]
    assert np.flatnonzero(fired).tolist() == [16]   # ceil4(10 + 5)


def _stream(draw_segments, T):
    """Piecewise trajectories: per segment a velocity, a wrist rate and a gripper command."""
    pos, ang = np.zeros(3), 0.0
    states, grip = [], []
    segs = list(draw_segments)
    t = 0
    for n, v, w, g, noise in segs:
        for _ in range(n):
            th = math.pi - 0.05                   # near the axis-angle wrap, axis turning in the xy-plane
            aa = np.array([th * math.cos(ang), th * math.sin(ang), 0.0])
            states.append(np.concatenate([pos, aa, [0.04, -0.04]]))
            grip.append(g)
            pos = pos + np.asarray(v) + noise * np.array([1, -1, 1])
            ang += w
            t += 1
            if t >= T:
                break
    return np.asarray(states, np.float32), np.asarray(grip, np.float32)


segment = st.tuples(st.integers(1, 25),
                    st.tuples(*[st.sampled_from([0.0, 0.0005, 0.003, -0.006])] * 3),
                    st.sampled_from([0.0, 0.0, 0.005, 0.05]),
                    st.sampled_from([-1.0, 1.0, 0.0]),
                    st.sampled_from([0.0, 0.0, 0.0015]))


@settings(max_examples=60, deadline=None)
@given(st.lists(segment, min_size=1, max_size=12), st.integers(1, 6), st.integers(0, 4), st.sampled_from([1, 4]))
def test_incremental_equals_vectorised_rescan(segs, debounce, extra_offset, grid):
    states, grip = _stream(segs, 400)
    c = AnchorConfig(debounce=debounce, offset=debounce - 1 + extra_offset, grid=grid)
    anchors, _ = anchors_for_episode(states, grip, c)
    assert np.flatnonzero(anchors).tolist() == rescan_anchors_numpy(states, grip, c).tolist()


@settings(max_examples=25, deadline=None)
@given(st.lists(segment, min_size=2, max_size=10), st.data())
def test_causal_prefixes_give_the_same_anchors(segs, data):
    states, grip = _stream(segs, 300)
    T = len(states)
    cut = data.draw(st.integers(1, T))
    full, _ = anchors_for_episode(states, grip)
    pre, _ = anchors_for_episode(states[:cut], grip[:cut])
    assert (full[:cut] == pre).all()


def test_state_is_constant_size():
    det = AnchorDetector()
    rng = np.random.default_rng(0)
    for t in range(2000):
        det.step(*rng.normal(0, 0.001, 6).tolist(), 1.0)
    assert len(det.pending_writes) <= 3
    assert not hasattr(det, "__dict__")     # __slots__: no history kept on the side


def test_per_step_cost_is_microseconds():
    # the bench reports the figure; this only guards against an accidental O(t) or numpy-per-step regression
    det = AnchorDetector()
    rows = np.random.default_rng(0).normal(0, 0.003, (5000, 6)).tolist()
    t0 = time.perf_counter()
    for r in rows:
        det.step(r[0], r[1], r[2], r[3], r[4], r[5], 1.0)
    assert (time.perf_counter() - t0) / len(rows) < 20e-6


@pytest.mark.parametrize("kw", [{"debounce": 0}, {"debounce": 5, "offset": 2}, {"grid": 0},
                                {"motion_threshold": 0}])
def test_bad_config_says_what_is_wrong(kw):
    with pytest.raises(ValueError, match="anchors"):
        AnchorConfig(**kw)
