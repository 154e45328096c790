"""What a run evaluates: the plan, its canonical work items, the deterministic partition into shards.

Layout of a run directory ``runs/X``::

    run.json                       the plan (tasks, seeds, arms, rollout config) — shards must agree on it
    results/shard-<i>-of-<N>.jsonl one record per finished episode, appended durably (sim_eval.results)
    videos/<arm>/<task>/seed<S>-<success|failure>.mp4
    logs/                          embedded servers' and shard workers' output

Work items are ``(task, seed, arm)`` in a canonical order (tasks as given, seeds ascending, arms as given);
shard ``i`` of ``N`` takes items ``i, i + N, i + 2N, ...`` — a partition for every N (each item in exactly
one shard), balanced to within one item, and mixing tasks so shards finish together. A shard skips items
already recorded in *any* results file of the run directory, so ``--resume`` after a kill (of one shard or
of everything) neither loses nor redoes an episode, even with a different N.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from dynamem.atomic import write_text

from .results import read_results, read_run
from .rollout import ArmSpec, RolloutConfig

__all__ = ["DEFAULT_ENDPOINT", "PLAN_FILE", "EvalPlan", "ServeSpec", "parse_seeds", "parse_shard", "shard_file",
           "shard_items", "split_flags", "work_items", "write_or_check_plan"]

PLAN_FILE = "run.json"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class ServeSpec:
    """An embedded server: ``dynamem serve BACKBONE --name NAME --arg k=v ... FLAGS``."""

    backbone: str
    name: str | None = None
    args: Mapping[str, str] = field(default_factory=dict)
    flags: tuple[str, ...] = ()

    @property
    def policy(self) -> str:
        return self.name or self.backbone

    def to_json(self) -> dict:
        return {"backbone": self.backbone, "name": self.policy, "args": dict(self.args), "flags": list(self.flags)}


@dataclass(frozen=True)
class EvalPlan:
    """Everything that defines *what* a run evaluates (its identity) plus *where* to reach the servers.

    ``connect`` maps a policy name to the Zenoh endpoints its server listens on (``"*"``: any policy);
    it is not part of the identity, so shards on other machines may reach the same servers differently.
    ``max_retries`` (not part of the identity either): how many times an episode is run again from its start
    after an infrastructure failure (its server went away, stopped answering or refused it; sim_eval.shard).
    """

    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    arms: tuple[ArmSpec, ...]
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    namespace: str = "default"
    connect: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: {"*": (DEFAULT_ENDPOINT,)})
    timeout_s: float = 30.0
    max_retries: int = 2

    def __post_init__(self):
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if not self.tasks:
            raise ValueError("no tasks to evaluate: give --tasks")
        if not self.seeds:
            raise ValueError("no seeds: give --seeds or --episodes-per-task")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds must be distinct")
        names = [a.name for a in self.arms]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"arms must be a non-empty list of distinct names, got {names}")

    def identity(self) -> dict:
        return {"tasks": list(self.tasks), "seeds": list(self.seeds), "arms": [a.to_json() for a in self.arms],
                "rollout": self.rollout.to_json()}

    def to_json(self) -> dict:
        return {**self.identity(), "namespace": self.namespace,
                "connect": {k: list(v) for k, v in self.connect.items()}, "timeout_s": self.timeout_s,
                "max_retries": self.max_retries}

    @classmethod
    def from_json(cls, m: Mapping) -> EvalPlan:
        return cls(tasks=tuple(m["tasks"]), seeds=tuple(int(s) for s in m["seeds"]),
                   arms=tuple(ArmSpec.from_json(a) for a in m["arms"]),
                   rollout=RolloutConfig.from_json(m["rollout"]), namespace=str(m.get("namespace", "default")),
                   connect={k: tuple(v) for k, v in m.get("connect", {"*": [DEFAULT_ENDPOINT]}).items()},
                   timeout_s=float(m.get("timeout_s", 30.0)), max_retries=int(m.get("max_retries", 2)))

    def endpoints_for(self, policy: str) -> tuple[str, ...]:
        return tuple(self.connect.get(policy) or self.connect.get("*") or (DEFAULT_ENDPOINT,))


def parse_seeds(text: str | Sequence[int] | None, episodes: int | None = None) -> tuple[int, ...]:
    """``"100-109"``, ``"1,5,9"``, ``"100-104,200"`` or a list; ``episodes`` takes the first n.

    Without seeds, ``episodes`` n gives seeds ``0..n-1``.
    """
    if text is None or text == "":
        if not episodes:
            raise ValueError("give --seeds or --episodes-per-task")
        return tuple(range(int(episodes)))
    if isinstance(text, (list, tuple)):
        seeds = [int(s) for s in text]
    else:
        seeds = []
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError(f"seed range {part!r} is empty (end before start)")
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    if episodes is not None:
        if episodes > len(seeds):
            raise ValueError(f"--episodes-per-task {episodes} needs at least that many seeds; --seeds gives "
                             f"{len(seeds)}")
        seeds = seeds[: int(episodes)]
    return tuple(seeds)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` -> (i, N) with 0 <= i < N."""
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"--shard wants i/N (e.g. 0/2), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text}: need 0 <= i < N")
    return i, n


