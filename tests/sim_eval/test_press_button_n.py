"""PressButtonN: the expert, the count stages, and both fail conditions with the real arm and buttons."""

import numpy as np
import pytest
from dynamem.sim_eval.collect import run_expert_episode
from dynamem.sim_eval.experts import ButtonPressSkill, WaypointExpert
from dynamem.sim_eval.tasks import make_task
from dynamem.sim_eval.tasks.press_button_n import parse_count


@pytest.fixture(scope="module")
def env():
    e = make_task("PressButtonN", cameras=())
    yield e
    e.close()


@pytest.mark.parametrize("seed", [0, 3])
def test_expert_succeeds(env, seed):
    ep = run_expert_episode(env, env.make_expert(), seed=seed)
    assert ep.score.success, ep.score
    assert len(ep.stage_names) == parse_count(ep.instruction) + 1


def test_prompt_parsing():
    assert parse_count("press the red button three times, then press the green button") == 3
    with pytest.raises(ValueError, match="no press count"):
        parse_count("press it")


class _Presser(WaypointExpert):
    """Presses the given buttons in order (no judgement), to drive the fail conditions."""

    def __init__(self, order):
        super().__init__()
        self.order = list(order)

    def reset(self):
        self.skill = ButtonPressSkill()

    def act(self, obs):
        key = self.order[0] if self.order else None
        if key is None:
            return self.move(obs, obs["privileged/confirm_pos"] + [0, 0, 0.12], 1.0).astype(np.float32)
        a = self.skill.step(self, obs, obs[f"privileged/{key}_pos"], float(obs[f"privileged/{key}_q"][0]))
        if self.skill.done:
            self.order.pop(0)
            self.skill = ButtonPressSkill()
        return a.astype(np.float32)


def test_extra_press_fails():
    e = make_task("PressButtonN", cameras=(), n_presses=1)
    try:
        ep = run_expert_episode(e, _Presser(["button", "button"]), seed=1)
        assert ep.score.failed and ep.score.completed == 1
    finally:
        e.close()


def test_early_confirm_fails():
    e = make_task("PressButtonN", cameras=(), n_presses=2)
    try:
        ep = run_expert_episode(e, _Presser(["button", "confirm"]), seed=2)
        assert ep.score.failed and ep.score.completed == 1
    finally:
        e.close()


def test_n_presses_option_validated():
    with pytest.raises(ValueError, match="n_presses"):
        make_task("PressButtonN", cameras=(), n_presses=7)
