"""BinFill: cubes that land in the bin are counted and taken out of view, the stages run in order, each fail
condition fires (early press, wrong colour, one cube too many), and the expert succeeds by remembering."""

import zlib

import numpy as np
import pytest
from dynamem.sim_eval.experts import ButtonPressSkill, WaypointExpert
from dynamem.sim_eval.tasks import make_task
from dynamem.sim_eval.tasks.base import TABLE_TOP, layout_rng
from dynamem.sim_eval.tasks.bin_fill import CUBE_HALF, MAX_RED, MAX_SPARES, BinFillTask, parse_count


@pytest.fixture(scope="module")
def env():
    e = make_task("BinFill", cameras=(), n_cubes=2)
    yield e
    e.close()


class _Idle(WaypointExpert):
    def reset(self):
        pass

    def act(self, obs):
        return np.zeros(7, dtype=np.float32)


def step_idle(env, n):
    info = None
    for _ in range(n):
        obs, _, terminated, _, info = env.step(np.zeros(7, dtype=np.float32))
        if terminated:
            break
    return obs, info


def drop_into_bin(env, j):
    """Put cube ``j`` 5 cm above the bin (as if let go there) and let it fall."""
    task = env.task
    bx, by = task.layout["bin_xy"]
    task.set_free_body(task.cubes[j], [bx, by, TABLE_TOP + 0.12])
    task.sim.forward()


def visible(obs):
    valid = obs["privileged/cube_valid"] > 0.5
    return int(valid.sum()), int((valid & (obs["privileged/cube_red"] > 0.5)).sum())


def run(env, expert, seed):
    obs, info = env.reset(seed=seed)
    expert.reset()
    for _ in range(env.horizon):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return obs, info


def test_layout_counts_and_prompt(env):
    seen_n = set()
    e = make_task("BinFill", cameras=())
    try:
        for seed in range(5):
            obs, info = e.reset(seed=seed)
            n = parse_count(obs["prompt"])
            seen_n.add(n)
            lay = e.task.layout
            total, red = visible(obs)
            assert n == lay["n"] and red == lay["n_red"] and n + 1 <= red <= n + MAX_SPARES
            assert total == lay["n_red"] + lay["n_other"]
            assert info["num_stages"] == 2 * n + 1
            # packed rows: every valid row before every padding row
            v = obs["privileged/cube_valid"]
            assert np.all(v[:total] == 1) and np.all(v[total:] == 0)
    finally:
        e.close()
    assert len(seen_n) >= 2


def test_binned_cube_is_counted_and_hidden(env):
    obs, info = env.reset(seed=0)
    total0, red0 = visible(obs)
    drop_into_bin(env, 0)  # red cube 0
    obs, info = step_idle(env, 15)
    task = env.task
    assert task.binned_red == 1
    total, red = visible(obs)
    assert (total, red) == (total0 - 1, red0 - 1)
    # parked: far off the table and invisible
    assert np.linalg.norm(task.body_pos(task.cube_bid[0])[:2]) > 1.5
    assert np.all(task.sim.model.geom_rgba[task.cube_geoms[0], 3] == 0)
    # it fell from above the lift height: "lifted" completed first, then "in the bin" at a later step
    assert info["stage"] == 2 and info["stage_steps"][0] < info["stage_steps"][1]
    assert not info["failed"]
    # the next reset brings the cube back, visible
    obs, _ = env.reset(seed=0)
    assert visible(obs) == (total0, red0)
    assert np.all(task.sim.model.geom_rgba[task.cube_geoms[0], 3] == 1)


def test_wrong_colour_in_bin_fails(env):
    env.reset(seed=1)
    drop_into_bin(env, env.task.max_red)  # the green cube
    _, info = step_idle(env, 15)
    assert env.task.binned_other == 1 and info["failed"]


def test_extra_red_cube_fails(env):
    env.reset(seed=2)  # n_cubes=2, at least 3 red cubes on the table
    for j in range(3):
        drop_into_bin(env, j)
        _, info = step_idle(env, 12)
    assert env.task.binned_red == 3 and info["failed"]


class _PressNow(WaypointExpert):
    def reset(self):
        self.skill = ButtonPressSkill()

    def act(self, obs):
        return self.skill.step(self, obs, obs["privileged/button_pos"], float(obs["privileged/button_q"][0])).astype(
            np.float32)


def test_early_press_fails_with_the_real_button(env):
    _, info = run(env, _PressNow(), seed=3)
    assert env.task.counter.count == 1 and env.task.early_press
    assert info["failed"] and info["stage"] == 0


def test_cubes_rest_on_the_table(env):
    obs, _ = env.reset(seed=4)
    obs, _ = step_idle(env, 20)
    total, _ = visible(obs)
    z = obs["privileged/cube_pos"][:total, 2]
    np.testing.assert_allclose(z, TABLE_TOP + CUBE_HALF, atol=0.003)


@pytest.mark.parametrize("seed", [0, 5])
def test_expert_succeeds(env, seed):
    _, info = run(env, env.make_expert(), seed)
    assert info["success"], info
    assert env.task.binned_red == 2


