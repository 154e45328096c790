"""Fixtures for the sim_eval tests: real robosuite envs, small images, short horizons.

Tests do not ``from conftest import`` anything: with several conftest.py files in the suite that name resolves
to whichever was imported first.
"""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

tasks = pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

ALL_TASKS = tasks.task_names()
IMG = 64


@pytest.fixture(scope="session", params=ALL_TASKS)
def pixel_env(request):
    """One 64-px, two-camera env per registered task, shared by the tests of this session."""
    env = tasks.make_task(request.param, image_size=IMG, horizon=30, render_mode="rgb_array")
    yield env
    env.close()
