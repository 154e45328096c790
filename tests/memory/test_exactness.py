"""Online = offline, byte for byte, for every bank type (in process): the middleware driven step by step over
recorded episodes vs the offline cache built from the episode file."""

from __future__ import annotations

import numpy as np
import pytest
from dynamem.memory.banks import AppendOnlyConfig, MultiBankConfig, SlotMemoryConfig, TokenMergeConfig
from dynamem.memory.cache import build_cache_file, diff_states, read_cache, read_episodes
from dynamem.memory.config import EncoderConfig, MemoryConfig
from dynamem.memory.middleware import DynaMem
from dynamem.protocol import EpisodeContext
from membackbones import RecordingBackbone

BANKS = {
    "dynamem": AppendOnlyConfig(capacity=6),          # small capacities so truncation/merging happen in 180 steps
    "dynamem-initial": AppendOnlyConfig(capacity=6, initial_write=True),
    "multibank": MultiBankConfig(n_banks=3, n_slots=4),           # writes the initial state (its default)
    "tokenmerge": TokenMergeConfig(capacity=4),
    "slot": SlotMemoryConfig(),
}


def config(bank):
    return MemoryConfig(bank=bank, encoder=EncoderConfig(width=16))


@pytest.mark.parametrize("name", sorted(BANKS))
def test_online_equals_offline_cache_at_every_step(name, episode_file, tmp_path):
    cfg = config(BANKS[name])
    cache_path = tmp_path / "cache.h5"
    build_cache_file(episode_file, str(cache_path), cfg)             # its own encoder instance
    attrs, caches = read_cache(str(cache_path))
    assert MemoryConfig.from_json(attrs["config"]) == cfg
    mw = DynaMem(RecordingBackbone("latents"), cfg)                  # another encoder instance, same weights
    assert attrs["encoder"] == mw.encoder.fingerprint
    for ep, cache in zip(read_episodes(episode_file), caches):
        ctx = EpisodeContext(ep.name)
        mw.setup_episode(ctx)
        anchors = []
        for t in range(len(ep)):
            ctx.step = t
            ctx.request_options = {"debug_memory": True}
            chunk = mw.act(ep.obs(t), ctx)
            anchors.append(chunk.info["memory"]["anchor"])
            problems = diff_states(chunk.info["memory_state"], cache.state_at(t))
            assert not problems, f"{ep.name} step {t}: {problems}"
        mw.release(ctx)
        assert np.array_equal(np.asarray(anchors), cache.anchor)
        assert cache.anchor.sum() >= 5
        assert bool(cache.write[0]) is (name in ("multibank", "dynamem-initial")) and not cache.anchor[0]
    if name in ("dynamem", "dynamem-initial", "tokenmerge"):
        assert caches[0].states["mask"][-1].all()                    # the bank filled up (truncation/merges ran)


def test_diff_states_catches_a_one_bit_change(episode_file, tmp_path):
    cfg = config(AppendOnlyConfig())
    build_cache_file(episode_file, str(tmp_path / "c.h5"), cfg, episodes=[0])
    _, (cache,) = read_cache(str(tmp_path / "c.h5"))
    s = cache.state_at(len(cache.anchor) - 1)
    t = {k: v.copy() for k, v in s.items()}
    t["latents"].view(np.uint32)[0, 0, 0, 0] ^= 1
    assert diff_states(s, s) == [] and diff_states(t, s) == ["latents: 1 element(s) differ"]


def test_diff_states_equal_states_and_each_kind_of_difference():
    s = {"latents": np.zeros((2, 3), np.float32), "mask": np.array([True, False]), "step": 4}
    assert diff_states(s, {**s, "step": 9}) == []                          # "step" is not bank content
    t = {**s, "latents": s["latents"].copy()}
    t["latents"][1, 2] = np.float32(-0.0)  # equal as a float, different as bytes
    assert diff_states(t, s) == ["latents: 1 element(s) differ"]
    assert diff_states({**s, "mask": np.array([True, True])}, s) == ["mask: 1 element(s) differ"]
    assert diff_states({**s, "latents": np.zeros((2, 3))}, s) == [
        "latents: online float64(2, 3) vs cache float32(2, 3)"]
    assert diff_states({"mask": s["mask"]}, s, ("server", "cache")) == [
        "keys differ: server ['mask'] vs cache ['latents', 'mask']"]
    nan = np.float32(np.nan)
    q = {"latents": np.array([nan], np.float32)}
    other_nan = {"latents": np.array([nan], np.float32).view(np.uint32) ^ np.uint32(1)}
    assert diff_states(q, {"latents": other_nan["latents"].view(np.float32)}) == ["latents: 1 element(s) differ"]
    assert diff_states(q, {"latents": q["latents"].copy()}) == []          # the same NaN bytes are equal


def test_a_cache_write_is_atomic_and_makes_its_folder(episode_file, tmp_path, monkeypatch):
    """``dynamem memory cache -o NEW/FOLDER/c.h5`` makes the folder; a write that fails halfway leaves neither a
    file at the path (a resumed study would take it for a finished cache) nor its ``.part``, and a finished
    cache at the path stays as it was."""
    import dynamem.memory.cache as cache_mod

    cfg = config(BANKS["dynamem"])
    path = tmp_path / "new" / "folder" / "c.h5"
    build_cache_file(episode_file, str(path), cfg)
    good = path.read_bytes()
    assert len(read_cache(str(path))[1]) >= 1

    def fails_halfway(part, caches, *a):
        part.write_bytes(b"half a cache")
        raise OSError("disk full")

    monkeypatch.setattr(cache_mod, "_write_cache_h5", fails_halfway)
    with pytest.raises(OSError, match="disk full"):
        build_cache_file(episode_file, str(path), cfg)
    assert path.read_bytes() == good and sorted(p.name for p in path.parent.iterdir()) == ["c.h5"]
    other = tmp_path / "other.h5"
    with pytest.raises(OSError, match="disk full"):
        build_cache_file(episode_file, str(other), cfg)
    assert not other.exists() and list(tmp_path.glob("other*")) == []
