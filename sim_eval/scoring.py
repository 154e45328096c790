"""One scorer for every task: CSR / TSR from ordered stage predicates (RoboMemArena rule).

Rule (docs/sim_eval.md): stages are checked strictly in order, each from when the previous one completed.
Concretely, stage ``k`` completes at the first step ``t`` at which its predicate holds and ``t`` is *later*
than the completion step of stage ``k - 1`` (stage 0 may complete at any step). A predicate that held
before its turn does not count. An episode ends at the first step where either every stage is complete
or the fail predicate holds; nothing after that step counts (a live ``TaskEnv`` terminates there, and the
recorded-sequence scorer cuts there too, so both give the same answer). A stage that completes at the
very step the fail predicate first holds still counts (and if it was the last stage, the episode succeeded).

- CSR (checkpoint success rate) = 100 x completed stages / total stages, averaged over episodes.
- TSR (task success rate) = % of episodes that completed every stage without failing.

The same :class:`StageTracker` runs inside ``TaskEnv.step`` (live) and in :func:`score_flags` (recorded
per-step flag matrices, e.g. the ``stage_flags`` / ``fail`` datasets of a demo file), so the two paths
cannot drift apart. :func:`score_progress` scores a recorded per-step *progress* sequence (the
``info["stage"]`` counter) for files that did not keep the raw flags.

Numpy only: importable without robosuite.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "EpisodeScore",
    "StageTracker",
    "aggregate",
    "score_flags",
    "score_progress",
]


@dataclass(frozen=True)
class EpisodeScore:
    """Outcome of one episode.

    ``completion_steps[k]`` is the step index at which stage ``k`` completed (only completed stages are
    listed, so ``len(completion_steps) == completed``); ``fail_step`` is the step of the first fail or None.
    """

    num_stages: int
    completed: int
    completion_steps: tuple[int, ...]
    failed: bool
    fail_step: int | None = None

    @property
    def success(self) -> bool:
        return self.completed == self.num_stages and not self.failed

    @property
    def csr(self) -> float:
        """Per-episode checkpoint score in [0, 100]."""
        return 100.0 * self.completed / self.num_stages if self.num_stages else 0.0


class StageTracker:
    """Incremental strict-order scorer; feed it one step at a time.

    >>> tr = StageTracker(2)
    >>> tr.update([False, True], fail=False)  # stage 1 out of turn: ignored
    0
    >>> tr.update([True, True], fail=False)   # stage 0 completes; stage 1 must wait for a later step
    1
    >>> tr.update([False, True], fail=False)
    1
    >>> tr.done, tr.score().success
    (True, True)
    """

    def __init__(self, num_stages: int):
        if num_stages < 1:
            raise ValueError(f"num_stages must be >= 1, got {num_stages}")
        self.num_stages = int(num_stages)
        self.reset()

    def reset(self) -> None:
        self.step = 0
        self.completion_steps: list[int] = []
        self.failed = False
        self.fail_step: int | None = None

    @property
    def completed(self) -> int:
        return len(self.completion_steps)

    @property
    def done(self) -> bool:
        """True once the episode is over for scoring purposes (all stages done, or failed)."""
        return self.failed or self.completed == self.num_stages

    def update(self, flags: Sequence[bool], fail: bool) -> int:
        """Consume the predicates of one step; returns how many stages completed at this step (0 or 1).

        ``flags`` is the (num_stages,) vector of stage predicates evaluated at this step. Once the tracker is
        ``done`` further steps change nothing (the episode is over).
        """
        if len(flags) != self.num_stages:
            raise ValueError(f"expected {self.num_stages} stage flags, got {len(flags)}")
        t = self.step
        self.step += 1
        if self.done:
            return 0
        newly = 0
        k = self.completed
        # Strictly later than the previous completion: at most one stage per step.
        if bool(flags[k]) and (k == 0 or t > self.completion_steps[-1]):
            self.completion_steps.append(t)
            newly = 1
        if fail and self.completed != self.num_stages:
            self.failed = True
            self.fail_step = t
        return newly

    def score(self) -> EpisodeScore:
        return EpisodeScore(
            num_stages=self.num_stages,
            completed=self.completed,
            completion_steps=tuple(self.completion_steps),
            failed=self.failed,
            fail_step=self.fail_step,
        )


def score_flags(stage_flags: np.ndarray, fail: np.ndarray | None = None) -> EpisodeScore:
    """Score one recorded episode from its per-step predicates.

    Args:
        stage_flags: (T, K) bool — stage predicate ``k`` evaluated at step ``t``.
        fail: (T,) bool — the fail predicate per step (None: never failed).
    """
    flags = np.asarray(stage_flags, dtype=bool)
    if flags.ndim != 2:
        raise ValueError(f"stage_flags must be (T, K), got shape {flags.shape}")
    fails = np.zeros(len(flags), dtype=bool) if fail is None else np.asarray(fail, dtype=bool).reshape(-1)
    if len(fails) != len(flags):
        raise ValueError(f"fail has {len(fails)} steps but stage_flags has {len(flags)}")
    tracker = StageTracker(flags.shape[1])
    for row, f in zip(flags, fails):
        tracker.update(row, bool(f))
        if tracker.done:
            break
    return tracker.score()


def score_progress(progress: np.ndarray, num_stages: int, fail: np.ndarray | None = None) -> EpisodeScore:
    """Score a recorded per-step progress counter (``info["stage"]``: stages completed so far, (T,) int).

    The counter may only grow by at most one per step; anything else means it was not produced by the
    strict-order rule and is refused rather than silently re-interpreted.
    """
    prog = np.asarray(progress).astype(int).reshape(-1)
    if len(prog) and (prog.min() < 0 or prog.max() > num_stages):
        raise ValueError(f"progress values must lie in [0, {num_stages}], got [{prog.min()}, {prog.max()}]")
    jumps = np.diff(np.concatenate([[0], prog]))
    if np.any(jumps < 0) or np.any(jumps > 1):
        raise ValueError("progress must be non-decreasing and grow by at most 1 per step (strict order)")
    flags = np.zeros((len(prog), num_stages), dtype=bool)
    for t in np.nonzero(jumps == 1)[0]:
        flags[t, prog[t] - 1] = True
    return score_flags(flags, fail)


def aggregate(scores: Iterable[EpisodeScore]) -> dict[str, float]:
    """Mean CSR and TSR (both in %) over episodes, plus the episode count ``n``."""
    scores = list(scores)
    if not scores:
        return {"n": 0, "csr": float("nan"), "tsr": float("nan")}
    return {
        "n": len(scores),
        "csr": float(np.mean([s.csr for s in scores])),
        "tsr": 100.0 * float(np.mean([s.success for s in scores])),
    }
