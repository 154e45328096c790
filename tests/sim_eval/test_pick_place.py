"""PickPlace (control): the expert and its memoryless version both succeed."""

import pytest
from dynamem.sim_eval.collect import run_expert_episode
from dynamem.sim_eval.tasks import make_task


@pytest.fixture(scope="module")
def env():
    e = make_task("PickPlace", cameras=())
    yield e
    e.close()


@pytest.mark.parametrize("memoryless", [False, True])
@pytest.mark.parametrize("seed", [0, 5])
def test_expert_succeeds(env, seed, memoryless):
    ep = run_expert_episode(env, env.make_expert(memoryless=memoryless), seed=seed)
    assert ep.score.success, ep.score
    assert ep.score.completion_steps[0] < ep.score.completion_steps[1]
