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


PANDA_Q7_LIMIT = 2.8973  # rad, the Panda's joint 7 range is +-2.8973


def test_expert_keeps_the_wrist_off_joint_7s_limit_on_a_negative_yaw():
    """Seed 33: the block sits at -38 deg. Folded into [-45, 45] deg and grasped from the home wrist (93 deg), that
    yaw is past joint 7's upper limit: the expert without ``HOME_YAW`` pinned joint 7 at the limit and waited out
    its hover. A quarter turn away the same grasp leaves a wide margin and the episode ends well inside 130 steps."""
    env = make_task("PickPlace", cameras=(), privileged=True)
    try:
        expert = env.make_expert()
        obs, _ = env.reset(seed=33)
        expert.reset()
        q7 = [float(obs["observation/joint_pos"][6])]
        for t in range(env.horizon):
            obs, _, terminated, truncated, _ = env.step(expert.act(obs))
            q7.append(float(obs["observation/joint_pos"][6]))
            if terminated or truncated:
                break
        score = env.score()
    finally:
        env.close()
    assert score.success, score
    assert t + 1 < 130, t + 1
    assert max(abs(q) for q in q7) < PANDA_Q7_LIMIT - 0.3, max(q7)
