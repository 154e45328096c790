"""Bank invariants, property-tested: capacity, order, the multi-bank's anchor / mass / time order, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from dynamem.memory.banks import (
    AppendOnlyBank,
    AppendOnlyConfig,
    MultiBank,
    MultiBankConfig,
    SlotMemory,
    SlotMemoryConfig,
    TokenMergeBank,
    TokenMergeConfig,
)
from hypothesis import given, settings
from hypothesis import strategies as st

E = (16, 4, 4)


def latents(n, seed, dup_every=0):
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((n, *E)).astype(np.float32)
    if dup_every:                                   # repeated events make merges and skips happen
        for i in range(n):
            if i % dup_every:
                base[i] = base[i - 1] + np.float32(0.01) * base[i]
    return base


writes = st.tuples(st.integers(0, 80), st.integers(0, 2**16), st.sampled_from([0, 2, 3]))


@settings(max_examples=40, deadline=None)
@given(writes, st.integers(1, 12))
def test_append_only_keeps_the_latest_k_in_order(w, K):
    n, seed, dup = w
    xs = latents(n, seed, dup)
    b = AppendOnlyBank(E, capacity=K)
    for i, x in enumerate(xs):
        b.write(x, 4 * i)
        r = b.read()
        keep = xs[max(0, i + 1 - K): i + 1]
        assert r.used == len(keep) == min(i + 1, K)
        assert np.array_equal(r.latents[: len(keep)], keep)
        assert not r.latents[len(keep):].any() and not r.mask[len(keep):].any()
        assert list(r.times[: len(keep)]) == [4.0 * j for j in range(i + 1 - len(keep), i + 1)]


@settings(max_examples=40, deadline=None)
@given(writes, st.integers(1, 3), st.integers(3, 7), st.booleans(), st.sampled_from([0, 8]))
def test_multibank_invariants(w, K, N, fill, view_dim):
    n, seed, dup = w
    xs = latents(n, seed, dup)
    b = MultiBank(E, n_banks=K, n_slots=N, view_dim=view_dim, fill_init=fill, seed=seed)
    for i, x in enumerate(xs):
        b.write(x, 4 * i)
        s = b.state()
        assert s["valid"].sum(axis=1).max() <= N                          # capacity
        assert (s["valid"][:, 0]).all()
        assert all(np.array_equal(s["latents"][k, 0], xs[0]) for k in range(K))   # slot 1 = initial anchor
        assert (s["times"][:, 0] == 0).all() and not s["init_dup"][:, 0].any()
        real = s["valid"] & ~s["init_dup"]
        # mass is conserved by merges: it counts the candidates each bank took
        assert np.array_equal((s["mass"] * real).sum(axis=1), s["accepted"].astype(float))
        # times within a bank increase from slot to slot (chronological history)
        for k in range(K):
            tk = s["times"][k][real[k]]
            assert (np.diff(tk) > 0).all()
        r = b.read()
        assert r.used == int(real.sum()) <= K * N
        assert (np.diff(r.times[: r.used]) >= 0).all()                    # Algorithm 2: sorted by time
        assert not r.mask[r.used:].any()
        if s["accepted"].min() == i + 1:                                   # nothing skipped yet: latest = newest
            assert all(np.array_equal(s["latents"][k, N - 1], x) for k in range(K))


def test_multibank_merges_and_skips_happen_and_slot1_is_never_merged():
    xs = latents(60, 1, dup_every=3)
    b = MultiBank(E, n_banks=2, n_slots=5, view_dim=8, fill_init=True)
    for i, x in enumerate(xs):
        b.write(x, i)
    s = b.state()
    assert (s["mass"].max(axis=1) > 1).all()         # merges happened
    assert (s["accepted"] < 60).any()                # and skips (redundant candidates)
    assert (s["mass"][:, 0] == 1).all()
    assert s["n_candidates"] == 60
    # bank-specific views make banks differ; identical views (view_dim=0) make them evolve alike
    assert not np.array_equal(s["latents"][0], s["latents"][1]) or not np.array_equal(s["mass"][0], s["mass"][1])
    b0 = MultiBank(E, n_banks=2, n_slots=5, view_dim=0)
    for i, x in enumerate(xs):
        b0.write(x, i)
    s0 = b0.state()
    assert np.array_equal(s0["latents"][0], s0["latents"][1])


@settings(max_examples=40, deadline=None)
@given(writes, st.integers(1, 10))
def test_token_merge_bank(w, L):
    n, seed, dup = w
    xs = latents(n, seed, dup)
    b = TokenMergeBank(E, capacity=L)
    prev = b.state()
    for i, x in enumerate(xs):
        b.write(x, 4 * i)
        s = b.state()
        used = int(s["mask"].sum())
        assert used == min(i + 1, L)
        st_ = s["steps"][:used]
        assert st_[0] == 0 and (np.diff(st_) > 0).all()                  # earlier timestep kept, order kept
        assert int(s["merges"]) == max(0, i + 1 - L)
        # the newest entry is stored as written, unless this write merged it into its left neighbour (the last
        # pair was the most similar): then the last slot is their float64 mean and keeps the neighbour's step
        last = s["latents"][used - 1]
        if np.array_equal(last, x):
            assert s["steps"][used - 1] == 4 * i
        else:
            assert i >= L, "a write below capacity never merges"
            mean = ((prev["latents"][L - 1].astype(np.float64) + x.astype(np.float64)) / 2.0).astype(np.float32)
            assert np.array_equal(last, mean) and s["steps"][used - 1] == prev["steps"][L - 1]
            assert np.array_equal(s["latents"][: L - 1], prev["latents"][: L - 1])    # nothing else changed
        prev = s


def test_token_merge_merges_the_most_similar_adjacent_pair():
    b = TokenMergeBank(E, capacity=3)
    a, c, d = (np.full(E, v, np.float32) for v in (1.0, -1.0, 1.0))
    near = a.copy()
    near[0, 0, 0] = 1.5
    for i, x in enumerate([c, a, near, d]):
        b.write(x, i)
    s = b.state()
    # (a, near) are the most similar adjacent pair: merged into their mean at a's step
    assert s["steps"].tolist() == [0, 1, 3]
    assert np.array_equal(s["latents"][1], ((a.astype(np.float64) + near) / 2).astype(np.float32))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 30), st.integers(0, 1000))
def test_slot_memory_is_layer_normalised(n, seed):
    b = SlotMemory(E, n_slots=8, dim=512, seed=0)
    assert b.read().used == 0
    for i, x in enumerate(latents(n, seed)):
        b.write(x, i)
        M = b.state()["slots"]
        assert M.shape == (8, 512)
        assert np.allclose(M.mean(axis=1), 0, atol=1e-9) and np.allclose(M.var(axis=1), 1, atol=1e-3)
        assert b.read().used == 8
    if n >= 2:
        assert not np.allclose(b.state()["slots"][0], b.state()["slots"][1])


@pytest.mark.parametrize("cfg", [AppendOnlyConfig(4), MultiBankConfig(2, 4), TokenMergeConfig(4), SlotMemoryConfig()])
def test_banks_are_deterministic_and_reads_are_fixed_size(cfg):
    xs = latents(25, 7, dup_every=2)
    a, b = cfg.build(E), cfg.build(E)
    for i, x in enumerate(xs):
        a.write(x, i)
        b.write(x.copy(), i)
        ra = a.read()
        assert ra.latents.shape[0] == ra.mask.shape[0] == a.slots == cfg.slots   # the config knows it unbuilt
    sa, sb = a.state(), b.state()
    assert sa.keys() == sb.keys()
    assert all(sa[k].tobytes() == sb[k].tobytes() and sa[k].dtype == sb[k].dtype for k in sa)
    assert not a.read().latents.flags.writeable     # shared read arrays are protected


def test_default_configs_read_slots():
    """The defaults' read sizes, which the study orders its training jobs by (the longest first)."""
    assert [c().slots for c in (MultiBankConfig, AppendOnlyConfig, TokenMergeConfig, SlotMemoryConfig)] == [96, 32, 32, 8]
    assert MultiBankConfig().slots == MultiBankConfig().build(E).slots


def test_bank_refuses_wrong_latents():
    with pytest.raises(ValueError, match="float32"):
        AppendOnlyBank(E).write(np.zeros(E, np.float64), 0)
    with pytest.raises(ValueError, match="n_slots >= 3"):
        MultiBank(E, n_slots=2)
