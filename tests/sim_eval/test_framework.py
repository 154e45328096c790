"""Every registered task through the framework: gym API, spaces, stages, determinism, registry."""

import numpy as np
import pytest
from dynamem.sim_eval.tasks import TaskConfig, get_task_class, make_task, register_task, task_names
from dynamem.sim_eval.tasks.base import MemoryTask

ALL_TASKS = task_names()
IMG = 64  # the pixel_env fixture (conftest.py) renders at this size

REQUIRED = {
    "observation/image": ((IMG, IMG, 3), np.uint8),
    "observation/wrist_image": ((IMG, IMG, 3), np.uint8),
    "observation/state": ((8,), np.float32),
    "observation/joint_pos": ((7,), np.float32),
    "observation/prev_action": ((7,), np.float32),
}


def test_my_three_tasks_are_registered():
    assert {"PickPlace", "PutBackBlock", "PressButtonN"} <= set(task_names())


def test_unknown_task_did_you_mean():
    with pytest.raises(ValueError, match=r"Did you mean 'PutBackBlock'"):
        make_task("PutBakBlock")
    with pytest.raises(ValueError, match="does not exist"):
        get_task_class("zzzz")


def test_register_requires_memory_task_and_unique_name():
    with pytest.raises(TypeError, match="MemoryTask subclass"):
        register_task("Nope")(object)
    with pytest.raises(ValueError, match="already registered"):
        register_task("PickPlace")(type("OtherTask", (MemoryTask,), {}))


def test_config_validation():
    with pytest.raises(ValueError, match="unknown camera"):
        TaskConfig(cameras=("frontview",))
    with pytest.raises(ValueError, match="image_size"):
        TaskConfig(image_size=4)


def test_reset_step_and_stage_info(pixel_env):
    env = pixel_env
    obs, info = env.reset(seed=0)
    for k, (shape, dtype) in REQUIRED.items():
        assert obs[k].shape == shape and obs[k].dtype == dtype, k
    assert isinstance(obs["prompt"], str) and obs["prompt"]
    assert any(k.startswith("privileged/") for k in obs)
    assert np.all(obs["observation/prev_action"] == 0)
    assert info["stage"] == 0 and info["num_stages"] == len(info["stage_names"]) >= 2
    assert info["stage_flags"].shape == (info["num_stages"],)
    a = np.array([0.3, -0.2, 0.1, 0, 0, 0, 2.0], dtype=np.float32)  # gripper out of range -> clipped
    truncated = False
    for t in range(env.horizon):
        obs, r, terminated, truncated, info = env.step(a)
        assert isinstance(r, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
        assert obs["observation/prev_action"][6] == 1.0  # the executed (clipped) action
        assert env.observation_space.contains(obs)
        assert set(info) >= {"stage", "num_stages", "stage_flags", "fail", "success", "stage_steps"}
        if terminated or truncated:
            break
    assert env.horizon == 30                         # the fixture's short horizon
    if terminated:                                   # ends early only when done: every stage, or the fail predicate
        assert (info["success"] or info["fail"]) and not truncated, info
    else:                                            # otherwise truncated exactly at the horizon, not before
        assert truncated and t + 1 == env.horizon, (t, info)


def test_images_are_not_blank_and_views_differ(pixel_env):
    obs, _ = pixel_env.reset(seed=1)
    img, wrist = obs["observation/image"], obs["observation/wrist_image"]
    assert img.std() > 5 and wrist.std() > 2
    assert not np.array_equal(img, wrist)
    assert np.array_equal(pixel_env.render(), img)


def test_observations_do_not_share_memory(pixel_env):
    obs1, _ = pixel_env.reset(seed=2)
    obs2, *_ = pixel_env.step(np.zeros(7, np.float32))
    for k, v in obs1.items():
        if isinstance(v, np.ndarray):
            assert not np.shares_memory(v, obs2[k]), k


def test_same_seed_same_observations_for_20_steps(pixel_env):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(20, 7)).astype(np.float32)

    def rollout(seed):
        obs, _ = pixel_env.reset(seed=seed)
        seq = [obs]
        for a in actions:
            obs, *_ = pixel_env.step(a)
            seq.append(obs)
        return seq

    a, b = rollout(7), rollout(7)
    for t, (oa, ob) in enumerate(zip(a, b)):
        for k in oa:
            if isinstance(oa[k], np.ndarray):
                assert np.array_equal(oa[k], ob[k]), (t, k)
            else:
                assert oa[k] == ob[k]


