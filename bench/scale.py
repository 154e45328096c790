"""Cost growth with concurrent episodes (issue 12): act latency at 1, 4, 16, 64 episodes, server RSS over 10k
episodes. Prints one JSON object.

    .venv/bin/python bench/scale.py [--duration 5] [--period-ms 50] [--procs 2] [--quick]

Latency. A ``dynamem serve`` process on 127.0.0.1; the episodes are driven the way a vectorised rollout worker
drives them: ``--procs`` client processes (fewer when there are fewer episodes), each with ONE Zenoh session
shared by its episodes, each episode its own ``PolicyClient`` (begin / act / end) on its own thread, asking for a
chunk every ``--period-ms`` (a sim that executes ``replan`` steps between requests; the phase of each episode is
random) with a 10 KB observation (two 40x40 images + state). Every client process begins and warms up all its
episodes, says so, and the clock starts once all of them have (on two busy cores 64 interpreters take many
seconds to start). Latency is the client-measured round trip of each act over ``--duration`` seconds, and at
least long enough for ``--min-acts`` acts (capped at 40 s): a p99 over ~100 acts is one outlier on a shared
machine. Two backbones, each its own server:

- ``noop`` (default batching: 4 workers, max_batch 16): the serving path alone. Keys ``p50_ms_<n>``,
  ``p99_ms_<n>``, ``acts_<n>`` for n in 1, 4, 16, 64; ``p99_ratio_64`` = p99 at 64 / p99 at 1 (target <= 3).
- ``mlp`` 24 layers x 512 (the compute-bound backbone of bench/serving.py: one intra-op thread per worker, 2
  workers, max_batch 16, 5 ms window): ``compute_p50_ms_<n>``, ``compute_p99_ms_<n>``, ``compute_p99_ratio_64``.
  Here more episodes mean bigger batches, so the p99 at 64 includes one batched backbone call of up to 16
  observations (read it against ``compute_mean_batch_<n>``), not only the serving path.

For each point also (where the growth is): ``server_p99_ms_<n>`` (the server's receipt-to-reply time, the
reply's ``timing.total_ms``: from Zenoh's callback putting the query on the server's act inbox to handing Zenoh
the reply, so the wait in that inbox behind other queries is in it), ``queue_p99_ms_<n>`` (its ``queue_ms``:
waiting for an act thread, a batch and a worker), ``outside_server_p99_ms_<n>`` (p99 of round trip minus server
time: codec, Zenoh both ways, wake-ups, the GIL among a client's ``n / procs`` threads),
``mean_batch_<n>``, ``served_vs_offered_<n>`` (acts served / the ``n * 1000 / period_ms`` per second the
episodes ask for: well below 1 the server or the machine is past its capacity, and the p99 is a queue that grows
with the run's length), ``server_cpu_ms_per_act_<n>`` and ``server_cores_<n>`` (the server process's CPU time,
``/proc/PID/stat``, per act and per wall second: one Python process runs every request's decode, validation and
reply under one GIL). The 1-episode baseline runs first and again last and its figures pool both runs
(``p99_ms_1_first`` / ``p99_ms_1_last``: each alone), so load that comes and goes on the machine falls on the
baseline as on the rest.

``bare_*`` (1 and 64 episodes): the same clients (threads, shared sessions, period) against the Zenoh floor of
bench/serving.py (a queryable whose callback only enqueues, one thread replying 400 bytes; the request our act
request's bytes): ``p99_vs_bare_64`` = our p99 at 64 / the floor's at 64 says how much of the tail is ours.

``*_64_per_process`` (noop only): the same 64 episodes, one client process (and Zenoh session) each, the other
way the issue asks about. On a 2-core machine 64 Python processes mostly measure the CPU scheduler (64 runnable
interpreters with their Zenoh runtimes fight for 2 cores, each wake-up waits for a time slice), not the server;
read it with ``load_avg_*`` and against the vectorised figure, and rerun it on a machine with cores to spare.

Server RSS. ``dynamem serve builtin`` with ``--memory dynamem`` (DynaMem on: per-episode detector and bank) and
without; one client in this process runs up to ``--rss-episodes`` episodes (begin, ``--rss-acts`` acts with a
gripper flip halfway, so anchors fire and the bank is written, end), at most ``--rss-cap-s`` seconds per server,
and samples the server's VmRSS (``/proc``) at start, every ``--rss-every`` episodes and at the end.
``rss_mb_start`` / ``rss_mb_end`` / ``rss_growth_mb_per_1k_episodes`` / ``rss_episodes``: DynaMem on;
``*_memory_off``: off; ``rss_series``: ``[[episodes, MB], ...]`` for each. The growth is the least-squares slope
of the samples after the first ``--rss-every`` episodes (warm-up: allocator pools, Zenoh buffers, lazy imports);
the target is bench/soak.py's (<= 5 MB per 1k DynaMem episodes).

``targets``: the bounds; ``meets_targets``: whether each holds in this run. ``load_avg_start`` / ``load_avg_end``:
this machine is shared; read the figures with them. ``--quick`` (< 2 min): 2 s per point and >= 100 acts, a
per-process point of 2 s, RSS capped at 10 s per server. The full run takes about 6 minutes on 2 busy cores.
``--skip compute|per-process|bare|rss`` leaves a part out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
from dynamem.client.launch import ServerProcess, free_port
from serving import make_act_wire
from serving import start as start_role
from serving import stop as stop_role
from soak import TARGETS as SOAK_TARGETS
from soak import Server, obs_for

COUNTS = (1, 4, 16, 64)
COMPUTE_ARGS = ("--arg", "width=512", "--arg", "depth=24", "--arg", "threads=1", "--workers", "2",
                "--max-batch", "16", "--max-wait-ms", "5")
HERE = os.path.dirname(os.path.abspath(__file__))
TARGETS = {"p99_ratio_64": 3.0, "rss_growth_mb_per_1k_episodes": SOAK_TARGETS["rss_growth_mb_per_1k_episodes"]}


def make_obs() -> dict:
    rng = np.random.default_rng(0)
    return {"observation/image": rng.integers(0, 255, (40, 40, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (40, 40, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": "pick up the block"}


# ------------------------------------------------------------------ the client process role
class BareEpisode:
    """The Zenoh floor's client side, an episode of ``bench/serving.py``'s bare server: a plain ``session.get``
    of our act request's bytes (same size, no codec, no episode on the server)."""

    def __init__(self, session, key: str):
        from dynamem.protocol import packb

        self.session, self.key, self.payload = session, key, packb(make_act_wire(10))

    def begin(self) -> None:
        pass

    def end(self) -> None:
        pass

    def act(self, obs: dict) -> tuple[float, float, int]:
        for r in self.session.get(self.key, payload=self.payload, timeout=30):
            r.ok.payload.to_bytes()
            return float("nan"), float("nan"), 1
        raise RuntimeError("the bare Zenoh server did not reply")