def work_items(plan: EvalPlan) -> list[tuple[str, int, str]]:
    """Every (task, seed, arm) of the plan, in the canonical order the partition is defined on."""
    return [(t, s, a.name) for t in plan.tasks for s in sorted(plan.seeds) for a in plan.arms]


def shard_items(items: Sequence, shard: int, num_shards: int) -> list:
    """Shard ``shard`` of ``num_shards``: items ``shard, shard + N, ...`` (a partition for every N)."""
    if num_shards < 1 or not 0 <= shard < num_shards:
        raise ValueError(f"shard {shard} of {num_shards}: need 0 <= shard < num_shards")
    return list(items[shard::num_shards])


def write_or_check_plan(run_dir: Path, plan: EvalPlan, resume: bool, shard: tuple[int, int] | None = None) -> None:
    """Write ``run.json``; an existing one must describe the same experiment (same identity), or, with
    ``resume``, the same experiment over a subset of the new seeds: the run is widened to the new seed list and
    its finished episodes are kept (a shard skips recorded items, whatever partition recorded them).

    Without ``resume``, finished episodes already in the directory are refused (in ``--shard i/N`` mode only
    that shard's own file counts, so shards of one run may share a directory).
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / PLAN_FILE
    if path.exists():
        old = json.loads(path.read_text())
        have = EvalPlan.from_json(old).identity()
        want = plan.identity()
        diff = sorted(k for k in have if have[k] != want[k])
        widening = diff == ["seeds"] and set(have["seeds"]) < set(want["seeds"])
        if widening and not resume:
            raise SystemExit(f"{path} holds a run over {len(have['seeds'])} of these {len(want['seeds'])} seeds; "
                             "pass --resume to widen it to the new seeds (finished episodes are kept)")
        if diff and not widening:
            hint = (" (a run's seeds can only grow: the new list must hold every seed it ran)"
                    if diff == ["seeds"] else "")
            raise SystemExit(f"{path} describes a different run (differs in {', '.join(diff)}){hint}; use a new "
                             "-o directory or the same flags")
        if shard is None:
            done = sum(1 for _ in read_run(run_dir))
        else:
            done = len(read_results(run_dir / "results" / shard_file(*shard)))
        if done and not resume:
            raise SystemExit(f"{run_dir} already holds {done} finished episodes; pass --resume to continue the "
                             "run (nothing is redone), or use a new -o directory")
    # (re)write atomically: the connect endpoints may change between a run and its resume
    write_text(path, json.dumps(plan.to_json(), indent=2))


def shard_file(shard: int, num_shards: int) -> str:
    """The results file name of shard ``shard`` of ``num_shards``."""
    return f"shard-{shard}-of-{num_shards}.jsonl"


def split_flags(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """``"--memory dynamem"`` or a list of such strings -> argv words (shell quoting rules)."""
    if not text:
        return ()
    if isinstance(text, str):
        return tuple(shlex.split(text))
    out: list[str] = []
    for t in text:
        out.extend(shlex.split(t))
    return tuple(out)