@pytest.mark.parametrize("name", ALL_TASKS)
def test_seed_determines_layout_across_instances(name):
    def layout(env, seed):
        obs, _ = env.reset(seed=seed)
        return {k: v for k, v in obs.items() if k.startswith("privileged/")} | {"prompt": obs["prompt"]}

    e1 = make_task(name, cameras=())
    e2 = make_task(name, cameras=())
    try:
        l1, l2 = layout(e1, 11), layout(e2, 11)
        for k in l1:
            assert np.array_equal(l1[k], l2[k]) if k != "prompt" else l1[k] == l2[k], k
        others = [layout(e1, s) for s in (12, 13, 14)]
        for o in others:
            assert any(not np.array_equal(o[k], l1[k]) for k in l1 if k != "prompt"), "layout ignores the seed"
    finally:
        e1.close()
        e2.close()


@pytest.mark.filterwarnings("ignore:.*(infinity|spec).*:UserWarning")
@pytest.mark.parametrize("name", ALL_TASKS)
def test_gymnasium_env_checker(name):
    from gymnasium.utils.env_checker import check_env

    env = make_task(name, image_size=IMG, cameras=("agentview",), horizon=10, render_mode="rgb_array")
    try:
        check_env(env, skip_render_check=False)
    finally:
        env.close()


def test_256_option_and_no_privileged():
    env = make_task("PickPlace", image_size=256, cameras=("agentview",), privileged=False)
    try:
        obs, _ = env.reset(seed=0)
        assert obs["observation/image"].shape == (256, 256, 3)
        assert not any(k.startswith("privileged/") for k in obs)
        assert "observation/wrist_image" not in obs
    finally:
        env.close()


def test_fast_render_turns_off_shadows_and_reflections():
    env = make_task("PickPlace", cameras=("agentview",), image_size=IMG)
    try:
        m = env.task.sim.model._model
        assert not m.light_castshadow.any() and not m.mat_reflectance.any()
        assert m.vis.quality.offsamples == 0  # antialias off by default
    finally:
        env.close()


def test_missing_sim_message_names_the_extra_only_when_a_sim_package_is_missing():
    """An ImportError while importing robosuite says "install the extra" only when robosuite, mujoco or
    gymnasium itself is missing; any other cause (a system library, another package) is shown as it is."""
    from dynamem.sim_eval._robosuite import missing_sim_message

    gone = ModuleNotFoundError("No module named 'mujoco'", name="mujoco")
    assert "pip install 'dynamem[sim]'" in missing_sim_message(gone, "x") and "needs mujoco" in missing_sim_message(gone, "x")
    lib = ImportError("libgthread-2.0.so.0: cannot open shared object file")
    msg = missing_sim_message(lib, "dynamem.sim_eval")
    assert "libgthread-2.0.so.0" in msg and "pip install" not in msg
    other = ModuleNotFoundError("No module named 'cv2'", name="cv2")
    assert "cv2" in missing_sim_message(other, "x") and "pip install 'dynamem[sim]'" not in missing_sim_message(other, "x")


def test_instructions_list_every_prompt_an_episode_gives(pixel_env):
    """``instructions()`` (no env built) holds the prompt of every episode; a fixed count option narrows it to one."""
    env = pixel_env
    listed = env.task_cls.instructions(**env.options)
    assert len(set(listed)) == len(listed) >= 1
    seen = set()
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        assert obs["prompt"] in listed, (seed, obs["prompt"])
        seen.add(obs["prompt"])
    # the counted tasks draw N from the seed: 12 seeds show more than one of their prompts
    assert len(seen) > 1 if len(listed) > 1 else seen == set(listed)
    counted = {"PressButtonN": "n_presses", "BinFill": "n_cubes"}.get(env.task_cls.task_name)
    if counted:
        from importlib import import_module

        mod = import_module(env.task_cls.__module__)
        parse_count = mod.parse_count
        assert sorted(parse_count(p) for p in listed) == list(mod.COUNTS)     # one prompt per N the layout draws
        for n in mod.COUNTS:
            (only,) = env.task_cls.instructions(**{counted: n})
            assert parse_count(only) == n and only in listed
        with pytest.raises(ValueError, match=f"{counted} must be one of"):
            env.task_cls.instructions(**{counted: 9})
