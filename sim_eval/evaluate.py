"""``dynamem eval --shards N``: the whole run — embedded servers, N shard workers, the summary.

The parts live in modules with one job each:

- :mod:`~dynamem.sim_eval.plan` — the plan (``run.json``), work items, the partition into shards;
- :mod:`~dynamem.sim_eval.shard` — one shard worker (thin clients: PolicyClient + ActionChunkBroker);
- :mod:`~dynamem.sim_eval.supervise` — the parent's side of the workers (start, follow, stop);
- :mod:`~dynamem.sim_eval.embedded` — embedded ``dynamem serve`` subprocesses for ``--serve BACKBONE``;
- :mod:`~dynamem.sim_eval.summary` — the table printed at the end.

This module composes them (:func:`run_eval`) and re-exports their public names.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

from dynamem.lifetime import sigterm_exits

from .embedded import EmbeddedServer, free_port
from .plan import (
    DEFAULT_ENDPOINT,
    PLAN_FILE,
    EvalPlan,
    ServeSpec,
    parse_seeds,
    parse_shard,
    shard_file,
    shard_items,
    split_flags,
    work_items,
    write_or_check_plan,
)
from .results import episode_key, read_run
from .shard import ServerUnreachable, run_shard
from .summary import format_summary, summarize
from .supervise import Supervisor

__all__ = [
    "DEFAULT_ENDPOINT",
    "PLAN_FILE",
    "EmbeddedServer",
    "EvalPlan",
    "ServeSpec",
    "ServerUnreachable",
    "format_summary",
    "free_port",
    "parse_seeds",
    "parse_shard",
    "run_eval",
    "run_shard",
    "shard_file",
    "shard_items",
    "split_flags",
    "start_embedded",
    "summarize",
    "work_items",
    "write_or_check_plan",
]


def start_embedded(plan: EvalPlan, serve: Sequence[ServeSpec], run_dir: Path,
                   servers: list[EmbeddedServer]) -> EvalPlan:
    """Start one embedded server per spec (appended to ``servers`` as they start, so the caller stops even
    a half-started set), wait until each is discoverable, and return the plan with their endpoints."""
    connect = dict(plan.connect)
    for spec in serve:
        s = EmbeddedServer(spec, plan.namespace, run_dir / "logs" / f"server-{spec.policy}.log")
        servers.append(s)
        connect[spec.policy] = (s.endpoint,)
    for s in servers:
        s.wait_ready()
        print(f"embedded server {s.spec.policy!r} ({s.spec.backbone}) on {s.endpoint}", flush=True)
    missing = sorted({a.policy for a in plan.arms} - {s.policy for s in serve})
    if missing and "*" not in plan.connect:
        raise SystemExit(f"arms use policies {missing} that no --serve starts and no --connect reaches")
    return EvalPlan(plan.tasks, plan.seeds, plan.arms, plan.rollout, plan.namespace, connect, plan.timeout_s,
                    plan.max_retries)


def _missing(plan: EvalPlan, records: list[dict]) -> int:
    items = {(a, t, s) for t, s, a in work_items(plan)}
    return len(items) - len({episode_key(r) for r in records} & items)


def run_eval(plan: EvalPlan, run_dir: str | Path, num_shards: int, *, serve: Sequence[ServeSpec] = (),
             resume: bool = False, progress: bool = True) -> int:
    """Start the embedded servers (if any), N shard workers, follow them, print the summary. Exit code."""
    run_dir = Path(run_dir)
    servers: list[EmbeddedServer] = []
    sup: Supervisor | None = None
    t0 = time.perf_counter()
    with sigterm_exits():
        try:
            if serve:
                plan = start_embedded(plan, serve, run_dir, servers)
            write_or_check_plan(run_dir, plan, resume)
            done = len(work_items(plan)) - _missing(plan, [r for _, r in read_run(run_dir)])
            sup = Supervisor(run_dir / PLAN_FILE, run_dir, num_shards)
            sup.start()
            sup.follow(total=len(work_items(plan)), done=done, progress=progress)
        finally:
            if sup is not None:
                sup.stop()
            for s in servers:
                s.stop()
    records = [r for _, r in read_run(run_dir)]
    if records or not sup.fatal:
        print(format_summary(summarize(records), wall_s=time.perf_counter() - t0, num_shards=num_shards))
    missing = _missing(plan, records)
    if missing and not sup.fatal:
        print(f"{missing} episode(s) of the plan are not recorded; rerun with --resume to finish them",
              file=sys.stderr)
    return 1 if (sup.errors or sup.fatal or missing) else 0
