"""Two things that move work off the act's latency keep the thesis's guarantee, through a real `dynamem serve`
process (real Zenoh, another process):

- the async ``ActionChunkBroker`` (lead 2): the next chunk is asked for while the current one executes; the
  server's bank at every query step still equals the offline cache byte for byte, and every anchor between
  queries reached the server in order;
- deferred writes: with a backbone that reads no memory the server writes the anchors after the reply; a later
  read (a ``debug_memory`` request) sees every earlier write, equal to the offline cache.

The in-process half checks the same invariant on DynaMem itself: pending writes are completed before a read."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
from dynamem.memory.cache import build_cache_file, diff_states, read_cache, read_episodes
from memhelpers import Served, episode_file, episodes  # noqa: F401 (fixtures)


def _config(tmp_path):
    from dynamem.memory.config import MemoryConfig

    cfg_path = tmp_path / "memory.json"
    cfg_path.write_text(json.dumps({"bank": {"type": "dynamem", "capacity": 6}, "encoder": {"width": 16}}))
    return cfg_path, MemoryConfig.from_json(cfg_path.read_text())


def test_async_broker_through_the_server_equals_the_offline_cache(episode_file, tmp_path):  # noqa: F811
    from dynamem.client import ActionChunkBroker

    cfg_path, cfg = _config(tmp_path)
    build_cache_file(episode_file, str(tmp_path / "cache.h5"), cfg)
    _, caches = read_cache(str(tmp_path / "cache.h5"))
    server = Served("noop", "--arg", "chunk_len=10", "--memory", "dynamem", "--memory-config", str(cfg_path))
    try:
        client = server.client()
        client.config = replace(client.config, request_options={"debug_memory": True})
        broker = ActionChunkBroker(client, replan=5, lead=2)
        for ep, cache in zip(read_episodes(episode_file), caches):
            broker.begin(f"async-{ep.name}")
            queried, fired = [], []
            for t in range(len(ep)):
                chunk = broker.act(ep.obs(t))
                if not broker.fresh:
                    continue
                mem = chunk.info["memory"]
                q = t if t == 0 else t - 2                        # the chunk used from t was asked at t - lead
                queried.append(q)
                fired += mem["anchor_steps"]
                assert mem["step"] == q and mem["anchor"] == bool(cache.anchor[q])
                problems = diff_states(chunk.info["memory_state"], cache.state_at(q))
                assert not problems, f"{ep.name} step {q}: {problems}"
            assert queried == [0] + list(range(3, len(ep) - 2, 5))
            assert fired == [int(s) for s in np.nonzero(cache.anchor[: queried[-1] + 1])[0]]
            assert broker.end()["steps"] >= len(queried)
        client.close()
    finally:
        server.stop()


def test_deferred_writes_are_seen_by_the_next_read_through_the_server(episode_file, tmp_path):  # noqa: F811
    from dynamem.client import ActionChunkBroker

    cfg_path, cfg = _config(tmp_path)
    build_cache_file(episode_file, str(tmp_path / "cache.h5"), cfg)
    _, caches = read_cache(str(tmp_path / "cache.h5"))
    server = Served("noop", "--arg", "chunk_len=10", "--memory", "dynamem", "--memory-config", str(cfg_path))
    try:
        client = server.client()
        broker = ActionChunkBroker(client, replan=5)
        ep, cache = next(read_episodes(episode_file)), caches[0]
        broker.begin("deferred")
        deferred = checked = 0
        for t in range(len(ep)):
            debug = t % 15 == 0                                    # every third query reads the exact bank
            client.config = replace(client.config, request_options={"debug_memory": True} if debug else {})
            chunk = broker.act(ep.obs(t))
            if not broker.fresh:
                continue
            mem = chunk.info["memory"]
            if debug:
                assert "pending_writes" not in mem
                problems = diff_states(chunk.info["memory_state"], cache.state_at(t))
                assert not problems, f"step {t}: {problems}"
                checked += 1
            else:
                assert mem["pending_writes"] == len(mem["anchor_steps"])
                deferred += mem["pending_writes"]
        broker.end()
        client.close()
    finally:
        server.stop()
    assert deferred >= 3 and checked >= 5


def test_dynamem_completes_pending_writes_before_a_read(episodes):  # noqa: F811
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.protocol import ActionChunk, BasePolicy, EpisodeContext, PolicySpec

    class Plain(BasePolicy):
        spec = PolicySpec(chunk_len=1)

        def act(self, obs, ctx=None):
            return ActionChunk(np.zeros((1, 7), np.float32))

    ep = episodes[0][0]
    cfg = MemoryConfig.from_json(json.dumps({"bank": {"type": "dynamem", "capacity": 6}, "encoder": {"width": 16}}))
    exact, lazy = DynaMem(Plain(), cfg), DynaMem(Plain(), cfg)
    lazy.defer_writes = True
    a, b = EpisodeContext("a"), EpisodeContext("b")
    exact.setup_episode(a)
    lazy.setup_episode(b)
    pending_seen = 0
    for t in range(len(ep)):
        a.step = b.step = t
        debug = t % 7 == 6
        b.request_options = {"debug_memory": True} if debug else {}
        a.request_options = {"debug_memory": True} if debug else {}
        ia, ib = exact.act(ep.obs(t), a).info, lazy.act(ep.obs(t), b).info
        if debug:
            assert not diff_states(ib["memory_state"], ia["memory_state"]), f"step {t}"
        else:
            pending_seen += ib["memory"]["pending_writes"]
            assert ib["memory"]["writes"] == ia["memory"]["writes"]
    assert pending_seen >= 3
    assert lazy.encoder.calls + len(b.state["dynamem"].pending) == exact.encoder.calls
