"""Multi-host for real: a router, two replicas and a client, each in a network namespace of its own (its own
stack, its own loopback), joined by veth links to the router's namespace; then a link is cut.

    client 10.77.3.2 ──veth── 10.77.3.1 ┐
                                         router (dynamem router, listening on its three link addresses)
    replica s1 10.77.1.2 ──veth── 10.77.1.1 ┤
    replica s2 10.77.2.2 ──veth── 10.77.2.1 ┘

The replicas listen on their own loopback only (the default) and connect out to the router; the client knows
only the router. The client runs episodes of act calls (fixed observations, `--max-batch 1`, so each chunk is
a function of its observation bit for bit) and retries an episode from its start on another replica after an
infrastructure failure, as `dynamem eval` does. Cutting the router's link to the replica holding an episode
(``ip link set ... down``: no FIN, no RST, the packets just stop) ends that episode with a typed failure once
Zenoh's lease expires (2 s here, set through ``--zenoh-config``), inside the client's 6 s timeout; it is run
again on the other replica, and the results equal those of the run before the cut. Bringing the link back up,
the cut replica reconnects to the router and is discovered again.

Needs root (to create namespaces and veth links: CAP_NET_ADMIN and CAP_SYS_ADMIN) and `unshare`, `nsenter`,
`ip`; skipped with the reason otherwise. Nothing touches the host's own network namespace: the veth pairs are
created inside the router's namespace and their peers moved straight into the others.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
import uuid

import pytest

LEASE = {"transport": {"link": {"tx": {"lease": 2000, "keep_alive": 4}}}}
TIMEOUT_S = 6.0


def _netns_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root to build network namespaces with veth links (CAP_NET_ADMIN, CAP_SYS_ADMIN)"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"needs `{tool}` (util-linux / iproute2) to build network namespaces"
    try:
        r = subprocess.run(["unshare", "-n", "sh", "-c", "ip link add name dmva type veth peer name dmvb && ip link del dmva"],
                           capture_output=True, text=True, timeout=20, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot run unshare -n here: {exc}"
    if r.returncode != 0:
        return f"cannot create a veth pair in a new network namespace here: {r.stderr.strip()[:200]}"
    return None


REASON = _netns_reason()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(REASON is not None, reason=REASON or "")]


class Host:
    """A network namespace held by a ``sleep`` process; commands run in it through ``nsenter -t PID -n``."""

    def __init__(self, name: str):
        self.name = name
        self.holder = subprocess.Popen(["unshare", "-n", "sleep", "600"])
        self.procs: list[subprocess.Popen] = []
        deadline = time.monotonic() + 10
        while os.readlink(f"/proc/{self.holder.pid}/ns/net") == os.readlink("/proc/self/ns/net"):
            if time.monotonic() > deadline:  # unshare has not exec'd sleep in its new namespace yet
                raise RuntimeError(f"{name}: no new network namespace")
            time.sleep(0.01)
        self.sh("ip link set lo up")

    @property
    def wrap(self) -> list[str]:
        return ["nsenter", "-t", str(self.holder.pid), "-n"]

    def sh(self, cmd: str) -> str:
        r = subprocess.run([*self.wrap, "sh", "-c", cmd], capture_output=True, text=True, timeout=20, check=False)
        if r.returncode != 0:
            raise RuntimeError(f"{self.name}: `{cmd}` failed: {r.stderr.strip()}")
        return r.stdout

    def spawn(self, argv: list[str], log) -> subprocess.Popen:
        p = subprocess.Popen([*self.wrap, *argv], stdout=subprocess.PIPE, stderr=log, text=True,
                             env={**os.environ, "LP_NUM_THREADS": "1"})
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in (*self.procs, self.holder):
            if p.poll() is None:
                p.kill()
                p.wait(10)


class Lines:
    """A process's stdout lines, pumped by a thread, awaited with deadlines."""

    def __init__(self, proc: subprocess.Popen):
        self._q: queue.Queue = queue.Queue()

        def pump():
            for line in proc.stdout:
                self._q.put(line)
            self._q.put(None)

        threading.Thread(target=pump, daemon=True).start()

    def wait(self, pred, what: str, timeout_s: float = 60.0):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._q.get(timeout=max(0.001, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {what} within {timeout_s} s") from None
            assert line is not None, f"the process ended before {what}"
            if pred(line):
                return line

    def event(self, kind: str, timeout_s: float = 60.0) -> dict:
        line = self.wait(lambda s: s.startswith("{") and json.loads(s).get("event") == kind, f"a {kind!r} event",
                         timeout_s)
        return json.loads(line)


CLIENT = r'''
import hashlib, json, sys, time, uuid
import numpy as np
from dynamem.client import PolicyClient
from dynamem.protocol import EpisodeLost, NoServerFound, Overloaded, RequestTimeout, ServerGone
from dynamem.protocol.transport import ZenohOptions

ns, router, conf, timeout, n_episodes, steps = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4]), \
    int(sys.argv[5]), int(sys.argv[6])
INFRA = (ServerGone, RequestTimeout, EpisodeLost, NoServerFound, Overloaded)
say = lambda **ev: print(json.dumps(ev), flush=True)
c = PolicyClient("builtin", namespace=ns, timeout_s=timeout, discover_timeout_s=30, pick_seed=3,
                 zenoh=ZenohOptions(mode="client", connect=(router,), config_file=conf))
for rnd in ("ref", "run"):
    say(event="round", round=rnd)
    sys.stdin.readline()  # the test says when to go on
    digests = {}
    for ep in range(n_episodes):
        for attempt in range(4):
            try:
                c.begin(f"{rnd}-{ep}-{attempt}-{uuid.uuid4().hex[:6]}")
                h = hashlib.sha256()
                for t in range(steps):
                    obs = {"observation/state": np.random.default_rng(1000 * ep + t).standard_normal(8)
                           .astype(np.float32), "debug/sleep_ms": np.array(40.0)}
                    h.update(c.act(obs).actions.tobytes())
                    if t == 1:
                        say(event="acting", round=rnd, episode=ep, server=c.episode_server_id)
                c.end()
                digests[ep] = h.hexdigest()
                say(event="episode", round=rnd, episode=ep, server=c.episode_server_id, attempt=attempt)
                break
            except INFRA as exc:
                say(event="failure", round=rnd, episode=ep, server=c.episode_server_id, error=type(exc).__name__,
                    at=time.time(), message=str(exc)[:300])
                c.switch_server()
    say(event="done", round=rnd, digests=digests)
say(event="round", round="reconnect")
sys.stdin.readline()
t0, ids = time.time(), []
while time.time() - t0 < 40 and len(ids) < 2:
    ids = sorted(k.server_id for k in c.transport.discover(ns, "builtin", 1.0))
    time.sleep(0.2)
say(event="servers", ids=ids, after_s=round(time.time() - t0, 2))
c.close()
'''


def test_two_replicas_and_a_client_on_veth_links_through_a_router_then_a_link_is_cut(tmp_path):
    conf = tmp_path / "lease.json5"
    conf.write_text(json.dumps(LEASE))
    hosts: dict[str, Host] = {}
    logs = []

    def log(name: str):
        f = open(tmp_path / f"{name}.log", "w")  # noqa: SIM115 - closed at the end
        logs.append(f)
        return f

    try:
        for name in ("router", "s1", "s2", "client"):
            hosts[name] = Host(name)
        r = hosts["router"]
        for i, peer in enumerate(("s1", "s2", "client"), 1):
            r.sh(f"ip link add name r-{peer} type veth peer name eth0 netns {hosts[peer].holder.pid} && "
                 f"ip addr add 10.77.{i}.1/24 dev r-{peer} && ip link set r-{peer} up")
            hosts[peer].sh(f"ip addr add 10.77.{i}.2/24 dev eth0 && ip link set eth0 up")
        py = [sys.executable, "-m", "dynamem.cli"]
        listen = [w for i in (1, 2, 3) for w in ("--listen", f"tcp/10.77.{i}.1:7447")]
        router = r.spawn([*py, "router", *listen, "--zenoh-config", str(conf)], log("router"))
        Lines(router).wait(lambda s: "zenoh router on" in s, "the router's start-up line")
        ns = f"n{uuid.uuid4().hex[:6]}"
        for i, name in ((1, "s1"), (2, "s2")):
            sp = hosts[name].spawn([*py, "serve", "builtin", "--namespace", ns, "--server-id", name,
                                    "--connect", f"tcp/10.77.{i}.1:7447", "--zenoh-config", str(conf),
                                    "--arg", "allow_sleep=true", "--max-batch", "1"], log(name))
            Lines(sp).wait(lambda s: s.startswith("serving "), f"{name}'s serving line")
        cl = hosts["client"]
        proc = subprocess.Popen([*cl.wrap, sys.executable, "-c", CLIENT, ns, "tcp/10.77.3.1:7447", str(conf),
                                 str(TIMEOUT_S), "8", "10"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=log("client"), text=True)
        cl.procs.append(proc)
        out = Lines(proc)

        out.event("round")
        proc.stdin.write("go\n")
        proc.stdin.flush()
        ref = out.event("done", 120)
        out.event("round")
        proc.stdin.write("go\n")
        proc.stdin.flush()
        acting = out.event("acting", 60)   # an episode under way: cut its replica's link
        victim = acting["server"]
        cut_at = time.time()
        r.sh(f"ip link set r-{victim} down")
        failure = out.event("failure", 30)
        run = out.event("done", 120)
        out.event("round")
        r.sh(f"ip link set r-{victim} up")
        proc.stdin.write("go\n")
        proc.stdin.flush()
        servers = out.event("servers", 60)
        assert proc.wait(30) == 0
    finally:
        for h in hosts.values():
            h.close()
        for f in logs:
            f.close()

    assert failure["episode"] == acting["episode"] and failure["server"] == victim
    assert failure["error"] in ("ServerGone", "RequestTimeout"), failure
    took = failure["at"] - cut_at
    assert took < TIMEOUT_S + 2.0, f"the cut episode failed {took:.1f} s after the cut: that is a hang"
    assert run["digests"] == ref["digests"], "every episode, with the actions of the run before the cut"
    assert servers["ids"] == ["s1", "s2"], f"the cut replica reconnects once its link is back: {servers}"
    router_log = (tmp_path / "router.log").read_text()
    assert router_log.count("non-loopback endpoint") == 3, router_log  # each link address is logged as exposed
    print(f"\nnetns link cut: {failure['error']} {took:.2f} s after the cut (lease 2 s, client timeout "
          f"{TIMEOUT_S:g} s); the cut replica discovered again {servers['after_s']} s after the link came back")
