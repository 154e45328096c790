"""Cost growth with concurrent episodes: p50/p99 act latency with 1, 4, 16, 64 episodes. Prints one JSON object.

    .venv/bin/python bench/scale.py [--duration 5] [--period-ms 50] [--procs 2] [--quick]

One ``dynamem serve noop`` process (default batching: 4 workers, max_batch 16). The episodes are driven the
way a vectorised rollout worker drives them: ``--procs`` client processes (fewer when there are fewer
episodes), each with ONE Zenoh session shared by its episodes, each episode its own ``PolicyClient`` (begin /
act / end) on its own thread, asking for a chunk every ``--period-ms`` (a sim that executes ``replan`` steps
between requests; the phase of each episode is random) with a 10 KB observation (two 40x40 images + state).
Latency is the client-measured round trip of each act, over ``--duration`` seconds after every episode has
begun and warmed up, and at least long enough for ``--min-acts`` acts (capped at 40 s): a p99 over ~100 acts
is one outlier on a shared machine.

Keys: ``p50_ms_<n>`` / ``p99_ms_<n>`` / ``acts_<n>`` for n in 1, 4, 16, 64; ``p99_ratio_64`` = p99 at 64
episodes / p99 at 1 episode (target <= 3); ``load_avg_*`` (this machine is shared: read the figures with it).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np


def make_obs() -> dict:
    rng = np.random.default_rng(0)
    return {"observation/image": rng.integers(0, 255, (40, 40, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (40, 40, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": "pick up the block"}


def run_load(endpoint: str, namespace: str, name: str, episodes: int, start_at: float, duration: float,
             period_s: float) -> None:
    """One client process: ``episodes`` PolicyClients on one shared Zenoh session, one thread each."""
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions, open_session

    session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
    obs = make_obs()
    lat: list[list[float]] = [[] for _ in range(episodes)]
    errors: list[str] = []

    def episode(i: int) -> None:
        rng = np.random.default_rng(os.getpid() * 1000 + i)
        try:
            c = PolicyClient(name, namespace=namespace, session=session, timeout_s=30)
            c.begin()
            for _ in range(3):
                c.act(obs)
            wait = start_at + float(rng.uniform(0, period_s)) - time.time()
            if wait > 0:
                time.sleep(wait)
            end = start_at + duration
            nxt = time.perf_counter()
            while time.time() < end:
                t = time.perf_counter()
                c.act(obs)
                lat[i].append((time.perf_counter() - t) * 1e3)
                nxt += period_s
                pause = nxt - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)                  # the sim executes the chunk
                else:
                    nxt = time.perf_counter()
            c.end()
        except Exception as exc:  # noqa: BLE001 - reported to the parent
            errors.append(f"{type(exc).__name__}: {exc}")

    threads = [threading.Thread(target=episode, args=(i,), daemon=True) for i in range(episodes)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=max(0.0, start_at + duration + 60 - time.time()))
    session.close()
    print(json.dumps({"lat": [x for li in lat for x in li], "errors": errors}), flush=True)


def measure(target: tuple[str, str, str], n: int, procs: int, duration: float, period_s: float) -> dict:
    procs = max(1, min(procs, n))
    per = [n // procs + (1 if i < n % procs else 0) for i in range(procs)]
    start_at = time.time() + 3.0 + 0.1 * n
    cmd = [sys.executable, __file__, "--role", "load", "--target", ",".join(target), "--start-at", str(start_at),
           "--duration", str(duration), "--period-ms", str(period_s * 1e3)]
    ps = [subprocess.Popen([*cmd, "--episodes", str(e)], stdout=subprocess.PIPE, text=True) for e in per]
    lat: list[float] = []
    errors: list[str] = []
    for p in ps:
        out, _ = p.communicate(timeout=start_at + duration + 120 - time.time())
        res = json.loads(out.strip().splitlines()[-1])
        lat += res["lat"]
        errors += res["errors"]
    if errors:
        raise SystemExit(f"{n} episodes: {len(errors)} failed: {errors[:3]}")
    a = np.asarray(lat)
    return {f"p50_ms_{n}": round(float(np.median(a)), 3), f"p99_ms_{n}": round(float(np.percentile(a, 99)), 3),
            f"acts_{n}": int(a.size), f"client_procs_{n}": procs}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=("bench", "load"), default="bench")
    ap.add_argument("--target")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--start-at", type=float)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--period-ms", type=float, default=50.0)
    ap.add_argument("--min-acts", type=int, default=500, help="acts per point at least (longer for few episodes)")
    ap.add_argument("--procs", type=int, default=2, help="client processes (each a vectorised rollout worker)")
    ap.add_argument("--quick", action="store_true", help="2 s per point, >= 100 acts")
    a = ap.parse_args()
    if a.role == "load":
        endpoint, ns, name = a.target.split(",")
        run_load(endpoint, ns, name, a.episodes, a.start_at, a.duration, a.period_ms / 1e3)
        return 0

    from dynamem.client.launch import ServerProcess

    duration = 2.0 if a.quick else a.duration
    if a.quick:
        a.min_acts = 100
    out: dict = {"load_avg_start": list(os.getloadavg()), "period_ms": a.period_ms, "backbone": "noop"}
    with ServerProcess("noop") as sp:
        for n in (1, 4, 16, 64):
            d = min(40.0, max(duration, a.min_acts * a.period_ms / 1e3 / n))
            out.update(measure((sp.endpoint, sp.namespace, sp.name), n, a.procs, d, a.period_ms / 1e3))
            out[f"duration_s_{n}"] = round(d, 1)
    out["p99_ratio_64"] = round(out["p99_ms_64"] / out["p99_ms_1"], 3)
    out["targets"] = {"p99_ratio_64<=3": out["p99_ratio_64"] <= 3.0}
    out["load_avg_end"] = list(os.getloadavg())
    out["cpus"] = os.cpu_count()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
