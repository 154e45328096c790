"""Serving benchmark: dynamem over Zenoh vs an openpi-style websockets server and a raw TCP server.

Prints ONE JSON object. Every ratio compares figures measured in this same run on this machine:

- ``zenoh_rtt_ms_400k`` / ``ws_rtt_ms_400k`` / ``tcp_rtt_ms_400k``: median round trip of one act call with a
  400 KB observation (two 256x256x3 uint8 images + an 8-float state) against a no-op backbone; ``*_10k``: the
  same with two 40x40 images. The websockets baseline is the real thing: the published ``openpi-server``
  package's ``WebsocketPolicyServer`` (openpi's own server) hosting a no-op openpi-client ``BasePolicy``,
  driven by openpi-client's ``WebsocketClientPolicy``. The TCP baseline is a length-prefixed msgpack socket
  with a thread per connection (the floor for a TCP request/response). ``zenoh_rtt_ms_400k_shm``: ours with the
  server started with ``--zenoh-shm`` (same-host shared memory; off by default), ``shm_saving_ms_400k``.
- The four paths' round trips are measured in 5 rounds with the order rotating each round (load that comes and
  goes on a shared machine falls on all alike); ``ratio_vs_ws_*_rounds`` / ``overhead_vs_bare_zenoh_*_rounds``
  are the per-round ratios, whose spread is the run's noise.
- ``bare_zenoh_rtt_ms_*``: the Zenoh floor from Python, same sessions config as ours: a queryable whose
  callback only enqueues the query for ONE worker thread, which replies a fixed payload of our reply's size;
  the requester a plain ``session.get`` of pre-encoded bytes of the same size as our request. No codec, no
  sessions, no batching: ``overhead_vs_bare_zenoh_*`` = our act RTT / this floor (target <= 1.3).
- ``breakdown_*``: where one act's time goes, measured with ``time.perf_counter`` around each step of the
  path (client request encode, server decode + validate, server reply encode, client reply decode, the
  server's receipt-to-reply time from the reply's ``timing.total_ms``) and the rest of the round trip (Zenoh
  transport, wake-ups), each in ms and as a share of the RTT.
- ``throughput_*``: acts per second with 1, 4, 16 concurrent client processes (noop backbone), Zenoh vs ws.
  ``throughput_bare_zenoh_16``: the bare floor's own throughput with 16 client processes, so
  ``bare_throughput_ratio_vs_ws_16`` is the ceiling of ``throughput_ratio_vs_ws_16`` for any server on Zenoh
  from Python on this machine, and ``throughput_vs_bare_zenoh_16`` = ours / that ceiling.
- ``cpu_per_act_10k``: CPU microseconds one sequential 10 KB act costs the client process and the server
  process (every thread: Python and the transport's runtime threads), for ours, the bare Zenoh floor and
  openpi's websockets; ``zenoh_vs_bare_total`` / ``bare_vs_ws_total`` compare client + server. With 16 client
  processes on 2 cores this per-request budget, not latency, sets the throughput. It is robust to a busy
  machine, where latency medians are not.
- ``batching_speedup_16``: throughput of 16 client processes against a compute-bound small torch network, the
  ``mlp`` backbone 24 layers x 512 wide (6.3 M parameters), one intra-op thread per worker, 2 workers, dynamic
  batching on (max_batch 16) vs off (max_batch 1). Its batch-1 cost is per-layer dispatch, which one batched
  call pays once for up to 16 observations (the regime of a VLA at batch 1 on a GPU: launch-bound).
  ``batching_speedup_16_wide``: the same with a wide network (3 x 4096, 50 M parameters, 200 MB of weights),
  where batch 1 streams the weights once per observation; on this CPU MKL's batch-1 path is already within ~5x of
  its batch-16 efficiency per request and two unbatched workers use both cores, so the ceiling is lower.
- ``openpi_compute_throughput_16``: the same deep ``mlp`` backbone behind openpi's ``WebsocketPolicyServer``
  (one ``infer`` at a time on its event loop), 16 client processes, the better of torch with 1 and with 2
  intra-op threads (``*_threads1`` / ``*_threads2``: 2 threads use both cores on a quiet machine and thrash on
  a loaded one); ``batched_vs_openpi_16`` = ours batched / it (target >= 3). ``backbone_alone_batch16_per_s``: the
  backbone's own ``act_batch`` of 16 observations in one process, 1 thread, best of 20 (acts/s);
  ``serving_efficiency_16`` = ours batched (2 workers, 1 thread each) / it (target >= 0.8).
  ``compute_server_cpu_share_*_16`` / ``openpi_compute_server_cpu_share_16``: the server process's part of the
  machine's busy CPU over the measured window (the rest went to the 16 client processes and anything else):
  on 2 shared cores the server can only be as efficient as the CPU the clients leave it.

Usage: ``python bench/serving.py [--calls 200] [--duration 4] [--quick] [--skip-compute]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
from dynamem.client.launch import free_port
from dynamem.protocol.errors import DynamemError

HERE = os.path.dirname(os.path.abspath(__file__))


def make_obs(kb: int) -> dict:
    side = 256 if kb >= 400 else 40
    rng = np.random.default_rng(0)
    return {"observation/image": rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": "pick up the block"}


# ------------------------------------------------------------------ baseline servers (subprocess roles)
def run_ws_server(port: int) -> None:
    """openpi's own server (the ``openpi-server`` package) hosting a no-op openpi-client policy."""
    from openpi_client.base_policy import BasePolicy as OpenpiPolicy
    from openpi_server import WebsocketPolicyServer

    actions = np.zeros((10, 7), np.float32)

    class Noop(OpenpiPolicy):
        def infer(self, obs):
            return {"actions": actions}

    WebsocketPolicyServer(Noop(), host="127.0.0.1", port=port, metadata={"backbone": "noop"}).serve_forever()


