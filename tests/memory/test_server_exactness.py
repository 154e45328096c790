"""The thesis's central guarantee through the real serving path: a `dynamem serve` process (real Zenoh, another
process) hosts a chunked backbone (H = 10); a PolicyClient behind ``ActionChunkBroker(replan=5)`` replays
recorded episodes, so the server is asked every 5th step and the other steps travel as observed steps with the
next request. The server-side bank returned with ``options={"debug_memory": True}`` equals the offline cache
(built from every recorded frame) byte for byte at every query step, and the anchors fired server-side are the
cache's anchors at every step, for every bank type."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from dynamem.memory.cache import build_cache_file, diff_states, read_cache, read_episodes
from memhelpers import Served

BANKS = {
    "dynamem": {"type": "dynamem", "capacity": 6},
    "multibank": {"type": "multibank", "n_banks": 3, "n_slots": 4},
    "tokenmerge": {"type": "tokenmerge", "capacity": 4},
    "slot": {"type": "slot"},
}


@pytest.mark.parametrize("name", sorted(BANKS))
def test_server_bank_equals_offline_cache_byte_for_byte(name, episode_file, tmp_path):
    from dynamem.memory.config import MemoryConfig

    cfg_path = tmp_path / "memory.json"
    cfg_path.write_text(json.dumps({"bank": BANKS[name], "encoder": {"width": 16}}))
    cfg = MemoryConfig.from_json(cfg_path.read_text())
    build_cache_file(episode_file, str(tmp_path / "cache.h5"), cfg)
    attrs, caches = read_cache(str(tmp_path / "cache.h5"))

    from dynamem.client import ActionChunkBroker

    server = Served("noop", "--arg", "chunk_len=10", "--memory", name, "--memory-config", str(cfg_path),
                    "--max-batch", "1")
    try:
        client = server.client()
        meta = client.meta
        assert meta.memory["bank"]["type"] == name and meta.spec.chunk_len == 10
        assert meta.memory["encoder_fingerprint"] == attrs["encoder"]
        assert meta.memory["step_keys"] == ["observation/image", "observation/state", "observation/prev_action"]
        client.config = replace(client.config, request_options={"debug_memory": True})
        broker = ActionChunkBroker(client, replan=5)
        for ep, cache in zip(read_episodes(episode_file), caches):
            broker.begin(f"{name}-{ep.name}")
            queried, fired = [], []
            for t in range(len(ep)):
                chunk = broker.act(ep.obs(t))
                if not broker.fresh:
                    continue
                mem = chunk.info["memory"]
                queried.append(t)
                fired += mem["anchor_steps"]
                assert mem["step"] == t and mem["anchor"] == bool(cache.anchor[t])
                assert mem["observed"] == (4 if t else 0)
                problems = diff_states(chunk.info["memory_state"], cache.state_at(t))
                assert not problems, f"{ep.name} step {t}: {problems}"
            assert queried == list(range(0, len(ep), 5))
            assert fired == [int(s) for s in np.nonzero(cache.anchor[: queried[-1] + 1])[0]]
            assert any(s % 5 for s in fired)            # anchors between queries reached the server's memory
            assert broker.end()["steps"] == len(queried)
        client.close()
    finally:
        server.stop()
    assert sum(int(c.anchor.sum()) for c in caches) >= 10


def test_zero_memory_through_the_server(episode_file, tmp_path):
    ep = next(read_episodes(episode_file, [0]))
    server = Served("noop", "--memory", "dynamem", "--zero-memory")
    try:
        client = server.client()
        client.begin("z")
        infos = [client.act(ep.obs(t)).info["memory"] for t in range(70)]
        client.end()
        client.close()
    finally:
        server.stop()
    assert all(i["zeroed"] for i in infos)
    assert np.sum([i["anchor"] for i in infos]) >= 2 and infos[-1]["slots_used"] >= 2   # the bank still ran


def test_concurrent_episodes_batched_stay_exact(episode_file, tmp_path):
    """Two clients replay two episodes at once; the server batches their acts (act_batch across sessions, worker
    threads sharing one encoder) and each bank still equals its cache."""
    import threading

    cfg_path = tmp_path / "memory.json"
    cfg_path.write_text(json.dumps({"bank": BANKS["multibank"], "encoder": {"width": 16}}))
    from dynamem.memory.config import MemoryConfig

    build_cache_file(episode_file, str(tmp_path / "cache.h5"), MemoryConfig.from_json(cfg_path.read_text()))
    _, caches = read_cache(str(tmp_path / "cache.h5"))
    eps = list(read_episodes(episode_file))
    server = Served("noop", "--memory-config", str(cfg_path), "--max-batch", "8", "--max-wait-ms", "5",
                    "--workers", "2")
    errors, batched = [], []
    try:
        clients = [server.client() for _ in eps]

        def run(i):
            try:
                c, ep, cache = clients[i], eps[i], caches[i]
                c.begin(f"conc-{i}")
                for t in range(len(ep)):
                    chunk = c.act(ep.obs(t), options={"debug_memory": True})
                    batched.append(chunk.info["batch_size"])
                    problems = diff_states(chunk.info["memory_state"], cache.state_at(t))
                    if problems:
                        errors.append((i, t, problems))
                        return
                c.end()
            except Exception as exc:  # noqa: BLE001
                errors.append((i, -1, repr(exc)))

        threads = [threading.Thread(target=run, args=(i,)) for i in range(len(eps))]
        [t.start() for t in threads]
        [t.join(120) for t in threads]
        [c.close() for c in clients]
    finally:
        server.stop()
    assert not errors, errors[:3]
    assert len(batched) == sum(len(e) for e in eps)
    assert max(batched) >= 2                          # the batched path (act_batch over sessions) really ran


def test_observed_steps_over_the_wire_retry_and_order(episode_file):
    """Through a real server: a retried act (same step, same observed steps) does not advance the memory; a gap
    in the steps and an observed step of the wrong dtype are typed BadRequests that say what to fix."""
    from dynamem.protocol import BadRequest, EpisodeContext
    from dynamem.protocol.policy import ObservedStep

    ep = next(read_episodes(episode_file, [0]))
    server = Served("noop", "--arg", "chunk_len=10", "--memory", "dynamem")
    try:
        client = server.client()
        keys = client.meta.memory["step_keys"]
        client.begin("wire")
        ctx = EpisodeContext("wire")

        def act(step, observed_steps, obs=None):
            ctx.step = step
            ctx.observed = tuple(ObservedStep(s, {k: ep.obs(s)[k] for k in keys}) for s in observed_steps)
            return client.act(ep.obs(step) if obs is None else obs, ctx).info["memory"]

        assert act(0, [])["step"] == 0
        first = act(5, [1, 2, 3, 4])
        again = act(5, [1, 2, 3, 4])                      # the reply was lost; the client sends it again
        assert (first["step"], first["observed"], again["step"], again["observed"]) == (5, 4, 5, 0)
        assert again["writes"] == first["writes"]
        with pytest.raises(BadRequest, match="next is 6"):
            act(12, [8, 9, 10, 11])
        ctx.step, ctx.observed = 7, (ObservedStep(6, {"observation/state": np.zeros(8, np.float64)}),)
        with pytest.raises(BadRequest, match="observed step 6: .*float64"):
            client.act(ep.obs(7), ctx)
        assert act(8, [6, 7])["step"] == 8                # the episode goes on after refused requests
        client.end()
        client.close()
    finally:
        server.stop()
