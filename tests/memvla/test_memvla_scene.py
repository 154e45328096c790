"""The scene vector: the per-step and per-episode builders agree bit for bit, absent keys are flagged, wrong sizes
are refused; a served memvla model with a scene input asks rollout clients for the privileged/* keys."""

from __future__ import annotations

import numpy as np
import pytest


def test_scene_matrix_rows_equal_scene_vector():
    from dynamem.memvla.scene import scene_dim, scene_layout, scene_matrix, scene_vector

    g = np.random.default_rng(0)
    arrays = {"privileged/block_pos": g.standard_normal((5, 3)), "privileged/mat_pos": g.standard_normal((5, 4, 3))}
    layout = scene_layout({"privileged/block_pos": (3,), "privileged/mat_pos": (4, 3), "privileged/drawer_q": (3,)})
    assert layout == (("privileged/block_pos", 3), ("privileged/drawer_q", 3), ("privileged/mat_pos", 12))
    states = g.standard_normal((5, 8)).astype(np.float32)
    m = scene_matrix(arrays, layout, 5, states)
    assert m.shape == (5, scene_dim(layout)) == (5, 7 + 4 + 25) and m.dtype == np.float32
    for t in range(5):
        v = scene_vector({**{k: a[t] for k, a in arrays.items()}, "observation/state": states[t]}, layout)
        assert np.array_equal(v, m[t])
    # block_pos, then block_pos - eef, then its flag; drawer_q absent (not a position): zeros + flag 0
    assert np.allclose(m[0, 3:6], arrays["privileged/block_pos"][0] - states[0, :3]) and m[0, 6] == 1.0
    assert not m[0, 7:11].any()
    with pytest.raises(ValueError, match="trained with 3"):
        scene_vector({"privileged/block_pos": np.zeros(4)}, layout)
    with pytest.raises(ValueError, match="start with"):
        scene_layout({"observation/state": (8,)})


def test_prepare_batch_builds_or_refuses_the_scene():
    from dynamem.memvla.model import MemVLAConfig, prepare_batch

    cfg = MemVLAConfig(prompts=("p",), scene_keys=(("privileged/block_pos", 3),), prev_action=False)
    base = {"observation/image": np.zeros((16, 16, 3), np.uint8), "observation/state": np.zeros(8, np.float32),
            "prompt": "p"}
    b = prepare_batch([{**base, "privileged/block_pos": np.ones(3, np.float32)}], cfg, use_memory=False)
    assert b.scene.tolist() == [[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]]
    with pytest.raises(ValueError, match="privileged"):
        prepare_batch([base], cfg, use_memory=False)
