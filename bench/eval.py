"""Evaluation throughput (1 shard vs 2 shards), the serving share of a step, and how often the sim waits for the
server, sync vs async broker. Prints one JSON object.

    .venv/bin/python bench/eval.py [--episodes 4] [--image-size 128] [--memory dynamem|none] [--wait-steps 200]

Every figure comes from real `dynamem eval` invocations (embedded `dynamem serve` processes, peer-mode Zenoh on
loopback, worker processes with PolicyClient + ActionChunkBroker, real robosuite envs at ``--image-size``, one
agentview camera, ``--memory`` on the server: DynaMem by default) and the episodes' own records:

- throughput runs: ``--serve scripted`` over PickPlace and PressButtonN (n_presses=1), ``--episodes`` seeds
  each, with 1 and 2 shards;
- sim-wait runs: ``--serve noop --serve-arg chunk_len=10``, one PickPlace episode of ``--wait-steps`` steps,
  ``--replan 5``, once with ``--lead 0`` (sync) and once with ``--lead 2`` (async: the next chunk is asked for
  two steps before it is due, while the current one executes).

Keys:
- ``episodes_per_hour_1shard`` / ``_2shards``: steady state, from the episodes' own wall times (per shard:
  episodes / summed episode wall time; 2 shards: total episodes over the slowest shard's summed time) —
  excludes process start-up and env construction, which a long run amortises;
- ``..._incl_startup``: episodes over the whole invocation's wall time;
- ``shard_scaling``: episodes_per_hour_2shards / episodes_per_hour_1shard (same run, same machine);
- ``serving_share_of_step``: of the per-step wall time (policy call + env step), the fraction spent in the
  client -> server -> client path (client-measured act round trips), 1-shard throughput run (the scripted
  expert's chunks are 1 action long, so it asks every step: the worst case); ``..._2shards`` too;
- ``rtt_ms_mean``, ``server_total_ms_mean``, ``env_ms_per_step``, ``policy_ms_per_step``: where a step goes;
- ``sim_wait_share``: the share of steps on which the sim waited for the server, throughput run (every step
  there: chunks of 1); ``sim_wait_share_sync`` / ``_async``: the sim-wait runs (the first chunk of an episode
  is always waited for, so async cannot go below 1 / wait_steps); ``sim_wait_ms_per_step_{sync,async}``: the
  time the sim spent waiting, per step; ``sim_wait_time_share_{sync,async}``: that time over the step time;
  ``serving_share_of_step_{sync,async}``: the round trips over the step time in those runs (async: the round
  trips overlap env steps, so this is not time the sim lost);
- ``targets``: ``serving_share_of_step`` <= 0.05 and ``sim_wait_share_async`` <= 0.02.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _records(run: Path) -> list[dict]:
    out = []
    for p in sorted((run / "results").glob("*.jsonl")):
        out += [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
    return out


def _eval(out: Path, args, serve: list[str], work: list[str], shards: int = 1) -> tuple[list[dict], float]:
    cmd = [sys.executable, "-m", "dynamem.cli", "eval", *serve, "--image-size", str(args.image_size),
           "--cameras", "agentview", "--video", "none", "--shards", str(shards), "--progress", "none",
           "--namespace", f"bench{os.getpid()}{out.name}", *work, "-o", str(out)]
    if args.memory != "none":
        cmd += ["--serve-flags", f"--memory {args.memory}"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "LP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False, timeout=1800)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    return _records(out), wall


def _run(shards: int, out: Path, args) -> tuple[list[dict], float]:
    return _eval(out, args, ["--serve", "scripted", "--policy", "scripted"],
                 ["--tasks", "PickPlace,PressButtonN", "--seeds", f"100-{99 + args.episodes}",
                  "--task-option", "PressButtonN.n_presses=1"], shards)


def _steady_eph(recs: list[dict]) -> float:
    per_shard: dict[str, float] = {}
    for r in recs:
        per_shard[r["shard"]] = per_shard.get(r["shard"], 0.0) + r["wall_s"]
    return 3600.0 * len(recs) / max(per_shard.values())


def _serving_share(recs: list[dict]) -> float:
    serving = sum(r["server"]["serving_s"] for r in recs)
    step = sum(r["steps"] * (r["env_ms_per_step"] + r["policy_ms_per_step"]) / 1e3 for r in recs)
    return serving / step


def _step_ms(r: dict) -> float:
    return r["env_ms_per_step"] + r["policy_ms_per_step"]


def _sim_wait(args, tmp: Path) -> dict:
    """Sync vs async broker through `dynamem eval` against an embedded noop server (chunks of 10)."""
    out: dict = {}
    for tag, lead in (("sync", 0), ("async", 2)):
        recs, _ = _eval(tmp / f"wait-{tag}", args, ["--serve", "noop", "--serve-arg", "chunk_len=10", "--policy",
                                                     "noop"],
                        ["--tasks", "PickPlace", "--seeds", "100", "--horizon", str(args.wait_steps),
                         "--replan", "5", "--lead", str(lead)])
        (r,) = recs
        out[f"sim_wait_share_{tag}"] = r["sim_wait_share"]
        out[f"sim_wait_ms_per_step_{tag}"] = r["sim_wait_ms_per_step"]
        out[f"sim_wait_time_share_{tag}"] = round(r["sim_wait_ms_per_step"] / _step_ms(r), 4)
        out[f"serving_share_of_step_{tag}"] = round(_serving_share([r]), 4)
        out[f"env_ms_per_step_{tag}"] = r["env_ms_per_step"]
        out[f"rtt_ms_mean_{tag}"] = r["server"]["rtt_ms"]
        out["sim_wait_steps"] = r["steps"]
        if r.get("memory", {}).get("steps_seen") != r.get("memory", {}).get("step", -2) + 1:
            raise SystemExit(f"{tag}: the server's memory did not see every step once: {r.get('memory')}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4, help="seeds per task (2 tasks)")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--memory", default="dynamem", help="server memory middleware (dynamem, none, ...)")
    ap.add_argument("--wait-steps", type=int, default=200, help="steps of the sim-wait episodes")
    ap.add_argument("--only-wait", action="store_true", help="only the sync vs async sim-wait loop")
    args = ap.parse_args()
    load = list(os.getloadavg())
    with tempfile.TemporaryDirectory(prefix="dynamem-bench-eval-") as tmp:
        wait = _sim_wait(args, Path(tmp))
        if args.only_wait:
            print(json.dumps({**wait, "memory": args.memory, "image_size": args.image_size, "load_avg": load,
                              "targets": {"sim_wait_share_async<=0.02": wait["sim_wait_share_async"] <= 0.02}}))
            return 0
        r1, w1 = _run(1, Path(tmp) / "s1", args)
        r2, w2 = _run(2, Path(tmp) / "s2", args)
    n = len(r1)
    e1, e2 = _steady_eph(r1), _steady_eph(r2)
    out = {
        "episodes_per_hour_1shard": round(e1, 1),
        "episodes_per_hour_2shards": round(e2, 1),
        "shard_scaling": round(e2 / e1, 3),
        "serving_share_of_step": round(_serving_share(r1), 4),
        "serving_share_of_step_2shards": round(_serving_share(r2), 4),
        "episodes_per_hour_1shard_incl_startup": round(3600.0 * n / w1, 1),
        "episodes_per_hour_2shards_incl_startup": round(3600.0 * len(r2) / w2, 1),
        "rtt_ms_mean": round(float(np.mean([r["server"]["rtt_ms"] for r in r1])), 3),
        "server_total_ms_mean": round(float(np.mean([r["server"]["total_ms"] for r in r1])), 3),
        "env_ms_per_step": round(float(np.mean([r["env_ms_per_step"] for r in r1])), 2),
        "policy_ms_per_step": round(float(np.mean([r["policy_ms_per_step"] for r in r1])), 3),
        "episodes": n, "success_rate_1shard": float(np.mean([r["success"] for r in r1])),
        "image_size": args.image_size, "memory": args.memory, "cpus": os.cpu_count(),
        "sim_wait_share": round(float(np.mean([r["sim_wait_share"] for r in r1])), 4), **wait,
        "load_avg_start": load, "load_avg_end": list(os.getloadavg()),
    }
    out["targets"] = {"serving_share_of_step<=0.05": out["serving_share_of_step"] <= 0.05,
                      "sim_wait_share_async<=0.02": out["sim_wait_share_async"] <= 0.02}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
