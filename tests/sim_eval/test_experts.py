"""The expert contract: acts from the observation dict alone (as on the policy server), no robosuite."""

import subprocess
import sys

import numpy as np
import pytest
from dynamem.protocol.codec import packb, unpackb
from dynamem.sim_eval.experts import axis_angle_to_matrix, matrix_to_axis_angle, rotation_error
from dynamem.sim_eval.tasks import make_task, task_names

ALL_TASKS = task_names()


def test_light_modules_do_not_import_robosuite():
    code = ("import sys, dynamem.sim_eval.experts, dynamem.sim_eval.scoring, dynamem.sim_eval.demos, "
            "dynamem.sim_eval.cli, dynamem.sim_eval.collect, dynamem.sim_eval.show, dynamem.client; "
            "sys.exit(int('robosuite' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


@pytest.mark.parametrize("name", ALL_TASKS)
def test_expert_acts_the_same_on_wire_decoded_observations(name):
    """Two experts, one fed the live obs and one fed obs after a msgpack round trip, restricted to the keys
    a server would receive: same actions for 40 steps."""
    env = make_task(name, cameras=())
    try:
        obs, _ = env.reset(seed=5)
        live, remote = env.make_expert(), env.make_expert()
        live.reset()
        remote.reset()
        for _ in range(40):
            allowed = {k: v for k, v in obs.items() if k.startswith(("observation/", "privileged/")) or k == "prompt"}
            a_live = live.act(obs)
            a_remote = remote.act(unpackb(packb(allowed)))
            assert a_live.dtype == np.float32 and a_live.shape == (7,)
            assert np.all(np.abs(a_live) <= 1.0)
            assert np.array_equal(a_live, a_remote)
            obs, _, term, trunc, _ = env.step(a_live)
            if term or trunc:
                break
    finally:
        env.close()


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(200):
        aa = rng.normal(size=3)
        aa *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(aa)
        r = axis_angle_to_matrix(aa)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert np.allclose(axis_angle_to_matrix(matrix_to_axis_angle(r)), r, atol=1e-6)
        r2 = axis_angle_to_matrix(rng.normal(size=3))
        assert np.allclose(axis_angle_to_matrix(rotation_error(r, r2)) @ r, r2, atol=1e-6)
    flip = axis_angle_to_matrix(np.array([np.pi, 0, 0]))  # the gripper-down orientation sits at pi
    assert np.allclose(axis_angle_to_matrix(matrix_to_axis_angle(flip)), flip, atol=1e-6)
