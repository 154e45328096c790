"""The scripted-expert backbones (server/adapters/scripted.py) behind the BasePolicy contract, in process; the
served path is in test_eval, the import rules in tests/test_imports.py."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from dynamem.protocol import BadRequest, EpisodeContext
from dynamem.server.adapters.scripted import make_scripted, make_scripted_memoryless
from dynamem.sim_eval.backbones import PRIVILEGED_MARKER, wants_privileged

tasks = pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")


def test_registry_names_reach_the_scripted_backbones():
    code = ("import sys, dynamem.server, dynamem.server.adapters as a; "
            "assert 'dynamem.sim_eval' not in sys.modules; "
            "p = a.make_backbone('scripted', task='PickPlace'); "
            "assert type(p).__module__ == 'dynamem.server.adapters.scripted'; "
            "print(p.spec.chunk_len, p.default_task, a.make_backbone('scripted-memoryless').memoryless)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["1", "PickPlace", "True"]


def test_an_unknown_task_argument_fails_at_start_up():
    with pytest.raises(BadRequest, match="does not exist"):
        make_scripted(task="NoSuchTask")


def test_spec_declares_privileged_keys():
    pol = make_scripted()
    assert wants_privileged(pol.spec) and PRIVILEGED_MARKER in pol.spec.observation
    assert (pol.spec.chunk_len, pol.spec.action_dim) == (1, 7)


def test_scripted_needs_a_task_and_privileged_keys():
    pol = make_scripted()
    with pytest.raises(BadRequest, match="needs the task"):
        pol.setup_episode(EpisodeContext("e"))
    with pytest.raises(BadRequest, match="does not exist"):
        pol.setup_episode(EpisodeContext("e", task="NoSuchTask"))
    ctx = EpisodeContext("e", task="PickPlace")
    pol.setup_episode(ctx)
    assert "scripted" in ctx.state
    with pytest.raises(BadRequest, match="privileged"):
        pol.act({"observation/state": np.zeros(8, np.float32)}, ctx)
    pol.release(ctx)
    assert "scripted" not in ctx.state


def test_scripted_backbone_equals_the_task_expert_per_episode():
    """Two interleaved episodes on one policy object: each gets its own expert state, and the actions are
    exactly those of the task's expert run on its own."""
    env = tasks.make_task("PressButtonN", image_size=64, cameras=(), horizon=60, n_presses=2)
    pol = make_scripted()
    a, b = EpisodeContext("a", task="PressButtonN"), EpisodeContext("b", task="PressButtonN")
    pol.setup_episode(a)
    pol.setup_episode(b)
    ref = env.make_expert()
    ref.reset()
    obs, _ = env.reset(seed=5)
    for _ in range(60):
        act_a = pol.act(obs, a).actions
        pol.act(obs, b)  # another episode in between must not disturb a's state
        assert act_a.shape == (1, 7) and act_a.dtype == np.float32
        np.testing.assert_array_equal(act_a[0], ref.act(obs))
        obs, *_ = env.step(act_a[0])
    env.close()
    assert make_scripted_memoryless().memoryless
