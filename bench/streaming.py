"""Streaming every control step to the server's memory: observed steps on the next act vs a per-step message.

A chunked backbone (``noop``, H = 10) behind DynaMem (append-only bank, built-in encoder) is served by a real
``dynamem serve`` process on 127.0.0.1; a PolicyClient replays a recorded synthetic episode of 128x128 frames
with ``replan = 5``. Three ways to get the 4 executed steps between two acts to the memory, each run over the
same episode against the same server:

- ``piggyback``: ``ActionChunkBroker`` sends them with the next act request (``ActRequest.observed``, only the
  memory's ``step_keys``): one request per 5 control steps.
- ``query``: one extra request per executed step carrying the same keys (what a per-step ``observe`` query
  costs: a round trip each; here it is an act request whose observation is just the step keys, which DynaMem
  consumes as the step it is).
- ``put``: a Zenoh put per executed step carrying the same bytes, to a subscriber in another process (fire and
  forget: no reply, so no typed error for a bad observation and no ordering with the act that follows, which
  travels on another key). ``put_call_ms`` is what the control loop pays per put; ``put_delivered_ms`` the time
  until the subscriber has all of them, per put.
- ``acts_only``: the old feed (one act per 5 steps, memory sees every 5th frame), the floor.

Figures: ``*_ms_per_step`` = wall time of the client's policy calls over the episode / control steps (median of
``--repeats`` runs); ``*_bytes_per_step`` = request bytes sent / control steps (exact: the same encoder the
client uses); ``*_bank_writes``: anchors the server's memory wrote over the episode (the offline cache of the
episode writes ``cache_bank_writes``: piggyback and query must match it up to the last query step, acts_only does
not). Ratios are against ``acts_only`` measured in this run.

Usage: ``python bench/streaming.py [--steps 180] [--repeats 3] [--size 128]``; prints one JSON object.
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
from dataclasses import replace

from dynamem.client.launch import free_port


def run_subscriber(endpoint: str) -> None:
    """Child role: count the puts on ``bench/observe``; answer ``bench/count`` with the count."""
    import zenoh
    from dynamem.protocol.transport import ZenohOptions, open_session

    z = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    sub = z.declare_subscriber("bench/observe", zenoh.handlers.FifoChannel(4096))
    q = z.declare_queryable("bench/count", zenoh.handlers.FifoChannel(64))
    print("ready", flush=True)
    n = 0
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        while sub.try_recv() is not None:
            n += 1
        query = q.try_recv()
        if query is not None:
            query.reply("bench/count", str(n).encode())
            query.drop()
        else:
            time.sleep(0.0005)
    z.close()


def start_server(size_args: list[str]) -> tuple[subprocess.Popen, str, str]:
    endpoint, ns = f"tcp/127.0.0.1:{free_port()}", f"bench{uuid.uuid4().hex[:6]}"
    cmd = [sys.executable, "-m", "dynamem.cli", "serve", "noop", "--arg", "chunk_len=10", "--memory", "dynamem",
           "--listen", endpoint, "--namespace", ns, "--name", "bench", "--log-format", "json", "--max-batch", "1",
           *size_args]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    for _ in range(200):                                # the server logs one line per event; "serving" = up
        line = p.stdout.readline()
        if not line:
            raise RuntimeError(f"server exited ({p.wait()})")
        if "serving" in line:
            return p, endpoint, ns
    raise RuntimeError("server did not log 'serving'")


def stop(p: subprocess.Popen) -> None:
    p.terminate()
    try:
        p.wait(15)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(5)


def connect(endpoint: str, ns: str):
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    c = PolicyClient("bench", namespace=ns, zenoh=ZenohOptions(mode="client", connect=(endpoint,)),
                     timeout_s=60.0, discover_timeout_s=30.0)
    c.connect()
    return c


def full_obs(ep, t: int, size: int) -> dict:
    o = dict(ep.obs(t))
    o["observation/wrist_image"] = o["observation/image"][::-1].copy()
    o["prompt"] = "put the block back where it started"
    return o


def episode_run(client, ep, mode: str, size: int, replan: int, put_session=None) -> tuple[float, int, int, int]:
    """One episode; returns (seconds in policy calls, request bytes, requests, bank writes the server made)."""
    from dynamem.client import ActionChunkBroker
    from dynamem.protocol import ActRequest, EpisodeContext, packb
    from dynamem.protocol.policy import ObservedStep

    keys = tuple(client.meta.memory["step_keys"])
    nbytes = requests = writes = 0
    spent = 0.0
    if mode == "piggyback":
        broker = ActionChunkBroker(client, replan=replan)
        eid = broker.begin()
        pending: list = []
        for t in range(len(ep)):
            obs = full_obs(ep, t, size)
            t0 = time.perf_counter()
            chunk = broker.act(obs)
            spent += time.perf_counter() - t0
            if broker.fresh:
                writes = int(chunk.info["memory"]["writes"])
                nbytes += len(packb(ActRequest(eid, t, obs, {}, tuple(pending)).to_wire()))
                requests += 1
                pending = []
            else:
                pending.append(ObservedStep(t, {k: obs[k] for k in keys}))
        broker.end()
        return spent, nbytes, requests, writes
    eid = client.begin()
    ctx = EpisodeContext(eid)
    for t in range(len(ep)):
        obs = full_obs(ep, t, size)
        query = t % replan == 0
        if not query and mode == "acts_only":
            continue
        ctx.step = t
        if query:
            send = obs
        else:
            send = {k: obs[k] for k in keys}
        payload = packb(ActRequest(eid, t, send, {}).to_wire())
        t0 = time.perf_counter()
        if mode == "query":
            info = client.act(send, ctx).info           # every step in order: the memory sees each one
            writes = int(info["memory"]["writes"])
        elif query:
            info = client.act(send).info                # one step per act: the memory sees every replan-th frame
            writes = int(info["memory"]["writes"])
        else:                                           # mode == "put"
            put_session.put("bench/observe", payload)
        spent += time.perf_counter() - t0
        nbytes += len(payload)
        requests += 1
    client.end()
    return spent, nbytes, requests, writes


def put_delivery(put_session, payload: bytes, n: int) -> tuple[float, float]:
    """(ms per put until a subscriber in another process has received all ``n``, fraction delivered). Zenoh
    puts use the drop congestion policy by default: under load some never arrive, one more reason the memory
    feed rides on the act request instead."""

    def count() -> int:
        for r in put_session.get("bench/count", timeout=10.0):
            if r.ok is not None:
                return int(r.ok.payload.to_bytes())
        raise RuntimeError("the subscriber did not answer")

    base = count()
    t0 = time.perf_counter()
    for _ in range(n):
        put_session.put("bench/observe", payload)
    deadline = time.monotonic() + 20
    got = count() - base
    while got < n and time.monotonic() < deadline:
        time.sleep(0.01)
        got = count() - base
    return (time.perf_counter() - t0) * 1e3 / n, got / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=180)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--replan", type=int, default=5)
    ap.add_argument("--role", default="")
    ap.add_argument("--endpoint", default="")
    a = ap.parse_args()
    if a.role == "subscriber":
        return run_subscriber(a.endpoint)

    from dynamem.memory.synthetic import synthetic_episode
    from dynamem.protocol import ActRequest, packb
    from dynamem.protocol.transport import ZenohOptions, open_session

    ep, _ = synthetic_episode(size=a.size, seed=0, name="bench")
    ep = replace(ep, frames=ep.frames[: a.steps], states=ep.states[: a.steps],
                 prev_actions=ep.prev_actions[: a.steps]) if len(ep) > a.steps else ep
    server, endpoint, ns = start_server([])
    sub_endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub = subprocess.Popen([sys.executable, __file__, "--role", "subscriber", "--endpoint", sub_endpoint],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        if "ready" not in sub.stdout.readline():
            raise RuntimeError("subscriber did not start")
        put_session = open_session(ZenohOptions(mode="client", connect=(sub_endpoint,)))
        client = connect(endpoint, ns)
        modes = ("acts_only", "piggyback", "query", "put")
        episode_run(client, ep, "piggyback", a.size, a.replan)          # warm-up (encoder, sessions)
        runs: dict[str, list] = {m: [] for m in modes}
        for _ in range(a.repeats):
            for m in modes:
                runs[m].append(episode_run(client, ep, m, a.size, a.replan, put_session))
        keys = tuple(client.meta.memory["step_keys"])
        step_payload = packb(ActRequest("e" * 32, 1, {k: full_obs(ep, 1, a.size)[k] for k in keys}, {}).to_wire())
        delivered, delivered_fraction = put_delivery(put_session, step_payload, 200)
        client.close()
        put_session.close()
    finally:
        stop(server)
        sub.kill()
        sub.wait(5)
    from dynamem.memory.anchors import anchors_for_episode

    n = len(ep)
    flags, _ = anchors_for_episode(ep.states, ep.gripper)
    last_query = (n - 1) // a.replan * a.replan
    out: dict = {"steps": n, "image": f"{a.size}x{a.size}", "replan": a.replan, "chunk_len": 10,
                 "step_keys": list(keys), "step_payload_bytes": len(step_payload),
                 "cache_bank_writes": int(flags[: last_query + 1].sum())}
    for m in modes:
        out[f"{m}_ms_per_step"] = round(1e3 * statistics.median(r[0] for r in runs[m]) / n, 3)
        out[f"{m}_bytes_per_step"] = round(runs[m][0][1] / n, 1)
        out[f"{m}_requests_per_step"] = round(runs[m][0][2] / n, 3)
        out[f"{m}_bank_writes"] = runs[m][0][3]
    out["put_delivered_ms"] = round(delivered, 3)
    out["put_delivered_fraction"] = round(delivered_fraction, 4)
    base = out["acts_only_ms_per_step"]
    for m in ("piggyback", "query", "put"):
        out[f"{m}_vs_acts_only"] = round(out[f"{m}_ms_per_step"] / base, 3) if base else None
    out["query_vs_piggyback"] = round(out["query_ms_per_step"] / out["piggyback_ms_per_step"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