def run_ws_mlp_server(port: int, width: int, depth: int, threads: int = 2) -> None:
    """openpi's server hosting the same torch backbone ours serves (``mlp``), ``threads`` intra-op threads."""
    from dynamem.server.adapters import make_backbone
    from openpi_client.base_policy import BasePolicy as OpenpiPolicy
    from openpi_server import WebsocketPolicyServer

    policy = make_backbone("mlp", width=width, depth=depth, threads=threads)

    class Wrapped(OpenpiPolicy):
        def infer(self, obs):
            return {"actions": policy.act(obs).actions}

    WebsocketPolicyServer(Wrapped(), host="127.0.0.1", port=port, metadata={"backbone": "mlp"}).serve_forever()


def backbone_alone_batch16(width: int, depth: int) -> float:
    from dynamem.server.adapters import make_backbone

    policy = make_backbone("mlp", width=width, depth=depth, threads=1)
    obs = [make_obs(10) for _ in range(16)]
    best = float("inf")
    for _ in range(20):
        t = time.perf_counter()
        policy.act_batch(obs, [None] * 16)
        best = min(best, time.perf_counter() - t)
    return 16 / best


def run_bare_zenoh_server(endpoint: str, key: str, reply_bytes: int) -> None:
    """The floor: a callback queryable that only enqueues, ONE worker thread that replies."""
    import queue

    from dynamem.protocol.transport import ZenohOptions, open_session

    z = open_session(ZenohOptions(mode="peer", listen=(endpoint,)))
    q: queue.SimpleQueue = queue.SimpleQueue()
    reply = b"\x00" * reply_bytes

    def worker():
        while True:
            query = q.get()
            query.payload.to_bytes() if query.payload is not None else b""
            query.reply(key, reply)
            query.drop()

    threading.Thread(target=worker, daemon=True).start()
    z.declare_queryable(key, q.put, complete=True)
    print("ready", flush=True)
    threading.Event().wait()


class BareZenohClient:
    def __init__(self, target: str, kb: int):
        from dynamem.protocol import packb
        from dynamem.protocol.transport import ZenohOptions, open_session

        endpoint, self.key = target.split(",")
        self.z = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self.payload = packb(make_act_wire(kb))

    def infer(self, obs):
        for r in self.z.get(self.key, payload=self.payload, timeout=30):
            return r.ok.payload.to_bytes()
        raise RuntimeError("no reply")

    def close(self):
        self.z.close()