def timed_act(c, obs: dict) -> tuple[float, float, int]:
    """One act: the server's total and queue time (ms) and the batch it ran in."""
    if isinstance(c, BareEpisode):
        return c.act(obs)
    ch = c.act(obs)
    return ch.info["timing"]["total_ms"], ch.info["timing"]["queue_ms"], ch.info["batch_size"]


def run_load(endpoint: str, namespace: str, name: str, episodes: int, duration: float, period_s: float,
             bare: bool = False) -> None:
    """One client process: ``episodes`` PolicyClients on one shared Zenoh session, one thread each (``bare``:
    :class:`BareEpisode` on key ``name``). Prints ``ready`` once every episode has begun and warmed up, reads the
    start time (epoch s) from stdin, runs."""
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions, open_session

    session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
    obs = make_obs()
    rows: list[list[tuple[float, ...]]] = [[] for _ in range(episodes)]
    errors: list[str] = []
    warmed = threading.Semaphore(0)
    go = threading.Event()
    start_at = [0.0]

    def episode(i: int) -> None:
        rng = np.random.default_rng(os.getpid() * 1000 + i)
        c = None
        try:
            c = (BareEpisode(session, name) if bare else
                 PolicyClient(name, namespace=namespace, session=session, timeout_s=30, discover_timeout_s=60))
            c.begin()
            for _ in range(3):
                c.act(obs)
        except Exception as exc:  # noqa: BLE001 - reported to the parent
            errors.append(f"warm-up: {type(exc).__name__}: {exc}")
            c = None
        finally:
            warmed.release()
        go.wait()
        if c is None:
            return
        try:
            wait = start_at[0] + float(rng.uniform(0, period_s)) - time.time()
            if wait > 0:
                time.sleep(wait)
            end = start_at[0] + duration
            nxt = time.perf_counter()
            while time.time() < end:
                t, t_wall = time.perf_counter(), time.time()
                server_ms, queue_ms, batch = timed_act(c, obs)
                rows[i].append(((time.perf_counter() - t) * 1e3, server_ms, queue_ms, batch, t_wall - start_at[0],
                                os.getpid() * 1000 + i))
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
    deadline = time.monotonic() + 120
    for _ in threads:
        warmed.acquire(timeout=max(0.0, deadline - time.monotonic()))
    print("ready", flush=True)
    start_at[0] = float(sys.stdin.readline())
    go.set()
    for t in threads:
        t.join(timeout=max(0.0, start_at[0] + duration + 60 - time.time()))
    session.close()
    print(json.dumps({"rows": [r for rs in rows for r in rs], "errors": errors}), flush=True)


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process so far (Linux ``/proc/PID/stat``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(target: tuple[str, str, str], pid: int, n: int, procs: int, duration: float, period_s: float,
            bare: bool = False) -> dict:
    """Act latency of ``n`` episodes spread over ``procs`` client processes against the server ``target``
    (process ``pid``): ``rows`` (one per act: round trip, server total, server queue (ms), batch size, start
    time, episode) and the run's facts, with the server's CPU seconds and the wall seconds they were spent in."""
    procs = max(1, min(procs, n))
    per = [n // procs + (1 if i < n % procs else 0) for i in range(procs)]
    cmd = [sys.executable, os.path.abspath(__file__), "--role", "load", "--target", ",".join(target),
           "--duration", str(duration), "--period-ms", str(period_s * 1e3), *(["--bare"] if bare else [])]
    ps = [subprocess.Popen([*cmd, "--episodes", str(e)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
          for e in per]
    try:
        t_spawn = time.monotonic()
        for p in ps:
            if p.stdout.readline().strip() != "ready":
                raise SystemExit(f"{n} episodes: a client process did not start (exit {p.wait(10)})")
        start_up_s = time.monotonic() - t_spawn
        start_at = time.time() + 0.5
        for p in ps:
            p.stdin.write(f"{start_at}\n")
            p.stdin.flush()
        cpu0, wall0 = cpu_s(pid), time.monotonic()
        rows: list[list[float]] = []
        errors: list[str] = []
        for p in ps:
            out, _ = p.communicate(timeout=duration + 120)
            res = json.loads(out.strip().splitlines()[-1])
            rows += res["rows"]
            errors += res["errors"]
        cpu, wall = cpu_s(pid) - cpu0, time.monotonic() - wall0
    finally:
        for p in ps:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    if errors:
        raise SystemExit(f"{n} episodes: {len(errors)} failed: {errors[:3]}")
    return {"rows": np.asarray(rows, dtype=np.float64).reshape(-1, 6), "client_procs": procs,
            "duration_s": round(duration, 1), "client_start_up_s": round(start_up_s, 1), "cpu": cpu, "wall": wall}


def _p99(x: np.ndarray) -> float:
    return round(float(np.percentile(x, 99)), 3)


def summary(rows: np.ndarray) -> dict:
    p99 = _p99
    return {"p50_ms": round(float(np.median(rows[:, 0])), 3), "p99_ms": p99(rows[:, 0]), "acts": int(rows.shape[0]),
            "server_p99_ms": p99(rows[:, 1]), "queue_p99_ms": p99(rows[:, 2]),
            "outside_server_p99_ms": p99(rows[:, 0] - rows[:, 1]), "mean_batch": round(float(rows[:, 3].mean()), 2)}


@contextlib.contextmanager
def dynamem_server(backbone: str, *extra: str):
    with ServerProcess(backbone, *extra) as srv:
        yield (srv.endpoint, srv.namespace, srv.name), srv.proc.pid


@contextlib.contextmanager
def bare_server():
    """``bench/serving.py``'s bare Zenoh server (one worker thread replying 400 bytes) on a free port."""
    endpoint, key = f"tcp/127.0.0.1:{free_port()}", f"bench/bare/{uuid.uuid4().hex[:6]}"
    p = start_role([sys.executable, os.path.join(HERE, "serving.py"), "--role", "bare-server",
                    "--target", f"{endpoint},{key}"])
    try:
        yield (endpoint, "", key), p.pid
    finally:
        stop_role(p)


def latency(server, prefix: str, a, counts=COUNTS, per_process: bool = False, bare: bool = False) -> dict:
    """The sweep against one server. The 1-episode baseline runs first and again last (its figures pool both,
    ``p99_ms_1_first`` / ``_last`` each), so load that comes and goes on the machine falls on it as on the rest."""
    out: dict = {}
    with server as (target, pid):
        runs: dict[str, dict] = {}
        points = [*((str(n), n, a.procs) for n in (*counts, 1)), *([("64_per_process", 64, 64)] if per_process else [])]
        for key, n, procs in points:
            d = min(40.0, max(a.duration, a.min_acts * a.period_ms / 1e3 / n))
            r = measure(target, pid, n, procs, d, a.period_ms / 1e3, bare)
            if key in runs:  # the baseline's second run
                out[f"{prefix}p99_ms_1_first"] = summary(runs[key]["rows"])["p99_ms"]
                out[f"{prefix}p99_ms_1_last"] = summary(r["rows"])["p99_ms"]
                r["rows"] = np.concatenate([runs[key]["rows"], r["rows"]])
                for k in ("duration_s", "cpu", "wall"):
                    r[k] += runs[key][k]
            runs[key] = r
        for key, r in runs.items():
            r = {**summary(r.pop("rows")), **r}
            cpu, wall = r.pop("cpu"), r.pop("wall")
            r["server_cpu_ms_per_act"] = round(cpu * 1e3 / max(1, r["acts"]), 3)
            r["server_cores"] = round(cpu / wall, 3)
            offered = r["duration_s"] * int(key.split("_")[0]) * 1e3 / a.period_ms
            r["served_vs_offered"] = round(r["acts"] / offered, 3)
            if bare:  # no server timing on the floor
                r = {k: v for k, v in r.items() if k not in ("server_p99_ms", "queue_p99_ms", "outside_server_p99_ms",
                                                             "mean_batch")}
            out.update({f"{prefix}{k}_{key}": v for k, v in r.items()})
    for key in ("64", "64_per_process"):
        if f"{prefix}p99_ms_{key}" in out:
            out[f"{prefix}p99_ratio_{key}"] = round(out[f"{prefix}p99_ms_{key}"] / out[f"{prefix}p99_ms_1"], 3)
    return out


# ------------------------------------------------------------------ RSS over many episodes
def churn(memory: bool, a) -> dict:
    """Up to ``a.rss_episodes`` short episodes through one client, sampling the server's RSS."""
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    frames = [obs_for(i, 64, grip=-1.0 if i < a.rss_acts // 2 else 1.0) for i in range(a.rss_acts)]
    srv = Server("builtin", *(("--memory", "dynamem") if memory else ()))
    try:
        series = [(0, srv.status()["VmRSS"])]
        t0 = time.monotonic()
        done = 0
        with PolicyClient(srv.name, namespace=srv.namespace, timeout_s=30.0, discover_timeout_s=30.0,
                          zenoh=ZenohOptions(mode="client", connect=(srv.endpoint,))) as c:
            while done < a.rss_episodes and time.monotonic() - t0 < a.rss_cap_s:
                c.begin(task="scale", seed=done)
                for f in frames:
                    c.act(f)
                c.end()
                done += 1
                if done % a.rss_every == 0:
                    series.append((done, srv.status()["VmRSS"]))
        seconds = time.monotonic() - t0
        if series[-1][0] != done:
            series.append((done, srv.status()["VmRSS"]))
    finally:
        srv.stop()
    fit = [(e, mb) for e, mb in series if e >= a.rss_every]
    if len(fit) >= 2:
        slope = float(np.polyfit([e for e, _ in fit], [mb for _, mb in fit], 1)[0])
    else:  # too few episodes for a warm-up: start to end
        slope = (series[-1][1] - series[0][1]) / max(1, done)
    return {"rss_mb_start": round(series[0][1], 1), "rss_mb_end": round(series[-1][1], 1),
            "rss_growth_mb_per_1k_episodes": round(slope * 1000, 3), "rss_episodes": done,
            "rss_seconds": round(seconds, 1), "series": [[e, round(mb, 2)] for e, mb in series]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=("bench", "load"), default="bench")
    ap.add_argument("--target")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per latency point at least (5)")
    ap.add_argument("--period-ms", type=float, default=50.0, help="time between one episode's requests (50)")
    ap.add_argument("--min-acts", type=int, default=500, help="acts per point at least (longer for few episodes)")
    ap.add_argument("--procs", type=int, default=2, help="client processes (each a vectorised rollout worker)")
    ap.add_argument("--rss-episodes", type=int, default=10_000, help="episodes per RSS run at most (10000)")
    ap.add_argument("--rss-cap-s", type=float, default=120.0, help="seconds per RSS run at most (120)")
    ap.add_argument("--rss-every", type=int, default=1000, help="episodes between RSS samples (1000)")
    ap.add_argument("--rss-acts", type=int, default=4, help="acts per RSS episode (4)")
    ap.add_argument("--skip", action="append", default=[], choices=("compute", "per-process", "bare", "rss"))
    ap.add_argument("--bare", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="about 2 minutes: 2 s per point, RSS capped at 10 s")
    a = ap.parse_args()
    if a.role == "load":
        endpoint, ns, name = a.target.split(",")
        run_load(endpoint, ns, name, a.episodes, a.duration, a.period_ms / 1e3, a.bare)
        return 0
    if a.quick:
        a.duration, a.min_acts, a.rss_cap_s, a.rss_every = 2.0, 100, 10.0, 200

    t0 = time.monotonic()
    out: dict = {"load_avg_start": list(os.getloadavg()), "cpus": os.cpu_count(), "period_ms": a.period_ms,
                 "quick": a.quick}
    out.update(latency(dynamem_server("noop"), "", a, per_process="per-process" not in a.skip))
    if "bare" not in a.skip:
        out.update(latency(bare_server(), "bare_", a, counts=(1, 64), bare=True))
        out["p99_vs_bare_64"] = round(out["p99_ms_64"] / out["bare_p99_ms_64"], 3)
        out["p99_vs_bare_1"] = round(out["p99_ms_1"] / out["bare_p99_ms_1"], 3)
    if "compute" not in a.skip:
        out.update(latency(dynamem_server("mlp", *COMPUTE_ARGS), "compute_", a))
    if "rss" not in a.skip:
        on, off = churn(True, a), churn(False, a)
        out["rss_series"] = {"memory_on": on.pop("series"), "memory_off": off.pop("series")}
        out.update(on)
        out.update({f"{k}_memory_off": v for k, v in off.items()})
    out["targets"] = {k: f"<= {v:g}" for k, v in TARGETS.items()}
    out["meets_targets"] = {k: out[k] <= v for k, v in TARGETS.items() if k in out}
    out["load_avg_end"] = list(os.getloadavg())
    out["seconds"] = round(time.monotonic() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
