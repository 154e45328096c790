"""Spring button: the press rule (hysteresis) and the real MuJoCo spring."""

import numpy as np
from dynamem.sim_eval.tasks import make_task
from dynamem.sim_eval.tasks.objects import PRESS_BELOW, REARM_ABOVE, PressCounter


def test_press_counter_rule():
    c = PressCounter()
    seq = [0.0, -0.003, -0.0049, -0.0051, -0.008, -0.004, -0.002, -0.006, -0.0009, -0.006, 0.0]
    counted = [c.update(q) for q in seq]
    # first press at -5.1 mm; bouncing between -2 and -6 mm does not re-count until it re-arms above -1 mm
    assert counted == [False, False, False, True, False, False, False, False, False, True, False]
    assert c.count == 2
    c.reset()
    assert c.count == 0 and c.armed
    assert PRESS_BELOW == -0.005 and REARM_ABOVE == -0.001


def test_spring_returns_the_cap_and_rests_armed():
    env = make_task("PressButtonN", cameras=(), n_presses=2)
    try:
        env.reset(seed=0)
        task = env.task
        q0 = float(task.sim.data.qpos[task.button_qadr])
        assert REARM_ABOVE < q0 <= 0.0  # gravity sag stays inside the re-arm band
        # push the cap down by hand (as a finger would) and let go: the spring brings it back
        task.sim.data.qpos[task.button_qadr] = -0.010
        task.sim.forward()
        obs, *_ = env.step(np.zeros(7, np.float32))
        assert task.counter.count == 1  # counted during the substeps of that control step
        for _ in range(10):
            obs, *_ = env.step(np.zeros(7, np.float32))
        assert float(task.sim.data.qpos[task.button_qadr]) > REARM_ABOVE
        assert task.counter.armed and task.counter.count == 1
        assert obs["privileged/button_q"][0] > REARM_ABOVE
    finally:
        env.close()
