"""Replicas of one policy behind a real `dynamem router` process (everything on 127.0.0.1).

- each episode goes to the least-loaded replica (health queue depth, then live episodes, then a seeded
  tie-break) and stays there for all its acts and its end;
- a replica that drains (SIGTERM) finishes its live episode, takes no new one and exits once it has ended;
- a client process that vanishes: its episode is evicted after the server's TTL, and a draining server does not
  wait for it past that;
- kill -9 a replica under load: every in-flight episode ends with ``ServerGone`` well inside the client's
  timeout (no hang), is run again from its start on the other replica, and the results equal those of a run
  without the kill;
- kill the router and start it again on the same port: clients and replicas reconnect and the episodes go on.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
from dynamem.client import PolicyClient
from dynamem.client.launch import RouterProcess
from dynamem.protocol import (
    EpisodeLost,
    NoServerFound,
    Overloaded,
    RequestTimeout,
    ResetRequest,
    ServerGone,
    packb,
)
from dynamem.protocol.transport import ZenohOptions

INFRA = (ServerGone, RequestTimeout, EpisodeLost, NoServerFound, Overloaded)
TIMEOUT_S = 8.0      # the clients' per-request timeout: a failure must come well inside it
DEADLINE_S = 60.0    # no test step waits longer (a hang fails the test instead of blocking the suite)


def until(pred, what: str, timeout_s: float = DEADLINE_S, *, log=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}" + (f"; log:\n{log()}" if log else ""))
        time.sleep(0.05)


@pytest.fixture
def router():
    r = RouterProcess()
    r.start()
    yield r
    r.stop()


def replicas(server_factory, router: RouterProcess, n: int, *extra: str, ns: str | None = None) -> list:
    """``n`` builtin replicas of one policy that know only the router, started together."""
    ns = ns or f"r{uuid.uuid4().hex[:8]}"
    sps = [server_factory("builtin", "--connect", router.endpoint, "--arg", "allow_sleep=true", *extra,
                          namespace=ns, wait=False) for _ in range(n)]
    for sp in sps:
        sp.wait_ready()
    return sps


def client(router: RouterProcess, ns: str, **kw) -> PolicyClient:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("discover_timeout_s", 30.0)
    return PolicyClient("builtin", namespace=ns, zenoh=ZenohOptions(mode="client", connect=(router.endpoint,)), **kw)


def obs_for(episode: int, step: int, sleep_ms: float = 0.0) -> dict:
    rng = np.random.default_rng(1000 * episode + step)
    obs = {"observation/state": rng.standard_normal(8).astype(np.float32)}
    if sleep_ms:
        obs["debug/sleep_ms"] = np.array(sleep_ms)
    return obs


class EpisodeLoop:
    """A client running episodes of ``steps`` act calls (observations fixed by episode and step), each retried
    from its start on another replica after an infrastructure failure, as `dynamem eval` does."""

    def __init__(self, c: PolicyClient, episodes, steps: int, sleep_ms: float = 0.0, max_retries: int = 2,
                 progress=None):
        self.c, self.episodes, self.steps, self.sleep_ms = c, list(episodes), steps, sleep_ms
        self.max_retries, self.progress = max_retries, progress
        self.results: dict[int, np.ndarray] = {}
        self.servers: dict[int, str] = {}
        self.failures: list[tuple[int, str, float, str | None]] = []  # (episode, error class, at, server)
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            for ep in self.episodes:
                self._episode(ep)
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test's check
            self.error = exc

    def _episode(self, ep: int) -> None:
        for attempt in range(self.max_retries + 1):
            try:
                self.c.begin(f"ep{ep}-a{attempt}-{uuid.uuid4().hex[:6]}", seed=ep)
                acts, seen = [], set()
                for t in range(self.steps):
                    chunk = self.c.act(obs_for(ep, t, self.sleep_ms))
                    acts.append(chunk.actions)
                    seen.add(chunk.info["server_id"])
                    if self.progress is not None:
                        self.progress()
                self.c.end()
            except INFRA as exc:
                self.failures.append((ep, type(exc).__name__, time.monotonic(), self.c.episode_server_id))
                self.c.switch_server()
                continue
            assert seen == {self.c.episode_server_id}, f"episode {ep} moved between replicas: {seen}"
            self.results[ep] = np.stack(acts)
            self.servers[ep] = self.c.episode_server_id
            return
        raise AssertionError(f"episode {ep} failed {self.max_retries + 1} times: {self.failures}")


def run_loops(loops: list[EpisodeLoop], during=None) -> None:
    threads = [threading.Thread(target=lp.run, daemon=True) for lp in loops]
    for t in threads:
        t.start()
    if during is not None:
        during()
    for t in threads:
        t.join(DEADLINE_S)
        assert not t.is_alive(), "an episode loop hung"
    for lp in loops:
        if lp.error is not None:
            raise lp.error


def same_results(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------------------------------------ tests
def test_each_episode_goes_to_the_least_loaded_replica_and_stays_there(server_factory, router):
    a, b = replicas(server_factory, router, 2, "--workers", "1", "--max-batch", "1")
    ns = a.namespace
    busy = [client(router, ns, server_id=a.server_id) for _ in range(2)]
    for c in busy:
        c.begin()
    threads = [threading.Thread(target=c.act, args=(obs_for(0, 0, 2500.0),), daemon=True) for c in busy]
    for t in threads:
        t.start()
    monitor = client(router, ns, server_id=a.server_id)
    until(lambda: monitor.health().queue_depth == 1, "one act queued on replica a")
    picker = client(router, ns)
    for ep in range(3):  # a's queue is longer: every episode goes to b, all its acts too
        picker.begin()
        assert {picker.act(obs_for(ep, t)).info["server_id"] for t in range(3)} == {b.server_id}
        picker.end()
    for t in threads:
        t.join(DEADLINE_S)

    # idle replicas: the tie-break is random, reproducible with a seed, and spreads episodes over both
    def picks(seed: int) -> list[str]:
        c = client(router, ns, pick_seed=seed)
        out = []
        for _ in range(12):
            c.begin()
            out.append(c.episode_server_id)
            c.end()
        c.close()
        return out

    for c in (*busy, monitor):
        c.end()
    first, again = picks(7), picks(7)
    assert first == again, "the same pick_seed gives the same sequence of replicas"
    assert set(first) == {a.server_id, b.server_id}
    for c in (*busy, monitor, picker):
        c.close()


def test_a_draining_replica_finishes_its_episode_and_takes_no_new_ones(server_factory, router):
    a, b = replicas(server_factory, router, 2, "--drain-timeout", "30")
    ns = a.namespace
    c1 = client(router, ns)
    c1.begin()
    c1.act(obs_for(0, 0))
    victim, other = (a, b) if c1.episode_server_id == a.server_id else (b, a)
    victim.drain()  # SIGTERM
    until(lambda: [k.server_id for k in c1.transport.discover(ns, "builtin", 1.0)] == [other.server_id],
          "the draining replica leaves discovery", 20.0, log=lambda: victim.output() + str(c1.transport._alive))
    assert c1.health().status == "draining"
    for t in range(1, 6):  # its live episode goes on there
        assert c1.act(obs_for(0, t)).info["server_id"] == victim.server_id
    c2 = client(router, ns)
    for _ in range(3):  # new episodes go to the other replica
        c2.begin()
        assert c2.episode_server_id == other.server_id
        c2.end()
    assert victim.running(), "a draining replica waits for its live episode"
    assert c1.end()["steps"] == 6
    assert victim.proc.wait(DEADLINE_S) == 0, victim.output()
    assert "drained" in victim.output()
    c1.begin()  # the client's next episode: the remaining replica
    assert c1.episode_server_id == other.server_id
    for c in (c1, c2):
        c.close()


VANISHING_CLIENT = """
import sys, time
import numpy as np
from dynamem.client import PolicyClient
from dynamem.protocol.transport import ZenohOptions
c = PolicyClient("builtin", namespace=sys.argv[1], zenoh=ZenohOptions(mode="client", connect=(sys.argv[2],)))
c.begin()
c.act({"observation/state": np.zeros(8, np.float32)})
print("ready", flush=True)
time.sleep(120)
"""


def test_a_vanished_client_is_evicted_after_the_ttl_and_does_not_hold_a_drain(server_factory, router):
    (sp,) = replicas(server_factory, router, 1, "--ttl", "2", "--drain-timeout", "30")
    proc = subprocess.Popen([sys.executable, "-c", VANISHING_CLIENT, sp.namespace, router.endpoint],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        monitor = client(router, sp.namespace)
        assert monitor.health().episodes == 1
        proc.kill()  # the client vanishes without ending its episode
        proc.wait(10)
        t0 = time.monotonic()
        sp.drain()   # the drain has one live episode, whose client is gone
        until(lambda: not sp.running(), "the drain to end once the vanished episode is evicted", 25.0)
        waited = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    out = sp.output()
    assert sp.proc.returncode == 0, out
    assert "episode evicted" in out and "drained" in out
    assert 1.5 < waited < 20.0, f"evicted after the 2 s TTL (and its janitor period), not the 30 s drain: {waited}"


def test_kill_9_a_replica_under_load(server_factory, router):
    # --max-batch 1: a chunk then depends only on its observation, bit for bit (a batched matrix product's
    # float sums depend on the batch's size, which the kill changes)
    a, b = replicas(server_factory, router, 2, "--max-batch", "1")
    ns = a.namespace
    episodes = [list(range(i, 24, 4)) for i in range(4)]  # 4 clients x 6 episodes x 8 acts
    reference = [EpisodeLoop(client(router, ns, pick_seed=i), eps, steps=8) for i, eps in enumerate(episodes)]
    run_loops(reference)
    expect = {k: v for lp in reference for k, v in lp.results.items()}
    assert len(expect) == 24 and not any(lp.failures for lp in reference)

    done = [0]
    lock = threading.Lock()

    def tick() -> None:
        with lock:
            done[0] += 1

    loops = [EpisodeLoop(client(router, ns, pick_seed=10 + i), eps, steps=8, sleep_ms=15.0, progress=tick)
             for i, eps in enumerate(episodes)]
    killed: dict[str, float] = {}

    def kill_when_loaded() -> None:
        until(lambda: done[0] >= 40, "a quarter of the acts done")
        probe = client(router, ns, server_id=a.server_id)
        until(lambda: probe.health().episodes >= 1, "replica a holding live episodes")
        killed["at"] = time.monotonic()
        a.kill()
        probe.close(end_episode=False)

    run_loops(loops, during=kill_when_loaded)
    got = {k: v for lp in loops for k, v in lp.results.items()}
    failures = [f for lp in loops for f in lp.failures]
    assert same_results(got, expect), "every episode recorded, with the actions of the run without the kill"
    assert failures, "the kill hit episodes in flight"
    assert {f[1] for f in failures} == {"ServerGone"}, failures
    assert {f[3] for f in failures} == {a.server_id}, failures
    latency = [f[2] - killed["at"] for f in failures]
    assert max(latency) < TIMEOUT_S / 2, f"ServerGone {latency} s after the kill: not a wait for the timeout"
    assert all(s == b.server_id for lp in loops for ep, s in lp.servers.items()
               if any(f[0] == ep for f in lp.failures)), "each retried episode finished on the other replica"
    print(f"\nkill -9 under load: {len(failures)} episode(s) retried; ServerGone "
          f"{1e3 * min(latency):.0f}-{1e3 * max(latency):.0f} ms after the kill")
    for lp in (*reference, *loops):
        lp.c.close()


def test_a_frozen_replica_times_out_and_its_episode_moves_to_the_other(server_factory, router):
    """SIGSTOP a replica mid-episode (a hung process: its links stay open, nothing answers): the act ends with
    ``RequestTimeout`` after the client's timeout (not a hang), the episode is run again on the other replica
    with the same results, and the next episodes skip the frozen one without waiting for its health."""
    a, b = replicas(server_factory, router, 2, "--max-batch", "1")
    ns = a.namespace
    ref = EpisodeLoop(client(router, ns, pick_seed=1), range(4), steps=6)
    run_loops([ref])
    done = [0]

    def tick() -> None:
        done[0] += 1

    loop = EpisodeLoop(client(router, ns, pick_seed=1, timeout_s=2.0), range(4), steps=6, sleep_ms=20.0,
                       progress=tick)
    frozen: dict[str, object] = {}

    def freeze() -> None:
        until(lambda: done[0] >= 2, "the first episode under way")
        victim = a if loop.c.episode_server_id == a.server_id else b
        frozen["sp"], frozen["at"] = victim, time.monotonic()
        victim.send_signal(signal.SIGSTOP)

    try:
        t0 = time.monotonic()
        run_loops([loop], during=freeze)
        took = time.monotonic() - t0
    finally:
        if "sp" in frozen:
            frozen["sp"].send_signal(signal.SIGCONT)
    victim = frozen["sp"]
    assert same_results(loop.results, ref.results)
    assert [(f[0], f[1], f[3]) for f in loop.failures] == [(0, "RequestTimeout", victim.server_id)], loop.failures
    assert 1.9 < loop.failures[0][2] - frozen["at"] < 6.0, "failed after the 2 s timeout (+ the gone check)"
    assert set(loop.servers.values()) == {a.server_id, b.server_id} - {victim.server_id}
    assert took < 15.0, f"later begins do not wait for the frozen replica's health: {took:.1f} s"
    print(f"\nSIGSTOP: RequestTimeout {loop.failures[0][2] - frozen['at']:.2f} s after the freeze (timeout 2 s); "
          f"4 episodes in {took:.1f} s")
    for lp in (ref, loop):
        lp.c.close()


def test_router_restart_clients_reconnect_and_continue(server_factory, router):
    a, b = replicas(server_factory, router, 2, "--max-batch", "1")
    ns = a.namespace
    episodes = [list(range(i, 16, 2)) for i in range(2)]  # 2 clients x 8 episodes x 8 acts
    reference = [EpisodeLoop(client(router, ns, pick_seed=i), eps, steps=8) for i, eps in enumerate(episodes)]
    run_loops(reference)
    expect = {k: v for lp in reference for k, v in lp.results.items()}
    done = [0]

    def tick() -> None:
        done[0] += 1

    total = sum(len(eps) for eps in episodes) * 8
    loops = [EpisodeLoop(client(router, ns, pick_seed=i), eps, steps=8, sleep_ms=40.0, progress=tick,
                         max_retries=3) for i, eps in enumerate(episodes)]
    timing: dict[str, float] = {}
    acts_at: dict[str, int] = {}

    def restart_router() -> None:
        until(lambda: done[0] >= 20, "some acts done")
        timing["killed"] = time.monotonic()
        acts_at["killed"] = done[0]
        router.kill()
        time.sleep(0.5)
        acts_at["down"] = done[0]
        router.restart()
        timing["back"] = time.monotonic()
        acts_at["back"] = done[0]

    run_loops(loops, during=restart_router)
    got = {k: v for lp in loops for k, v in lp.results.items()}
    failures = [f for lp in loops for f in lp.failures]
    assert router.starts == 2
    # the router died mid-run (so the test tested something) and acts completed after it came back
    assert acts_at["killed"] < total and done[0] > acts_at["back"], (acts_at, done[0], total)
    assert same_results(got, expect), "every episode recorded, with the actions of the run without the restart"
    # an act whose query was in flight through the dead router fails and its episode is rerun; whether one was
    # in flight at the instant of the kill is a matter of timing, so only *when* failures happen is asserted
    assert all(f[2] >= timing["killed"] for f in failures), (failures, timing)
    assert a.running() and b.running()
    print(f"\nrouter restart: {len(failures)} episode attempt(s) failed and were retried "
          f"({sorted({f[1] for f in failures})}); router down {timing['back'] - timing['killed']:.2f} s; "
          f"acts done at kill/restart/end {acts_at['killed']}/{acts_at['back']}/{done[0]} of {total}")
    for lp in (*reference, *loops):
        lp.c.close()


def test_router_refuses_an_all_interfaces_listen_without_allow_remote():
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "router", "--listen", "tcp/0.0.0.0:7447"],
                       capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode != 0 and "--allow-remote" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_server_process_kinds_of_stop(server_factory):
    """ServerProcess.stop() (SIGINT) ends a server with a live episode at once; drain() (SIGTERM) waits."""
    sp = server_factory("builtin", "--drain-timeout", "30")
    c = PolicyClient(sp.name, namespace=sp.namespace, zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)))
    c.begin()
    t0 = time.monotonic()
    assert sp.stop() == 0
    assert time.monotonic() - t0 < 10.0 and "draining" not in sp.output()
    c.close()


def test_drain_in_process_serves_live_episodes_and_hides_the_server(inproc_factory):
    """The same drain without Zenoh (PolicyServer.drain + InProcessTransport): discovery stops listing the
    server, a begin that still reaches it is refused with ``overloaded``, the live episode is served to its end,
    then drain returns."""
    server, transport = inproc_factory()
    c = PolicyClient("builtin", namespace="inproc", transport=transport)
    c.begin()
    c.act(obs_for(0, 0))
    left: list[int] = []
    t = threading.Thread(target=lambda: left.append(server.drain(timeout_s=30)), daemon=True)
    t.start()
    until(lambda: not server.advertised, "the drain to start")
    assert transport.discover("inproc", "builtin", 0.1) == [] and server.accepting
    other = PolicyClient("builtin", namespace="inproc", transport=transport, server_id=server.keys.server_id,
                         discover_timeout_s=0.2)
    with pytest.raises(NoServerFound):
        other.begin()
    with pytest.raises(Overloaded, match="draining"):  # a begin that still reaches it (raced the withdrawal)
        transport.request(server.keys, "reset", packb(ResetRequest("late", "begin").to_wire()), 5.0)
    assert c.act(obs_for(0, 1)).actions.shape == (10, 7) and c.health().status == "draining"
    assert t.is_alive()
    assert c.end()["steps"] == 2
    t.join(10)
    assert left == [0]