def make_act_wire(kb: int) -> dict:
    from dynamem.protocol import ActRequest

    return ActRequest("bench-episode", 0, make_obs(kb), {}, ()).to_wire()


def _recv_exact(conn, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            raise ConnectionError
        buf += chunk
    return bytes(buf)


def run_tcp_server(port: int) -> None:
    from dynamem.protocol import packb, unpackb

    reply = packb({"actions": np.zeros((10, 7), np.float32)})
    srv = socket.create_server(("127.0.0.1", port))
    print("ready", flush=True)

    def serve(conn):
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            while True:
                (n,) = struct.unpack("<I", _recv_exact(conn, 4))
                unpackb(_recv_exact(conn, n))
                conn.sendall(struct.pack("<I", len(reply)) + reply)
        except (ConnectionError, OSError):
            conn.close()

    while True:
        conn, _ = srv.accept()
        threading.Thread(target=serve, args=(conn,), daemon=True).start()


# ------------------------------------------------------------------ clients
class TcpClient:
    def __init__(self, port: int):
        from dynamem.protocol import packb, unpackb

        self.packb, self.unpackb = packb, unpackb
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def infer(self, obs):
        data = self.packb(obs)
        self.sock.sendall(struct.pack("<I", len(data)) + data)
        (n,) = struct.unpack("<I", _recv_exact(self.sock, 4))
        return self.unpackb(_recv_exact(self.sock, n))


def make_client(kind: str, target: str, kb: int = 10):
    if kind == "bare":
        return BareZenohClient(target, kb)
    if kind == "ws":
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        return WebsocketClientPolicy("127.0.0.1", int(target))
    if kind == "tcp":
        return TcpClient(int(target))
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    endpoint, ns, name = target.split(",")
    c = PolicyClient(name, namespace=ns, zenoh=ZenohOptions(mode="client", connect=(endpoint,)), timeout_s=30)
    c.begin()
    return c


def run_load(kind: str, target: str, kb: int, duration: float) -> None:
    """One load process: connect, warm up, say ``ready``, read the start time from stdin, then call."""
    client = make_client(kind, target, kb)
    obs = make_obs(kb)
    client.infer(obs)  # warm
    print("ready", flush=True)
    start_at = float(sys.stdin.readline())
    while time.time() < start_at:
        time.sleep(0.001)
    n, end = 0, start_at + duration
    while time.time() < end:
        client.infer(obs)
        n += 1
    print(json.dumps({"calls": n}), flush=True)


def rtt_rounds(paths: dict[str, tuple[str, str]], kb: int, calls: int, rounds: int = 5) -> dict[str, dict]:
    """Median round trip of each path (name -> (kind, target)), measured in ``rounds`` rounds of
    ``calls / rounds`` calls per path, the order rotating every round, so load that comes and goes on a shared
    machine falls on every path alike. Returns name -> {"median_ms", "rounds_ms": [per-round medians]}."""
    clients = {name: make_client(kind, target, kb) for name, (kind, target) in paths.items()}
    obs = make_obs(kb)
    samples: dict[str, list[float]] = {name: [] for name in paths}
    per_round: dict[str, list[float]] = {name: [] for name in paths}
    names = list(paths)
    per = max(10, calls // rounds)
    try:
        for c in clients.values():
            for _ in range(10):
                c.infer(obs)
        for r in range(rounds):
            for name in names[r % len(names):] + names[:r % len(names)]:
                c, ts = clients[name], []
                for _ in range(per):
                    t = time.perf_counter()
                    c.infer(obs)
                    ts.append((time.perf_counter() - t) * 1e3)
                samples[name] += ts
                per_round[name].append(statistics.median(ts))
    finally:
        for c in clients.values():
            if hasattr(c, "close"):
                c.close()
    return {name: {"median_ms": statistics.median(samples[name]), "rounds_ms": per_round[name]} for name in paths}


def rtt(kind: str, target: str, kb: int, calls: int) -> float:
    client = make_client(kind, target, kb)
    obs = make_obs(kb)
    for _ in range(10):
        client.infer(obs)
    ts = []
    for _ in range(calls):
        t = time.perf_counter()
        client.infer(obs)
        ts.append((time.perf_counter() - t) * 1e3)
    if hasattr(client, "close"):
        client.close()
    return statistics.median(ts)


def process_cpu_s(pid: int) -> float:
    """CPU seconds a process's live threads have run so far, in nanoseconds' resolution (the first field of each
    ``/proc/<pid>/task/<tid>/schedstat``; ``/proc/<pid>/stat`` counts 10 ms ticks, too coarse for a few hundred
    sub-millisecond requests). The servers' threads live as long as the process, so none is missed."""
    total = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[0])
        except (FileNotFoundError, ProcessLookupError):  # a thread that ended meanwhile
            continue
    return total / 1e9


def machine_busy_s() -> float:
    """CPU seconds every core of this machine spent busy so far (user + nice + system, ``/proc/stat``)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return (v[0] + v[1] + v[2]) / os.sysconf("SC_CLK_TCK")


def cpu_per_call(kind: str, target: str, kb: int, calls: int, server_pid: int) -> tuple[float, float]:
    """(client, server) CPU microseconds per call, sequential calls from this process: what one request costs
    the two processes in all their threads (Python and the transport's runtime), the budget that limits
    throughput when clients and server share the cores. Robust to a busy machine where latency is not."""
    client = make_client(kind, target, kb)
    obs = make_obs(kb)
    for _ in range(20):
        client.infer(obs)
    r0, s0 = resource.getrusage(resource.RUSAGE_SELF), process_cpu_s(server_pid)
    for _ in range(calls):
        client.infer(obs)
    r1, s1 = resource.getrusage(resource.RUSAGE_SELF), process_cpu_s(server_pid)
    if hasattr(client, "close"):
        client.close()
    mine = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    return mine / calls * 1e6, (s1 - s0) / calls * 1e6


def throughput(kind: str, target: str, n_clients: int, duration: float, kb: int = 10,
               server_pid: int | None = None, share: dict | None = None) -> float:
    """Acts/s of ``n_clients`` processes; the clock starts once every one is connected and warm (on a loaded
    machine 16 interpreters take many seconds to start). With ``server_pid`` and ``share``, ``share["server"]``
    is the server's part of the machine's busy CPU over the measured window (the rest: clients and others)."""
    procs = [subprocess.Popen([sys.executable, __file__, "--role", "load", "--kind", kind, "--target", target,
                               "--kb", str(kb), "--duration", str(duration)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(n_clients)]
    for p in procs:
        line = p.stdout.readline()
        if "ready" not in line:
            raise RuntimeError(f"a {kind} load process did not start: {line!r}")
    start_at = time.time() + 0.2
    for p in procs:
        p.stdin.write(f"{start_at}\n")
        p.stdin.flush()
    if server_pid is not None and share is not None:
        time.sleep(max(0.0, start_at - time.time()) + 0.1 * duration)
        c0, m0 = process_cpu_s(server_pid), machine_busy_s()
        time.sleep(0.8 * duration)
        c1, m1 = process_cpu_s(server_pid), machine_busy_s()
        share["server"] = (c1 - c0) / max(m1 - m0, 1e-9)
    total = 0
    for p in procs:
        out, _ = p.communicate(timeout=120)
        total += json.loads(out.strip().splitlines()[-1])["calls"]
    return total / duration


def breakdown(target: str, kb: int, calls: int) -> dict:
    """Each step of one act's path, median ms, and its share of the median round trip."""
    from dynamem.protocol import DEFAULT_LIMITS, ActReply, ActRequest, PolicySpec, decode_message, packb

    client = make_client("zenoh", target)
    obs = make_obs(kb)
    spec = PolicySpec(observation={}, action_dim=7, chunk_len=10)
    wire = ActRequest(client.episode_id, 0, obs, {}, ()).to_wire()
    payload = packb(wire)
    reply = ActReply(client.episode_id, 0, np.zeros((10, 7), np.float32),
                     {"queue_ms": 0.0, "infer_ms": 0.0, "memory_ms": 0.0, "total_ms": 0.0}, {}, 1, {})
    reply_bytes = packb(reply.to_wire())

    def med(fn) -> float:
        ts = []
        for _ in range(calls):
            t = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t) * 1e3)
        return statistics.median(ts)

    def server_decode():
        decode_message(payload, ActRequest, DEFAULT_LIMITS).validate(spec)

    parts = {"client_encode": med(lambda: packb(ActRequest(client.episode_id, 0, dict(obs), {}, ()).to_wire())),
             "server_decode_validate": med(server_decode),
             "server_reply_encode": med(lambda: packb(reply.to_wire())),
             "client_reply_decode": med(lambda: decode_message(reply_bytes, ActReply, DEFAULT_LIMITS))}
    for _ in range(10):
        client.act(obs)
    rtts, server = [], []
    for _ in range(calls):
        t = time.perf_counter()
        ch = client.act(obs)
        rtts.append((time.perf_counter() - t) * 1e3)
        server.append(ch.info["timing"]["total_ms"])
    client.close()
    total = statistics.median(rtts)
    parts["server_receipt_to_reply"] = statistics.median(server)
    parts["server_other"] = max(0.0, parts["server_receipt_to_reply"] - parts["server_decode_validate"]
                                - parts["server_reply_encode"])
    parts["transport_and_wakeups"] = max(0.0, total - parts["client_encode"] - parts["client_reply_decode"]
                                         - parts["server_receipt_to_reply"])
    out = {"rtt_ms": round(total, 4)}
    for k, v in parts.items():
        out[f"{k}_ms"] = round(v, 4)
        out[f"{k}_share"] = round(v / total, 3)
    return out


