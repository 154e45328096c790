"""Exactness on a real expert demonstration (robosuite, scripted PickPlace expert, 64x64 agent view): the offline
cache of the recorded demo equals, byte for byte at every step, the bank a `dynamem serve` process builds while a
client replays the demo."""

from __future__ import annotations

import json
import os

import pytest
from memhelpers import Served

pytest.importorskip("robosuite", reason="needs the sim extra: pip install 'dynamem[sim]'")
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def expert_demo(tmp_path_factory):
    from dynamem.sim_eval.collect import run_expert_episode, write_part_file
    from dynamem.sim_eval.tasks import make_task

    env = make_task("PickPlace", image_size=64, cameras=("agentview",))
    ep = run_expert_episode(env, env.make_expert(memoryless=False), seed=3, record=True)
    env.close()
    assert ep.score.success
    path = tmp_path_factory.mktemp("demo") / "pickplace.h5"
    write_part_file(path, ep)
    return str(path)


def test_expert_demo_server_bank_equals_cache(expert_demo, tmp_path):
    from dynamem.memory.cache import build_cache_file, diff_states, read_cache, read_episodes
    from dynamem.memory.config import MemoryConfig

    cfg_path = tmp_path / "memory.json"
    cfg_path.write_text(json.dumps({"bank": {"type": "multibank", "n_banks": 2, "n_slots": 3},
                                    "encoder": {"width": 16}}))
    cfg = MemoryConfig.from_json(cfg_path.read_text())
    build_cache_file(expert_demo, str(tmp_path / "cache.h5"), cfg)
    _, (cache,) = read_cache(str(tmp_path / "cache.h5"))
    (ep,) = list(read_episodes(expert_demo))
    assert cache.anchor.sum() >= 3
    server = Served("noop", "--memory-config", str(cfg_path), "--memory", "multibank")
    try:
        client = server.client()
        client.begin("expert")
        for t in range(len(ep)):
            chunk = client.act(ep.obs(t), options={"debug_memory": True})
            problems = diff_states(chunk.info["memory_state"], cache.state_at(t))
            assert not problems, f"step {t}: {problems}"
        client.end()
        client.close()
    finally:
        server.stop()
