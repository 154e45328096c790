"""The read contract: what a policy reads, in one time unit, built by one function.

- a ``latents`` backbone gets ``memory/latents``, ``memory/mask``, ``memory/times`` (control steps) and
  ``memory/bank_ids`` for every bank type, and the training-side replay of the offline cache
  (:func:`dynamem.memory.reads.episode_reads`) gives the same bytes at every step;
- the multi-bank's slot 1 is the initial state (frame 0's causal window), online and offline;
- the append-only bank writes at anchors only unless its config asks for the initial state;
- a cache file of an older format is refused with a message that says to rebuild it;
- the per-step labels training uses (stage/progress, past actions) are what was known before step t."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from dynamem.memory.anchors import is_write_step
from dynamem.memory.banks import AppendOnlyConfig, MultiBankConfig, SlotMemoryConfig, TokenMergeConfig
from dynamem.memory.cache import build_cache_file, config_from_cache, diff_states, read_cache, read_episodes
from dynamem.memory.config import EncoderConfig, MemoryConfig
from dynamem.memory.middleware import DynaMem
from dynamem.memory.reads import LATENTS_KEYS, episode_reads, past_actions, progress_bin, step_labels
from dynamem.protocol import EpisodeContext
from membackbones import RecordingBackbone

BANKS = {
    "dynamem": AppendOnlyConfig(capacity=6),
    "multibank": MultiBankConfig(n_banks=3, n_slots=4),
    "tokenmerge": TokenMergeConfig(capacity=4),
    "slot": SlotMemoryConfig(),
}
DTYPES = {"memory/latents": np.float32, "memory/mask": np.bool_, "memory/times": np.float32,
          "memory/bank_ids": np.int16}


def config(bank):
    return MemoryConfig(bank=bank, encoder=EncoderConfig(width=16))


def served_memory(cfg, ep, options=None):
    """The memory keys a latents backbone is served at every step of ``ep`` (in process)."""
    inner = RecordingBackbone("latents")
    mw = DynaMem(inner, cfg)
    ctx = EpisodeContext(ep.name)
    mw.setup_episode(ctx)
    for t in range(len(ep)):
        ctx.step, ctx.request_options = t, dict(options or {})
        mw.act(ep.obs(t), ctx)
    return [{k: v for k, v in o.items() if k.startswith("memory/")} for o in inner.seen], mw


@pytest.mark.parametrize("name", sorted(BANKS))
def test_latents_backbones_get_control_step_times_for_every_bank(name, episode_file, tmp_path):
    cfg = config(BANKS[name])
    build_cache_file(episode_file, str(tmp_path / "c.h5"), cfg, episodes=[0])
    attrs, (cache,) = read_cache(str(tmp_path / "c.h5"))
    reads = episode_reads(cache, config_from_cache(attrs))
    ep = next(read_episodes(episode_file, [0]))
    online, _ = served_memory(cfg, ep)
    writes = cache.write_steps.tolist()
    for t, obs in enumerate(online):
        assert sorted(obs) == sorted(LATENTS_KEYS), t
        assert all(obs[k].dtype == DTYPES[k] and not obs[k].flags.writeable for k in obs), t
        offline = reads.obs_at(t)                                   # training reads the same bytes
        assert all(obs[k].tobytes() == offline[k].tobytes() and obs[k].shape == offline[k].shape for k in obs), t
        m, times, ids = obs["memory/mask"], obs["memory/times"], obs["memory/bank_ids"]
        done = [s for s in writes if s <= t]
        assert not times[~m].any() and not ids[~m].any()
        if not m.any():
            continue
        if name in ("dynamem", "tokenmerge"):                       # entries carry the step they were written at
            assert set(times[m].tolist()) <= set(done)                # (a merge keeps the earlier step)
            if name == "dynamem":
                assert times[m].tolist() == done[-int(m.sum()):]
        elif name == "slot":
            assert (times == done[-1]).all()
        else:                                   # multi-bank: steps (merged ones their mean; skipped ones absent)
            assert times[m].min() == done[0] and times[m].max() in done
            assert (np.diff(times[m]) >= 0).all()                   # chronological in steps
            assert ids[m].max() < 3 and not (ids == 0).all()
        if name != "multibank":
            assert not ids.any()
    zeroed, _ = served_memory(cfg, ep, {"zero_memory": True})
    assert all(sorted(z) == sorted(LATENTS_KEYS) and not any(v.any() for v in z.values()) for z in zeroed)


def test_multibank_slot1_is_the_initial_state_online_and_offline(episode_file, tmp_path):
    cfg = config(BANKS["multibank"])
    build_cache_file(episode_file, str(tmp_path / "c.h5"), cfg, episodes=[0])
    _, (cache,) = read_cache(str(tmp_path / "c.h5"))
    ep = next(read_episodes(episode_file, [0]))
    assert not cache.anchor[0] and cache.write[0] and cache.write_steps[0] == 0
    assert np.flatnonzero(cache.anchor)[0] >= 8                     # the first anchor comes much later
    assert np.array_equal(cache.write, cache.anchor | (np.arange(len(ep)) == 0))
    assert np.array_equal(cache.version, np.cumsum(cache.write))
    mw = DynaMem(RecordingBackbone("latents"), cfg)
    initial = mw.encoder.latent_at([ep.frames[0]] * cfg.window)    # frame 0's causal window
    assert cache.latents[0].tobytes() == initial.tobytes()
    for v in range(1, len(cache.write_steps) + 1):                  # slot 1 of every bank, for the whole episode
        s = {k: a[v] for k, a in cache.states.items()}
        assert all(s["latents"][k, 0].tobytes() == initial.tobytes() for k in range(3))
        assert (s["steps"][:, 0] == 0).all() and s["valid"][:, 0].all()
    ctx = EpisodeContext("init")
    mw.setup_episode(ctx)
    ctx.step, ctx.request_options = 0, {"debug_memory": True}
    chunk = mw.act(ep.obs(0), ctx)
    assert chunk.info["memory"]["writes"] == 1 and not chunk.info["memory"]["anchor"]
    assert diff_states(chunk.info["memory_state"], cache.state_at(0)) == []
    served = mw.inner.seen[-1]
    assert served["memory/mask"].sum() == 3 and not served["memory/times"].any()   # slot 1 of each of the 3 banks
    assert served["memory/bank_ids"][:3].tolist() == [0, 1, 2]
    assert all(served["memory/latents"][i].tobytes() == initial.tobytes() for i in range(3))


def test_append_only_writes_at_anchors_unless_it_asks_for_the_initial_state(episode_file, tmp_path):
    for initial in (False, True):
        cfg = config(AppendOnlyConfig(capacity=6, initial_write=initial))
        build_cache_file(episode_file, str(tmp_path / f"c{initial}.h5"), cfg, episodes=[0])
        _, (cache,) = read_cache(str(tmp_path / f"c{initial}.h5"))
        assert bool(cache.write[0]) is initial and np.array_equal(cache.write[1:], cache.anchor[1:])
        ep = next(read_episodes(episode_file, [0]))
        online, _ = served_memory(cfg, ep)
        assert bool(online[0]["memory/mask"].any()) is initial
        assert MemoryConfig.from_json(cfg.to_json()) == cfg


def test_is_write_step_is_the_one_rule():
    assert [is_write_step(t, a, False) for t, a in enumerate([False, True, False])] == [False, True, False]
    assert [is_write_step(t, a, True) for t, a in enumerate([False, True, False])] == [True, True, False]
    assert is_write_step(0, True, True)                             # an anchor at 0 and the initial write: one


def test_old_cache_format_is_refused_with_a_clear_message(episode_file, tmp_path):
    path = tmp_path / "old.h5"
    build_cache_file(episode_file, str(path), config(BANKS["dynamem"]), episodes=[0])
    with h5py.File(path, "a") as f:
        f.attrs["format"] = "dynamem-memory-cache/1"
    with pytest.raises(ValueError, match=r"format 'dynamem-memory-cache/1'.*rebuild it with `dynamem memory cache"):
        read_cache(str(path))
    with h5py.File(path, "a") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(ValueError, match="is not a DynaMem memory cache"):
        read_cache(str(path))


def test_step_labels_are_what_was_known_before_the_step():
    stage = np.array([0, 0, 1, 1, 2, 2], np.int16)                 # stages completed after step t
    flags = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [1, 1], [1, 1]], bool)
    lab = step_labels(stage, flags, 2)
    assert lab.stages_done.tolist() == [0, 0, 0, 1, 1, 2]
    assert lab.stage_flags.tolist() == [[0, 0], [0, 0], [0, 0], [1, 0], [1, 0], [1, 1]]
    assert lab.progress.tolist() == [0.0, 0.0, 0.0, 0.5, 0.5, 1.0] and lab.n_stages == 2
    assert [progress_bin(int(d), lab.n_stages, 4) for d in lab.stages_done] == [0, 0, 0, 2, 2, 3]
    assert progress_bin(1, 3, 10) == 3 and progress_bin(5, 3, 10) == 9
    assert step_labels(stage).n_stages == 1 and step_labels(np.zeros(0, np.int16)).stages_done.shape == (0,)
    acts = np.arange(12, dtype=np.float32).reshape(6, 2)
    assert not past_actions(acts, 0, 3).any()
    assert past_actions(acts, 2, 3).tolist() == [[0, 0], [0, 1], [2, 3]]
    assert past_actions(acts, 5, 3).tolist() == acts[2:5].tolist()
