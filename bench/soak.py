"""Soak benchmark: does a long-lived ``dynamem serve`` grow? One JSON object on stdout.

Real ``dynamem serve`` processes on 127.0.0.1; the bench reads the server's ``/proc/PID/status`` (VmRSS, VmLck)
between phases. Every phase runs twice in this same run: with Zenoh shared memory off on the server (the default)
and with it on (``--zenoh-shm``, the old default and the baseline of the ratios).

- ``rss_growth_mb_per_100_client_procs``: short-lived client processes (each opens a session, one episode of
  ``--acts-per-proc`` acts with a 64x64x3 image, so every act is over Zenoh's 3 KB shared-memory threshold, then
  exits), after ``--warmup-procs`` such processes. Target <= 10 MB. ``vmlck_mb_*``: locked memory at the end.
- ``rss_growth_mb_per_10k_requests``: one long-lived client process, ``--requests`` acts after
  ``--warmup-requests``. Target <= 2 MB.
- ``rss_growth_mb_per_1k_episodes``: a DynaMem server (``--memory dynamem``), one client process running
  ``--episodes`` short episodes (begin, ``--episode-steps`` acts with a gripper flip so anchors fire and the bank
  is written, end) after ``--warmup-episodes``. Target <= 5 MB.
- ``rtt_ms_{400k,10k}_shm_{off,on}``: median act round trip, noop backbone, two 256x256x3 (or 40x40x3) images,
  a client in this process, calls alternating between a server with shared memory off and one with it on
  (what shared memory buys, for the trade-off in docs/operations.md).

Growth figures are scaled linearly from the measured counts (the defaults take about 1 minute on two busy cores;
raise the counts for a longer soak)::

    .venv/bin/python bench/soak.py
    .venv/bin/python bench/soak.py --procs 100 --requests 20000 --episodes 1000     # about 3 minutes
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import uuid

import numpy as np
from dynamem.client.launch import ServerProcess, process_memory_mb

TARGETS = {"rss_growth_mb_per_100_client_procs": 10.0, "rss_growth_mb_per_10k_requests": 2.0,
           "rss_growth_mb_per_1k_episodes": 5.0}


def obs_for(step: int, side: int, images: int = 1, grip: float = -1.0) -> dict:
    rng = np.random.default_rng(step)
    obs = {"observation/state": rng.standard_normal(8).astype(np.float32),
           "observation/prev_action": np.array([0, 0, 0, 0, 0, 0, grip], np.float32),
           "observation/image": rng.integers(0, 255, (side, side, 3), dtype=np.uint8), "prompt": "soak"}
    if images > 1:
        obs["observation/wrist_image"] = rng.integers(0, 255, (side, side, 3), dtype=np.uint8)
    return obs


# ------------------------------------------------------------------ the client process role
def run_client(endpoint: str, namespace: str, name: str, episodes: int, acts: int, side: int,
               warm_episodes: int, warm_acts: int) -> None:
    """One client process: ``warm_episodes`` episodes of ``warm_acts`` acts, then (if there were any) print
    ``warm`` and wait for a line on stdin (the parent samples the server), then ``episodes`` episodes of ``acts``
    acts. The gripper flips halfway through each episode."""
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    def run(c, n_episodes, n_acts):
        frames = [obs_for(i, side, grip=-1.0 if i < n_acts // 2 else 1.0) for i in range(min(n_acts, 64))]
        for e in range(n_episodes):
            c.begin(task="soak", seed=e)
            for i in range(n_acts):
                c.act(frames[i % len(frames)])
            c.end()

    with PolicyClient(name, namespace=namespace, zenoh=ZenohOptions(mode="client", connect=(endpoint,)),
                      timeout_s=30.0, discover_timeout_s=30.0) as c:
        if warm_episodes:
            run(c, warm_episodes, warm_acts)
            print("warm", flush=True)
            sys.stdin.readline()
        run(c, episodes, acts)
    print("ok", flush=True)


class Server:
    """A ``dynamem serve`` subprocess on a free loopback port (:class:`ServerProcess`), ready once it answers."""

    def __init__(self, backbone: str, *extra: str, timeout: float = 60.0):
        self._sp = ServerProcess(backbone, "--ttl", "600", *extra, namespace=f"soak{uuid.uuid4().hex[:8]}")
        self._sp.start(timeout_s=timeout)
        assert self._sp.proc is not None
        self.proc = self._sp.proc
        self.endpoint, self.namespace, self.name = self._sp.endpoint, self._sp.namespace, self._sp.name

    def status(self) -> dict:
        return process_memory_mb(self.proc.pid)

    def _client_cmd(self, episodes: int, acts: int, side: int, warm_episodes: int = 0, warm_acts: int = 0):
        return [sys.executable, os.path.abspath(__file__), "--client", self.endpoint, self.namespace, self.name,
                str(episodes), str(acts), str(side), str(warm_episodes), str(warm_acts)]

    def long_client(self, warm_episodes: int, warm_acts: int, episodes: int, acts: int, side: int = 64):
        """One client process: warm up, sample, go on, sample. Returns the two samples."""
        p = subprocess.Popen(self._client_cmd(episodes, acts, side, warm_episodes, warm_acts), stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = p.stdout.readline()
            if line.strip() != "warm":
                raise RuntimeError(f"client process failed during warm-up:\n{p.stderr.read()[-2000:]}")
            before = self.status()
            p.stdin.write("go\n")
            p.stdin.flush()
            out, err = p.communicate(timeout=900)
            if p.returncode != 0 or "ok" not in out:
                raise RuntimeError(f"client process failed ({p.returncode}):\n{err[-2000:]}")
            return before, self.status()
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(5)

    def clients(self, n_procs: int, episodes: int, acts: int, side: int = 64, parallel: int = 2) -> None:
        """Run ``n_procs`` client processes, ``parallel`` at a time; each must finish cleanly."""
        cmd = self._client_cmd(episodes, acts, side)
        started = 0
        running: list[subprocess.Popen] = []
        while started < n_procs or running:
            while started < n_procs and len(running) < parallel:
                running.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
                started += 1
            p = running.pop(0)
            out, err = p.communicate(timeout=600)
            if p.returncode != 0 or "ok" not in out:
                raise RuntimeError(f"client process failed ({p.returncode}):\n{err[-2000:]}")

    def stop(self) -> None:
        self._sp.stop()


def rtt_ms(side: int, calls: int) -> dict:
    """Median act round trip against a noop server with shared memory off and one with it on. Both run at once
    and the timed calls alternate between them in blocks of 50, so load from elsewhere on the machine falls on
    both figures alike."""
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    obs = obs_for(0, side, images=2)
    servers = {"off": Server("noop"), "on": Server("noop", "--zenoh-shm")}
    clients = {}
    try:
        for k, srv in servers.items():
            clients[k] = PolicyClient(srv.name, namespace=srv.namespace,
                                      zenoh=ZenohOptions(mode="client", connect=(srv.endpoint,)))
            clients[k].begin(task="rtt")
            for _ in range(50):
                clients[k].act(obs)
        times: dict[str, list[float]] = {"off": [], "on": []}
        for _ in range(max(1, calls // 50)):
            for k, c in clients.items():
                for _ in range(50):
                    t = time.perf_counter()
                    c.act(obs)
                    times[k].append(time.perf_counter() - t)
        return {k: round(statistics.median(v) * 1e3, 3) for k, v in times.items()}
    finally:
        for c in clients.values():
            c.close()
        for srv in servers.values():
            srv.stop()


def growth(before: dict, after: dict, count: int, per: int) -> float:
    return round((after["VmRSS"] - before["VmRSS"]) * per / max(1, count), 3)


def soak(shm: bool, a) -> dict:
    flag = ("--zenoh-shm",) if shm else ()
    out = {}
    srv = Server("builtin", *flag)
    try:
        out["rss_start_mb"] = round(srv.status()["VmRSS"], 1)
        srv.clients(a.warmup_procs, 1, a.acts_per_proc)
        s0 = srv.status()
        srv.clients(a.procs, 1, a.acts_per_proc)
        s1 = srv.status()
        out["rss_growth_mb_per_100_client_procs"] = growth(s0, s1, a.procs, 100)
        out["vmlck_mb_after_client_procs"] = round(s1["VmLck"], 1)
        s2, s3 = srv.long_client(1, a.warmup_requests, 1, a.requests)
        out["rss_growth_mb_per_10k_requests"] = growth(s2, s3, a.requests, 10_000)
        out["rss_end_mb"] = round(s3["VmRSS"], 1)
    finally:
        srv.stop()
    srv = Server("builtin", "--memory", "dynamem", *flag)
    try:
        s0, s1 = srv.long_client(a.warmup_episodes, a.episode_steps, a.episodes, a.episode_steps)
        out["rss_growth_mb_per_1k_episodes"] = growth(s0, s1, a.episodes, 1000)
    finally:
        srv.stop()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--procs", type=int, default=24, help="short-lived client processes measured (24)")
    p.add_argument("--warmup-procs", type=int, default=4, help="client processes before the first sample (4)")
    p.add_argument("--acts-per-proc", type=int, default=40,
                   help="acts per short-lived client process (40: Zenoh sets up a client's shared-memory pool "
                        "lazily; with only a few acts a process may exit before using it)")
    p.add_argument("--requests", type=int, default=10_000, help="acts measured on one long-lived client (10000)")
    p.add_argument("--warmup-requests", type=int, default=2_000, help="acts before the first sample (2000)")
    p.add_argument("--episodes", type=int, default=500, help="DynaMem episodes measured (500)")
    p.add_argument("--warmup-episodes", type=int, default=100, help="DynaMem episodes before the sample (100)")
    p.add_argument("--episode-steps", type=int, default=8, help="acts per DynaMem episode (8)")
    p.add_argument("--rtt-calls", type=int, default=1000, help="timed acts per round-trip figure (1000)")
    p.add_argument("--client", nargs=8, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.client:
        ep, ns, name, *counts = a.client
        run_client(ep, ns, name, *map(int, counts))
        return 0
    t0 = time.monotonic()
    off = soak(False, a)
    on = soak(True, a)
    res = {k: off[k] for k in TARGETS}
    for k in TARGETS:
        res[f"{k}_shm"] = on[k]
        res[f"{k}_ratio_vs_shm"] = round(off[k] / on[k], 3) if on[k] > 0 else None
    res.update({"vmlck_mb_after_client_procs": off["vmlck_mb_after_client_procs"],
                "vmlck_mb_after_client_procs_shm": on["vmlck_mb_after_client_procs"],
                "rss_start_mb": off["rss_start_mb"], "rss_end_mb": off["rss_end_mb"],
                "rss_start_mb_shm": on["rss_start_mb"], "rss_end_mb_shm": on["rss_end_mb"]})
    for kb, side in (("400k", 256), ("10k", 40)):
        r = rtt_ms(side, a.rtt_calls)
        res[f"rtt_ms_{kb}_shm_off"], res[f"rtt_ms_{kb}_shm_on"] = r["off"], r["on"]
        res[f"rtt_{kb}_ratio_off_vs_on"] = round(r["off"] / r["on"], 3)
    res["targets"] = TARGETS
    res["meets_targets"] = all(res[k] <= v for k, v in TARGETS.items()) and res["vmlck_mb_after_client_procs"] < 1
    res["counts"] = {"procs": a.procs, "acts_per_proc": a.acts_per_proc, "requests": a.requests,
                     "episodes": a.episodes, "episode_steps": a.episode_steps}
    res["seconds"] = round(time.monotonic() - t0, 1)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
