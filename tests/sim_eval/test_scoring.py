"""The shared scorer on hand-built stage sequences (strict order, from the previous completion)."""

import numpy as np
import pytest
from dynamem.sim_eval.scoring import StageTracker, aggregate, score_flags, score_progress


def F(*rows):
    return np.array(rows, dtype=bool)


def test_in_order_completion():
    s = score_flags(F([1, 0, 0], [0, 1, 0], [0, 0, 1]))
    assert s.completed == 3 and s.success and s.completion_steps == (0, 1, 2) and s.csr == 100.0


def test_out_of_order_predicate_does_not_count():
    # stage 2 holds first, then stage 0, then stage 1: stage 2 must hold again after stage 1
    s = score_flags(F([0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 0]))
    assert s.completed == 2 and not s.success
    assert s.csr == pytest.approx(200 / 3)


def test_each_stage_checked_from_previous_completion_not_same_step():
    # everything true at once: one stage per step (strictly after the previous completion)
    s = score_flags(F([1, 1, 1], [1, 1, 1], [1, 1, 1]))
    assert s.completion_steps == (0, 1, 2)
    s2 = score_flags(F([1, 1, 1]))
    assert s2.completed == 1


def test_predicate_that_held_only_before_its_turn_is_ignored():
    s = score_flags(F([0, 1], [0, 1], [1, 0], [0, 0]))
    assert s.completed == 1


def test_fail_stops_scoring_and_blocks_tsr():
    flags = F([1, 0], [0, 0], [0, 1])
    s = score_flags(flags, fail=[0, 1, 0])
    assert s.failed and s.fail_step == 1 and s.completed == 1 and not s.success


def test_fail_after_success_is_ignored():
    s = score_flags(F([1, 0], [0, 1], [0, 0]), fail=[0, 0, 1])
    assert s.success and not s.failed


def test_fail_without_any_stage():
    s = score_flags(F([0, 0], [0, 0]), fail=[0, 1])
    assert s.failed and s.completed == 0 and s.csr == 0.0


def test_progress_sequence_matches_flags():
    flags = F([0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0], [0, 0, 1])
    tr = StageTracker(3)
    prog = []
    for row in flags:
        tr.update(row, False)
        prog.append(tr.completed)
    assert score_progress(np.array(prog), 3) == score_flags(flags)


def test_progress_refuses_jumps():
    with pytest.raises(ValueError, match="at most 1"):
        score_progress(np.array([0, 2]), 3)
    with pytest.raises(ValueError, match="non-decreasing"):
        score_progress(np.array([1, 0]), 3)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(T, K\)"):
        score_flags(np.zeros(4, dtype=bool))
    with pytest.raises(ValueError, match="steps"):
        score_flags(np.zeros((4, 2), dtype=bool), fail=np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="expected 2"):
        StageTracker(2).update([True], False)


def test_aggregate_csr_tsr():
    a = score_flags(F([1, 0], [0, 1]))  # 100, success
    b = score_flags(F([1, 0], [0, 0]))  # 50
    c = score_flags(F([1, 0], [0, 1]), fail=[1, 0])  # failed at step 0 after stage 0 -> 50, no success
    agg = aggregate([a, b, c])
    assert agg["n"] == 3
    assert agg["csr"] == pytest.approx((100 + 50 + 50) / 3)
    assert agg["tsr"] == pytest.approx(100 / 3)
    assert np.isnan(aggregate([])["tsr"])


def _reference(flags, fail):
    """Direct transcription of the rule: stage k = first t after stage k-1's step with flags[t, k]."""
    T, K = flags.shape
    fail_t = next((t for t in range(T) if fail[t]), T)
    steps, prev = [], -1
    for k in range(K):
        t = next((t for t in range(prev + 1, T) if flags[t, k]), None)
        if t is None or t > fail_t:
            break
        steps.append(t)
        prev = t
    # a stage completing at the fail step still counts; a fail after the last stage is ignored
    failed = fail_t < T and not (len(steps) == K and steps[-1] <= fail_t)
    return tuple(steps), failed


try:
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from hypothesis.extra.numpy import arrays
except ImportError:  # pragma: no cover - hypothesis is in the dev extra
    given = None

if given is not None:

    @settings(max_examples=300, deadline=None)
    @given(st.integers(1, 5).flatmap(lambda k: st.tuples(
        arrays(bool, st.tuples(st.integers(1, 25), st.just(k))), st.data())))
    def test_scorer_matches_reference_rule(args):
        flags, data = args
        fail = data.draw(arrays(bool, (flags.shape[0],)))
        s = score_flags(flags, fail)
        steps, failed = _reference(flags, fail)
        assert s.completion_steps == steps
        assert s.failed == failed