def memoryless_cubes_before_press(first_obs, n: int) -> int:
    """How many red cubes the memoryless expert bins before it presses, from its documented rule: it always bins
    a first cube, then after each binned cube presses with probability 1/N (a generator seeded from the first
    observation). Binning cube N + 1 fails the episode at once, so the count stops there."""
    rng = np.random.default_rng(zlib.crc32(np.asarray(first_obs["privileged/button_pos"]).tobytes()))
    k = 1
    while k <= n and not rng.random() < 1.0 / n:
        k += 1
    return k


def test_memoryless_expert_cannot_count(env):
    """Without the count it presses after each cube with probability 1/N (N = 2 here): it presses after too few
    cubes (early press) or bins one too many (both fail conditions), or by luck after exactly N, with the same
    pick-and-drop motions that make the expert succeed. The outcome follows from its draws on each seed; seeds run
    until both fail conditions have been seen."""
    seen = set()
    for seed in range(12):
        first, _ = env.reset(seed=seed)
        n = parse_count(first["prompt"])
        k = memoryless_cubes_before_press(first, n)
        _, info = run(env, env.make_expert(memoryless=True), seed)
        got = (info["failed"], env.task.early_press, env.task.binned_red)
        assert got == (k != n, k < n, k), (seed, k, info)
        assert info["success"] == (k == n)
        seen.add("early" if k < n else "extra" if k > n else "exact")
        if {"early", "extra"} <= seen:
            break
    assert {"early", "extra"} <= seen, seen


def test_n_cubes_option_validated():
    with pytest.raises(ValueError, match="n_cubes"):
        make_task("BinFill", cameras=(), n_cubes=9)
    with pytest.raises(ValueError, match="no cube count"):
        parse_count("put some cubes in")


def test_spares_script_draws_the_environments_layout(tmp_path, capsys):
    """scripts/memvla_binfill_spares.py splits BinFill outcomes by spare count from the seed alone: its draw must
    be the environment's (N asked, N + spares red cubes on the table) for every seed it is given."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "memvla_binfill_spares.py"
    spec = importlib.util.spec_from_file_location("memvla_binfill_spares", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    e = make_task("BinFill", cameras=())
    try:
        seen = set()
        for seed in range(12):
            e.reset(seed=seed)
            lay = e.task.layout
            assert script.layout(seed) == (lay["n"], lay["n_red"] - lay["n"])
            seen.add(lay["n_red"] - lay["n"])
        assert seen == set(range(1, MAX_SPARES + 1))  # every spare count occurs in these seeds
    finally:
        e.close()
    one = next(s for s in range(12) if script.layout(s)[1] == 1)
    two = next(s for s in range(12) if script.layout(s)[1] == 2)
    (tmp_path / "results").mkdir()
    recs = [{"task": "BinFill", "arm": "control", "seed": one, "success": True, "failed": False},
            {"task": "BinFill", "arm": "control", "seed": two, "success": False, "failed": True,
             "stages_completed": 2 * script.layout(two)[0]},
            {"task": "PickPlace", "arm": "control", "seed": 0, "success": True}]
    (tmp_path / "results" / "shard-0-of-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert script.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "control: 1/2 | 1 spare: 1/1 | 2 spares: 0/1 (extra 1) | 3 spares: 0/0" in out
    assert "memoryless bound: 20 %" in out
    # a run made with the layout before 2026-12-23 (spares=2) is read with --spares 2: the script's draw follows
    old = [s for s in range(12) if script.layout(s, 2) != script.layout(s)]
    assert old  # the two draws differ on some seed, so the option is not a no-op
    lay2 = BinFillTask.draw_layout(layout_rng(old[0]), spares=2)
    assert script.layout(old[0], 2) == (lay2["n"], lay2["n_red"] - lay2["n"])
    assert script.main(["--spares", "2", str(tmp_path)]) == 0
    assert "memoryless bound: 50 %" in capsys.readouterr().out
    assert script.main(["--spares", "9", str(tmp_path)]) == 2           # outside the task's 1..5
    assert "invalid choice: 9" in capsys.readouterr().err


def test_spares_option_is_checked():
    with pytest.raises(ValueError, match="spares must be an int in 1..5"):
        make_task("BinFill", cameras=(), spares=0)
    rng_layouts = [BinFillTask.draw_layout(np.random.default_rng(s), spares=2) for s in range(40)]
    assert {lay["n_red"] - lay["n"] for lay in rng_layouts} == {1, 2}


def test_spares_two_keeps_the_scene_arrays_of_the_earlier_layout():
    """spares=2 builds N + 2 <= 6 red cubes and 8-row scene arrays, the shapes models trained before 2026-12-23
    read; the default (five spare counts) has 11 rows."""
    for spares, rows in ((2, 8), (MAX_SPARES, MAX_RED + 2)):
        e = make_task("BinFill", cameras=(), spares=spares)
        try:
            obs, _ = e.reset(seed=3)
            assert obs["privileged/cube_pos"].shape == (rows, 3) and obs["privileged/cube_red"].shape == (rows,)
            lay = e.task.layout
            assert lay["n_red"] == BinFillTask.draw_layout(layout_rng(3), spares=spares)["n_red"]
            assert int(obs["privileged/cube_red"].sum()) == lay["n_red"] <= 4 + spares
        finally:
            e.close()
