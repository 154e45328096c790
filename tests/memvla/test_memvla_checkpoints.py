"""The committed memvla checkpoints (checkpoints/memvla/): they load, their prompt vocabulary covers the tasks'
instructions, the control arm's memory path is exactly inert (its gate never left 0: memory zeroed throughout its
training), and the memory arm's is not (zeroing moves its actions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

CKPT = Path(__file__).resolve().parents[2] / "checkpoints" / "memvla"
TASKS = ("PickPlace", "PutBackBlock", "PressButtonN", "BinFill", "ReopenDrawer")


def _net(name):
    from dynamem.memvla.checkpoint import load_checkpoint

    return load_checkpoint(CKPT / f"{name}.safetensors")


def test_checkpoints_load_and_cover_every_task_prompt():
    from dynamem.sim_eval.tasks import make_task

    mem, ctl = _net("memory"), _net("control")
    assert mem.cfg == ctl.cfg and mem.cfg.scene_keys and mem.cfg.prev_action
    assert (CKPT / "memory.safetensors").stat().st_size + (CKPT / "control.safetensors").stat().st_size < 20e6
    for task in TASKS:
        env = make_task(task, image_size=32, cameras=("agentview",), privileged=True)
        try:
            for seed in (0, 1, 2):
                obs, _ = env.reset(seed=seed)
                assert obs["prompt"] in mem.cfg.prompts, (task, seed, obs["prompt"])
        finally:
            env.close()
    assert float(ctl.gate.abs().max()) == 0.0 and float(mem.gate.abs().max()) > 0.0


def test_zeroing_moves_the_memory_arm_and_not_the_control_arm():
    from dynamem.memvla.model import prepare_batch

    g = np.random.default_rng(0)
    cfg = _net("memory").cfg
    obs = {"observation/image": g.integers(0, 256, (128, 128, 3), dtype=np.uint8),
           "observation/state": np.array([0.0, 0.0, 1.0, 3.1, 0.0, 0.0, 0.02, -0.02], np.float32),
           "observation/prev_action": np.zeros(7, np.float32), "prompt": cfg.prompts[0],
           "privileged/block_pos": np.array([0.0, 0.1, 0.82], np.float32),
           "memory/latents": g.standard_normal((32, 16, 16, 16)).astype(np.float32),
           "memory/mask": np.arange(32) < 5, "memory/times": np.arange(32, dtype=np.float32) * 8}
    zeroed = {**obs, "memory/latents": np.zeros_like(obs["memory/latents"]), "memory/mask": np.zeros(32, bool)}
    for name, moves in (("memory", True), ("control", False)):
        net = _net(name)
        with torch.inference_mode():
            a, z = (net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene,
                        prev_action=b.prev_action)["actions"]
                    for b in (prepare_batch([o], net.cfg) for o in (obs, zeroed)))
        assert bool(torch.isfinite(a).all())
        assert (not torch.equal(a, z)) is moves, name
