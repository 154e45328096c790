"""The terminal summary of a run: means per (arm, task) over its recorded episodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

__all__ = ["format_summary", "summarize"]


def summarize(records: Sequence[Mapping]) -> dict:
    """{arm: {task: {n, csr, tsr, steps, wall_s, rtt_ms, sim_wait_share, retries, retried}}} means over episodes
    (``sim_wait_share``: the share of steps on which the sim waited for the server; ``retries``: failed attempts
    in all, ``retried``: episodes that needed any; infrastructure failures, sim_eval.shard)."""
    import numpy as np

    out: dict[str, dict[str, dict]] = {}
    for r in records:
        out.setdefault(r["arm"], {}).setdefault(r["task"], []).append(r)
    res: dict[str, dict[str, dict]] = {}
    for arm, tasks in out.items():
        res[arm] = {}
        for task, rs in tasks.items():
            rtts = [r["server"]["rtt_ms"] for r in rs if r.get("server", {}).get("rtt_ms") is not None]
            waits = [r["sim_wait_share"] for r in rs if r.get("sim_wait_share") is not None]
            res[arm][task] = {"n": len(rs), "csr": float(np.mean([r["csr"] for r in rs])),
                              "tsr": float(np.mean([r["tsr"] for r in rs])),
                              "steps": float(np.mean([r["steps"] for r in rs])),
                              "wall_s": float(np.sum([r["wall_s"] for r in rs])),
                              "rtt_ms": float(np.mean(rtts)) if rtts else None,
                              "sim_wait_share": float(np.mean(waits)) if waits else None,
                              "retries": int(sum(int(r.get("retries") or 0) for r in rs)),
                              "retried": int(sum(1 for r in rs if r.get("retries")))}
    return res


def format_summary(summary: Mapping, wall_s: float | None = None, num_shards: int | None = None) -> str:
    lines = ["", f"{'arm':<14} {'task':<14} {'n':>3} {'CSR %':>7} {'TSR %':>7} {'steps':>7} {'rtt ms':>7} {'wait %':>7}"]
    n_total = retries = retried = 0
    for arm in summary:
        for task, s in summary[arm].items():
            n_total += s["n"]
            retries += s.get("retries", 0)
            retried += s.get("retried", 0)
            rtt = f"{s['rtt_ms']:.2f}" if s["rtt_ms"] is not None else "-"
            wait = f"{100 * s['sim_wait_share']:.1f}" if s.get("sim_wait_share") is not None else "-"
            lines.append(f"{arm:<14} {task:<14} {s['n']:>3} {s['csr']:>7.1f} {s['tsr']:>7.1f} "
                         f"{s['steps']:>7.1f} {rtt:>7} {wait:>7}")
    if retries:
        lines.append(f"{retried} episode(s) retried after infrastructure failures ({retries} failed attempt(s) in "
                     "all: a server died, stopped answering or drained; not policy failures; logs/errors-*.jsonl)")
    if wall_s is not None:
        lines.append(f"{n_total} episodes recorded; this invocation took {wall_s:.1f} s"
                     + (f" with {num_shards} shard(s)" if num_shards else ""))
    return "\n".join(lines)
