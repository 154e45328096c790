"""ReopenDrawer: the cabinet's drawers really slide, the stages run in order, opening another drawer fails, and the
expert (with memory) succeeds where its memoryless version guesses."""

import zlib

import numpy as np
import pytest
from dynamem.sim_eval.experts import ButtonPressSkill, WaypointExpert
from dynamem.sim_eval.tasks import make_task
from dynamem.sim_eval.tasks.cabinet import CABINET, cabinet_xml
from dynamem.sim_eval.tasks.reopen_drawer import (
    CLOSED_BELOW,
    NUM_DRAWERS,
    OTHER_OPEN_FAIL,
    DrawerMove,
    ReopenDrawerExpert,
)


@pytest.fixture(scope="module")
def env():
    e = make_task("ReopenDrawer", cameras=())
    yield e
    e.close()


def run(env, expert, seed, max_steps=None):
    obs, info = env.reset(seed=seed)
    expert.reset()
    for _ in range(max_steps or env.horizon):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return obs, info


class Scripted(ReopenDrawerExpert):
    """Runs a fixed list of skills (no judgement), to drive stages and fail conditions on purpose."""

    def __init__(self, plan):
        super().__init__()
        self.plan = list(plan)

    def reset(self):
        self.todo = [make() for make in self.plan]

    def act(self, obs):
        if not self.todo:
            return self.move(obs, self.eef(obs)[0], -1.0).astype(np.float32)
        skill = self.todo[0]
        if isinstance(skill, ButtonPressSkill):
            a = skill.step(self, obs, obs["privileged/button_pos"], float(obs["privileged/button_q"][0]))
        else:
            a = skill.step(self, obs)
        if skill.done:
            self.todo.pop(0)
        return a.astype(np.float32)


def test_layout_one_drawer_open_and_seeded(env):
    """Every seed opens exactly one drawer, the task's target; over a few seeds each drawer is drawn."""
    targets = set()
    for seed in range(60):                  # P(some drawer never drawn in 60 seeds) = 3 (2/3)^60 ~ 1e-10
        obs, info = env.reset(seed=seed)
        q = obs["privileged/drawer_q"]
        k = env.task.target
        assert k == int(np.argmax(q))       # the target is the drawer the simulator shows open
        targets.add(k)
        assert q[k] > 0.09 and np.all(np.delete(q, k) == 0.0)
        assert info["stage_names"][0] == f"close drawer {k}" and info["num_stages"] == 3
        assert "drawer" in obs["prompt"] and str(k) not in obs["prompt"]
        if targets == {0, 1, 2} and seed >= 5:
            break
    assert targets == {0, 1, 2}, targets


def test_closed_drawers_look_identical(env):
    """After the close, nothing in the state a camera sees marks the drawer that was open."""
    env.reset(seed=0)
    k = env.task.target
    obs, info = run(env, Scripted([lambda: DrawerMove(k, 0.0)]), seed=0, max_steps=80)
    q = obs["privileged/drawer_q"]
    assert np.all(np.abs(q) < 0.003), q
    h = obs["privileged/handle_pos"]
    np.testing.assert_allclose(h[:, 0], h[0, 0], atol=0.003)  # all bars in one plane again
    assert info["stage"] == 1


def test_drawer_slides_and_opening_another_drawer_fails(env):
    """Pull a closed drawer with the real arm: the slide joint moves and the fail predicate fires."""
    env.reset(seed=0)
    k = env.task.target
    other = (k + 1) % 3
    obs, info = run(env, Scripted([lambda: DrawerMove(other, 0.12)]), seed=0)
    assert obs["privileged/drawer_q"][other] > OTHER_OPEN_FAIL
    assert info["failed"] and info["stage"] == 0


def test_press_before_close_does_not_count(env):
    """Press first, then close: the press stage is an event after the close, so stage 2 is still pending."""
    env.reset(seed=1)
    k = env.task.target
    obs, info = run(env, Scripted([ButtonPressSkill, lambda: DrawerMove(k, 0.0)]), seed=1, max_steps=200)
    assert env.task.counter.count == 1  # the spring button counted the real press
    assert obs["privileged/drawer_q"][k] < CLOSED_BELOW
    assert info["stage"] == 1 and not info["failed"]


@pytest.mark.parametrize("seed", [0, 7])
def test_expert_succeeds(env, seed):
    _, info = run(env, env.make_expert(), seed)
    assert info["success"], info


def memoryless_guess(first_obs) -> int:
    """The drawer the memoryless expert will re-open, from its documented rule: one uniform draw of a generator
    seeded from the first observation."""
    rng = np.random.default_rng(zlib.crc32(np.asarray(first_obs["privileged/button_pos"]).tobytes()))
    return int(rng.integers(NUM_DRAWERS))


def test_memoryless_expert_guesses(env):
    """The memoryless expert closes and presses like the expert, then picks a drawer without memory: it succeeds
    exactly when its guess is the drawer the layout opened, and otherwise opens another drawer (fail). Seeds run
    until both outcomes have been seen."""
    seen = set()
    for seed in range(12):                  # P(12 seeds all one outcome) = (1/3)^12 + (2/3)^12 ~ 0.008
        first, _ = env.reset(seed=seed)
        guess, target = memoryless_guess(first), env.task.target
        obs, info = run(env, env.make_expert(memoryless=True), seed)
        assert info["stage"] >= 2, info     # close + press never need memory
        right = guess == target
        assert (info["success"], info["failed"]) == (right, not right), (seed, guess, target, info)
        assert int(np.argmax(obs["privileged/drawer_q"])) == guess          # it pulled the drawer it drew
        seen.add(right)
        if seen == {True, False}:
            break
    assert seen == {True, False}, seen


def test_cabinet_xml_geometry():
    xml = cabinet_xml("c")
    assert xml.count('type="slide"') == CABINET.num_drawers
    assert CABINET.width > CABINET.num_drawers * CABINET.drawer_width
    # Drawer geoms never collide with the carcass (separate contype bits), only with everything else.
    assert 'contype="2" conaffinity="1"' in xml and 'contype="4" conaffinity="1"' in xml


class _NoMove(WaypointExpert):
    def reset(self):
        pass

    def act(self, obs):
        return np.zeros(7, dtype=np.float32)


def test_drawers_stay_put_when_left_alone(env):
    obs, _ = env.reset(seed=2)
    q0 = obs["privileged/drawer_q"].copy()
    obs, _ = run(env, _NoMove(), seed=2, max_steps=40)
    np.testing.assert_allclose(obs["privileged/drawer_q"], q0, atol=1e-3)