def wait_port(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


# ------------------------------------------------------------------ servers
def start(cmd: list[str], ready: str | None = "ready"):
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    if ready:
        line = p.stdout.readline()
        if ready not in line:
            raise RuntimeError(f"{cmd} did not start: {line!r}")
    return p


def start_dynamem(backbone: str, *extra: str) -> tuple[subprocess.Popen, str]:
    port, ns = free_port(), f"bench{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{port}"
    p = start([sys.executable, "-m", "dynamem.cli", "serve", backbone, "--listen", endpoint, "--namespace", ns,
               "--name", "bench", "--log-format", "json", *extra], ready="serving")
    return p, f"{endpoint},{ns},bench"


def stop(p: subprocess.Popen) -> None:
    p.terminate()
    try:
        p.wait(15)
    except subprocess.TimeoutExpired:
        p.kill()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", choices=("bench", "ws-server", "ws-mlp-server", "tcp-server", "bare-server", "load"),
                    default="bench")
    ap.add_argument("--port", type=int)
    ap.add_argument("--kind")
    ap.add_argument("--target")
    ap.add_argument("--kb", type=int, default=10)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="fewer calls and shorter load phases")
    ap.add_argument("--skip-compute", action="store_true", help="skip the compute-bound batching section")
    ap.add_argument("--reply-bytes", type=int, default=400)
    ap.add_argument("--threads", type=int, default=2, help="(ws-mlp-server) torch intra-op threads")
    a = ap.parse_args()
    if a.role == "ws-server":
        return run_ws_server(a.port)
    if a.role == "tcp-server":
        return run_tcp_server(a.port)
    if a.role == "ws-mlp-server":
        return run_ws_mlp_server(a.port, 512, 24, a.threads)
    if a.role == "bare-server":
        endpoint, key = a.target.split(",")
        return run_bare_zenoh_server(endpoint, key, a.reply_bytes)
    if a.role == "load":
        return run_load(a.kind, a.target, a.kb, a.duration)

    calls, dur = (50, 2.0) if a.quick else (a.calls, a.duration)
    out: dict = {"load_avg_start": list(os.getloadavg())}
    from dynamem.protocol import ActReply, packb

    reply_bytes = len(packb(ActReply("bench-episode", 0, np.zeros((10, 7), np.float32),
                                     {"queue_ms": 0.0, "infer_ms": 0.0, "memory_ms": 0.0, "total_ms": 0.0},
                                     {}, 1, {}).to_wire()))
    ws_port, tcp_port, bare_port = free_port(), free_port(), free_port()
    bare_target = f"tcp/127.0.0.1:{bare_port},bench/bare/{uuid.uuid4().hex[:6]}"
    ws = start([sys.executable, __file__, "--role", "ws-server", "--port", str(ws_port)], ready=None)
    tcp = start([sys.executable, __file__, "--role", "tcp-server", "--port", str(tcp_port)])
    bare = start([sys.executable, __file__, "--role", "bare-server", "--target", bare_target,
                  "--reply-bytes", str(reply_bytes)])
    zen, target = start_dynamem("noop")
    shm, shm_target = start_dynamem("noop", "--zenoh-shm")
    try:
        wait_port(ws_port)
        for kb, tag in ((400, "400k"), (10, "10k")):
            got = rtt_rounds({"zenoh": ("zenoh", target), "bare_zenoh": ("bare", bare_target),
                              "ws": ("ws", str(ws_port)), "tcp": ("tcp", str(tcp_port))}, kb, calls)
            for name, r in got.items():
                out[f"{name}_rtt_ms_{tag}"] = r["median_ms"]
            # the ratio in each round (same minute, rotating order): its spread is the run's noise
            out[f"ratio_vs_ws_{tag}_rounds"] = [round(a / b, 3) for a, b in zip(got["zenoh"]["rounds_ms"],
                                                                                 got["ws"]["rounds_ms"])]
            out[f"overhead_vs_bare_zenoh_{tag}_rounds"] = [
                round(a / b, 3) for a, b in zip(got["zenoh"]["rounds_ms"], got["bare_zenoh"]["rounds_ms"])]
            out[f"ratio_vs_ws_{tag}"] = out[f"zenoh_rtt_ms_{tag}"] / out[f"ws_rtt_ms_{tag}"]
            out[f"ratio_vs_tcp_{tag}"] = out[f"zenoh_rtt_ms_{tag}"] / out[f"tcp_rtt_ms_{tag}"]
            out[f"overhead_vs_bare_zenoh_{tag}"] = out[f"zenoh_rtt_ms_{tag}"] / out[f"bare_zenoh_rtt_ms_{tag}"]
            out[f"breakdown_{tag}"] = breakdown(target, kb, calls)
        try:  # SHM is off by default (docs/operations.md); a lost reply here is reported, not fatal
            out["zenoh_rtt_ms_400k_shm"] = rtt("zenoh", shm_target, 400, calls)
            out["shm_saving_ms_400k"] = out["zenoh_rtt_ms_400k"] - out["zenoh_rtt_ms_400k_shm"]
            out["ratio_vs_ws_400k_shm"] = out["zenoh_rtt_ms_400k_shm"] / out["ws_rtt_ms_400k"]
        except DynamemError as exc:
            out["zenoh_rtt_ms_400k_shm"] = None
            out["shm_error"] = f"{type(exc).__name__}: {exc}"
        cpu: dict = {}
        for kind, tgt, pid in (("zenoh", target, zen.pid), ("bare", bare_target, bare.pid),
                               ("ws", str(ws_port), ws.pid)):
            cpu[f"{kind}_client_us"], cpu[f"{kind}_server_us"] = cpu_per_call(kind, tgt, 10, 3 * calls, pid)
        cpu["zenoh_vs_bare_total"] = ((cpu["zenoh_client_us"] + cpu["zenoh_server_us"])
                                      / (cpu["bare_client_us"] + cpu["bare_server_us"]))
        cpu["bare_vs_ws_total"] = ((cpu["bare_client_us"] + cpu["bare_server_us"])
                                   / (cpu["ws_client_us"] + cpu["ws_server_us"]))
        out["cpu_per_act_10k"] = cpu
        for n in (1, 4, 16):
            out[f"throughput_zenoh_{n}"] = throughput("zenoh", target, n, dur)
            out[f"throughput_ws_{n}"] = throughput("ws", str(ws_port), n, dur)
            out[f"throughput_ratio_vs_ws_{n}"] = out[f"throughput_zenoh_{n}"] / out[f"throughput_ws_{n}"]
        # the ceiling of that ratio for any server on Zenoh from Python: the bare floor's own throughput
        out["throughput_bare_zenoh_16"] = throughput("bare", bare_target, 16, dur)
        out["bare_throughput_ratio_vs_ws_16"] = out["throughput_bare_zenoh_16"] / out["throughput_ws_16"]
        out["throughput_vs_bare_zenoh_16"] = out["throughput_zenoh_16"] / out["throughput_bare_zenoh_16"]
    finally:
        for p in (ws, tcp, bare, zen, shm):
            stop(p)
    out["targets"] = {"ratio_vs_ws_400k": "<= 0.8", "ratio_vs_ws_10k": "<= 1.5", "ratio_vs_tcp_400k": "<= 2",
                      "overhead_vs_bare_zenoh_10k": "<= 1.3", "overhead_vs_bare_zenoh_400k": "<= 1.3",
                      "throughput_ratio_vs_ws_16": ">= 1.0", "batching_speedup_16": ">= 3"}
    out["machine"] = {"cpus": os.cpu_count()}
    if a.skip_compute:
        out["load_avg_end"] = list(os.getloadavg())
        print(json.dumps(_rounded(out)))
        return
    for net, (width, depth) in (("", (512, 24)), ("_wide", (4096, 3))):
        compute = ("--arg", f"width={width}", "--arg", f"depth={depth}", "--arg", "threads=1", "--workers", "2")
        for tag, mb in (("unbatched", "1"), ("batched", "16")):
            srv, target = start_dynamem("mlp", *compute, "--max-batch", mb, "--max-wait-ms", "5")
            try:
                share: dict = {}
                out[f"compute_throughput{net}_{tag}_16"] = throughput("zenoh", target, 16, dur * 1.5,
                                                                      server_pid=srv.pid, share=share)
                out[f"compute_server_cpu_share{net}_{tag}_16"] = share.get("server")
            finally:
                stop(srv)
        out[f"batching_speedup_16{net}"] = (out[f"compute_throughput{net}_batched_16"]
                                            / out[f"compute_throughput{net}_unbatched_16"])
    for threads in (1, 2):  # the baseline gets its better thread count (2 threads thrash on a loaded machine)
        port = free_port()
        ws = start([sys.executable, __file__, "--role", "ws-mlp-server", "--port", str(port),
                    "--threads", str(threads)], ready=None)
        try:
            wait_port(port)
            share = {}
            out[f"openpi_compute_throughput_16_threads{threads}"] = throughput("ws", str(port), 16, dur * 1.5,
                                                                               server_pid=ws.pid, share=share)
            out[f"openpi_compute_server_cpu_share_16_threads{threads}"] = share.get("server")
        finally:
            stop(ws)
    out["openpi_compute_throughput_16"] = max(out["openpi_compute_throughput_16_threads1"],
                                              out["openpi_compute_throughput_16_threads2"])
    out["batched_vs_openpi_16"] = out["compute_throughput_batched_16"] / out["openpi_compute_throughput_16"]
    out["backbone_alone_batch16_per_s"] = backbone_alone_batch16(512, 24)
    out["serving_efficiency_16"] = out["compute_throughput_batched_16"] / out["backbone_alone_batch16_per_s"]
    out["targets"].update({"batched_vs_openpi_16": ">= 3", "serving_efficiency_16": ">= 0.8"})
    out["load_avg_end"] = list(os.getloadavg())
    print(json.dumps(_rounded(out)))


def _rounded(out: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


if __name__ == "__main__":
    main()
