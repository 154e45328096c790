"""Train = inference for what a ``latents`` backbone reads: the reads replayed from the offline cache
(:func:`dynamem.memory.reads.episode_reads`) equal, byte for byte at every step, the memory keys the DynaMem
middleware puts into the observation online, for the append-only and the multi-bank (its initial-state write
included)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("h5py")

from dynamem.protocol import ActionChunk, BasePolicy, PolicySpec
from mvhelpers import episode_obs, make_dataset


class Recorder(BasePolicy):
    """A latents backbone that keeps a copy of every memory key it is given."""

    def __init__(self):
        self.seen: list[dict] = []

    @property
    def spec(self):
        return PolicySpec(memory="latents")

    def act(self, obs, ctx=None):
        self.seen.append({k: np.array(v, copy=True) for k, v in obs.items() if k.startswith("memory/")})
        return ActionChunk(np.zeros((10, 7), np.float32))


@pytest.mark.parametrize("bank", ["dynamem", "multibank", "tokenmerge", "slot"])
def test_cached_reads_equal_online_observation(bank, tmp_path):
    from dynamem.memory.cache import config_from_cache, read_cache
    from dynamem.memory.middleware import DynaMem
    from dynamem.memory.reads import episode_reads

    demos, cache_path, _, cfg = make_dataset(tmp_path, bank)
    attrs, caches = read_cache(cache_path)
    for i, cache in enumerate(caches):
        reads = episode_reads(cache, config_from_cache(attrs))
        rec = Recorder()
        mem = DynaMem(rec, cfg)
        obs = episode_obs(demos, i)
        for o in obs:
            mem.act(o)
        assert len(rec.seen) == len(obs)
        for t, online in enumerate(rec.seen):
            offline = reads.obs_at(t)
            assert sorted(online) == sorted(offline), t
            for k in online:
                assert online[k].dtype == offline[k].dtype and online[k].shape == offline[k].shape, (t, k)
                assert online[k].tobytes() == offline[k].tobytes(), (bank, i, t, k)
        assert int(reads.mask[-1].sum()) >= 2          # the bank really filled
        assert sorted(rec.seen[0]) == ["memory/bank_ids", "memory/latents", "memory/mask", "memory/times"]
        # the multi-bank holds the initial state from step 0 (its slot 1); the append-only bank writes at anchors
        assert bool(rec.seen[0]["memory/mask"].any()) is (bank == "multibank")


def test_replay_refuses_a_cache_of_another_config(tmp_path):
    from dynamem.memory.cache import read_cache
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.reads import episode_reads

    _, cache_path, _, _ = make_dataset(tmp_path, "dynamem")
    _, caches = read_cache(cache_path)
    other = MemoryConfig.from_dict({"bank": {"type": "dynamem", "capacity": 4}})
    with pytest.raises(ValueError, match="differs from the cached state"):
        episode_reads(caches[0], other)
