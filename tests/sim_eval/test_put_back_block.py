"""PutBackBlock: the expert, and the memoryless expert failing by putting the block on another mat."""

import numpy as np
import pytest
from dynamem.sim_eval.collect import run_expert_episode
from dynamem.sim_eval.tasks import make_task


@pytest.fixture(scope="module")
def env():
    e = make_task("PutBackBlock", cameras=())
    yield e
    e.close()


def test_expert_succeeds(env):
    ep = run_expert_episode(env, env.make_expert(), seed=0)
    assert ep.score.success, ep.score
    assert len(ep.score.completion_steps) == 4


def test_memoryless_expert_fails_on_a_wrong_mat(env):
    # find a seed where the forgetful guess differs from the true mat (3 in 4 seeds do)
    for seed in range(6):
        ex = env.make_expert(memoryless=True)
        ep = run_expert_episode(env, ex, seed=seed)
        true_mat = env.task.layout["mat_index"]
        if ex.home != true_mat:
            assert ep.score.failed and ep.score.completed == 3, ep.score
            return
        assert ep.score.success
    pytest.fail("memoryless expert guessed the right mat 6 times in a row")


def test_mat_index_is_not_in_the_observation(env):
    obs, _ = env.reset(seed=4)
    mats = obs["privileged/mat_pos"]
    assert mats.shape == (4, 3)
    assert not any("index" in k or "home" in k for k in obs)
    assert np.ptp(mats[:, 2]) == 0  # the mats are identical
