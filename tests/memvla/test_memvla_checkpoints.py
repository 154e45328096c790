"""The committed memvla checkpoints (checkpoints/memvla/): they fit the 20 MB budget, the main job's servers
(configs/main.toml: the five-task model, its memory arm and its control arm) know every task's instruction and
serve it from that one file, the control arm's memory path is exactly inert (its gate never left 0: memory zeroed
throughout its training), and the memory arm's is not (zeroing moves its actions)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("dynamem.sim_eval.tasks", reason="needs the sim extra (robosuite)")

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "checkpoints" / "memvla"
TASKS = ("PickPlace", "PutBackBlock", "PressButtonN", "BinFill", "ReopenDrawer")
# task -> the file that serves it in the main job (docs/memvla.md, "The shipped models"): one model for all five
OWNER = dict.fromkeys(TASKS, "five_task.memory")
ARMS = ("five_task.memory",)


def _net(name):
    from dynamem.memvla.checkpoint import load_checkpoint

    return load_checkpoint(CKPT / f"{name}.safetensors")


def _served_sets() -> dict[str, str]:
    cfg = tomllib.loads((ROOT / "configs" / "main.toml").read_text())
    return {s["name"]: s["args"]["checkpoint"] for s in cfg["serve"] if s["backbone"] == "memvla"}


def test_checkpoints_fit_the_budget_and_the_served_files_cover_every_task():
    from dynamem.server.adapters.memvla import MemVLAPolicy
    from dynamem.sim_eval.tasks import make_task

    assert sum(f.stat().st_size for f in CKPT.glob("*.safetensors")) < 20e6
    sets = _served_sets()
    assert set(sets) == {"memvla", "memvla-control"}
    mem, ctl = MemVLAPolicy(sets["memvla"]), MemVLAPolicy(sets["memvla-control"])
    assert [Path(p).name for p in ctl.paths] == [Path(p).name.replace("memory", "control") for p in mem.paths]
    for task in TASKS:
        env = make_task(task, image_size=32, cameras=("agentview",), privileged=True)
        try:
            for seed in (0, 1, 2):
                obs, _ = env.reset(seed=seed)
                for pol in (mem, ctl):
                    d = pol.describe()      # several files: routes by prompt; one: it serves what it knows
                    assert obs["prompt"] in d["prompts"], (task, seed, obs["prompt"])
                    owner = Path(d["routes"][obs["prompt"]] if "routes" in d else pol.paths[0]).name
                    want = OWNER[task] if pol is mem else OWNER[task].replace("memory", "control")
                    assert owner == f"{want}.safetensors", (task, seed, owner)
        finally:
            env.close()
    from dynamem.sim_eval.tasks import get_task_class

    for task in TASKS:      # every instruction a task can give (every count, colour, layout) is served
        missing = set(get_task_class(task).instructions()) - set(mem.describe()["prompts"])
        assert not missing and set(ctl.describe()["prompts"]) == set(mem.describe()["prompts"]), (task, missing)
    for name in ARMS:
        m, c = _net(name), _net(name.replace("memory", "control"))
        assert m.cfg == c.cfg and m.cfg.scene_keys and m.cfg.prev_action, name
        assert float(c.gate.detach().abs().max()) == 0.0 and float(m.gate.detach().abs().max()) > 0.0, name


def test_zeroing_moves_each_memory_arm_and_not_its_control_arm():
    for arm in ARMS:
        _zeroing_moves(arm)


def _zeroing_moves(arm):
    from dynamem.memvla.model import prepare_batch

    g = np.random.default_rng(0)
    cfg = _net(arm).cfg
    obs = {"observation/image": g.integers(0, 256, (128, 128, 3), dtype=np.uint8),
           "observation/state": np.array([0.0, 0.0, 1.0, 3.1, 0.0, 0.0, 0.02, -0.02], np.float32),
           "observation/prev_action": np.zeros(7, np.float32), "prompt": cfg.prompts[0],
           "memory/latents": g.standard_normal((32, 16, 16, 16)).astype(np.float32),
           "memory/mask": np.arange(32) < 5, "memory/times": np.arange(32, dtype=np.float32) * 8}
    obs |= {k: (0.1 * g.standard_normal(n)).astype(np.float32) for k, n in cfg.scene_keys}
    zeroed = {**obs, "memory/latents": np.zeros_like(obs["memory/latents"]), "memory/mask": np.zeros(32, bool)}
    for name, moves in ((arm, True), (arm.replace("memory", "control"), False)):
        net = _net(name)
        with torch.inference_mode():
            a, z = (net(b.image, b.state, b.prompt, b.latents, b.mask, b.times, b.scene,
                        prev_action=b.prev_action)["actions"]
                    for b in (prepare_batch([o], net.cfg) for o in (obs, zeroed)))
        assert bool(torch.isfinite(a).all())
        assert (not torch.equal(a, z)) is moves, name
