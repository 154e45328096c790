"""The serving core. Server logic (answers, batching rules, sessions, bad input, overload) runs in-process
through the transport seam: the real PolicyServer's handlers, queue and workers, no Zenoh. What only processes show
(kill, restart, SIGTERM drain, the info CLI) runs real `dynamem serve` processes and real Zenoh sessions.

Nothing here sleeps for a fixed time or asserts on elapsed time: a backbone gate (``Gated``) holds a batch in
the backbone until the test releases it, and the tests wait on what they can observe (the gate entered, the
queue length, the session count, a liveliness sample), each with a deadline.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence

import msgpack
import numpy as np
import pytest
import zenoh
from dynamem.client import PolicyClient
from dynamem.protocol import (
    PROTOCOL_VERSION,
    ActionChunk,
    ActRequest,
    BadRequest,
    BasePolicy,
    EpisodeLost,
    Limits,
    Overloaded,
    RemoteError,
    RequestTimeout,
    ResetRequest,
    ServerGone,
    TooLarge,
    UnknownEpisode,
    packb,
    policy_selector,
    unpackb,
)
from dynamem.protocol.transport import ZenohOptions, open_session
from dynamem.server.adapters.builtin import BuiltinPolicy

DEADLINE_S = 30.0


def obs_for(i: int, size: int = 16, prompt: str | None = None) -> dict:
    rng = np.random.default_rng(i)
    return {"observation/state": rng.standard_normal(8).astype(np.float32),
            "observation/image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
            "prompt": prompt or f"episode {i}"}


REFERENCE = BuiltinPolicy()  # same default weights as the served backbone


def until(cond: Callable[[], bool], what: str, timeout_s: float = DEADLINE_S) -> None:
    """Wait for an observable condition (polled), failing with ``what`` past the deadline."""
    deadline = time.monotonic() + timeout_s
    tick = threading.Event()
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"not observed within {timeout_s:g} s: {what}")
        tick.wait(0.01)


class Gated(BasePolicy):
    """The builtin backbone, except that a batch holding an observation with prompt ``"gate"`` blocks in the
    backbone (``entered`` set) until ``gate_open`` is set: a slow request the test controls."""

    def __init__(self) -> None:
        self.inner = BuiltinPolicy()
        self.entered = threading.Event()
        self.gate_open = threading.Event()

    @property
    def spec(self):
        return self.inner.spec

    def describe(self) -> dict:
        return self.inner.describe()

    def _gate(self, obs: Sequence[dict]) -> None:
        if any(o.get("prompt") == "gate" for o in obs):
            self.entered.set()
            assert self.gate_open.wait(DEADLINE_S), "the test never released the gate"

    def act(self, obs, ctx=None) -> ActionChunk:
        self._gate([obs])
        return self.inner.act(obs, ctx)

    def act_batch(self, obs, ctxs):
        self._gate(obs)
        return self.inner.act_batch(obs, ctxs)


def run_threads(fn: Callable[[int], None], n: int) -> list[BaseException]:
    errors: list[BaseException] = []

    def wrap(i: int) -> None:
        try:
            fn(i)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)

    threads = [threading.Thread(target=wrap, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(DEADLINE_S)
    assert not any(t.is_alive() for t in threads), "a client thread is still running"
    return errors


def client(transport, **kw) -> PolicyClient:
    kw.setdefault("timeout_s", DEADLINE_S)
    return PolicyClient("builtin", namespace="inproc", transport=transport, discover_timeout_s=5.0, **kw)


# ---------------------------------------------------------------- server logic, in-process


def test_concurrent_episodes_each_get_their_own_answer(inproc_factory):
    _, transport = inproc_factory()
    results = {}

    def run(i):
        with client(transport) as c:
            c.begin(f"ep-{i}", task="t", seed=i)
            for step in range(5):
                o = obs_for(100 * i + step)
                results[(i, step)] = (c.act(o).actions, REFERENCE.act(o).actions)
            c.end()

    assert not run_threads(run, 8)
    assert len(results) == 40
    for got, want in results.values():
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # different observations -> different answers (the check above is not vacuous)
    assert not np.allclose(results[(0, 0)][0], results[(1, 0)][0])


def test_slow_request_does_not_serialize_others(inproc_factory):
    policy = Gated()
    _, transport = inproc_factory(policy, batching={"workers": 2})
    slow_done = threading.Event()

    def slow():
        with client(transport) as c:
            c.act(obs_for(1, prompt="gate"))
            slow_done.set()

    t = threading.Thread(target=slow, daemon=True)
    t.start()
    try:
        assert policy.entered.wait(DEADLINE_S), "the slow request never reached the backbone"
        with client(transport, timeout_s=DEADLINE_S) as c:
            for i in range(5):  # served by the other worker while the slow one is held
                assert c.act(obs_for(i)).actions.shape == (10, 7)
        assert not slow_done.is_set(), "the gate let the slow request through early"
    finally:
        policy.gate_open.set()
    t.join(DEADLINE_S)
    assert slow_done.is_set()


def test_requests_queued_behind_a_busy_worker_form_one_batch(inproc_factory):
    """While every worker is busy, requests of distinct episodes accumulate; the next batch takes them all."""
    policy = Gated()
    server, transport = inproc_factory(policy, batching={"workers": 1, "max_batch": 16, "max_wait_ms": 20})
    sizes: dict[int, int] = {}
    clients = [client(transport) for _ in range(8)]
    try:
        for c in clients:
            c.begin()
        first = threading.Thread(target=lambda: sizes.__setitem__(0, clients[0].act(
            obs_for(0, prompt="gate")).info["batch_size"]), daemon=True)
        first.start()
        assert policy.entered.wait(DEADLINE_S)

        def rest(i):
            sizes[i + 1] = clients[i + 1].act(obs_for(i + 1)).info["batch_size"]

        threads = [threading.Thread(target=rest, args=(i,), daemon=True) for i in range(7)]
        for t in threads:
            t.start()
        until(lambda: server.health().queue_depth == 7, "7 requests queued behind the busy worker")
        policy.gate_open.set()
        for t in [first, *threads]:
            t.join(DEADLINE_S)
        assert sizes == {0: 1, **{i: 7 for i in range(1, 8)}}, sizes
        h = server.health()
        assert (h.batches, h.served, h.mean_batch) == (2, 8, 4.0)
    finally:
        policy.gate_open.set()
        for c in clients:
            c.close()


def test_one_episode_is_never_twice_in_a_batch(inproc_factory):
    """Two queued requests of one episode are answered by two batches, in order."""
    policy = Gated()
    server, transport = inproc_factory(policy, batching={"workers": 1, "max_batch": 16})
    with client(transport) as a, client(transport) as b:
        a.begin("A")
        b.begin("B")
        out: dict[str, ActionChunk] = {}
        ta = threading.Thread(target=lambda: out.__setitem__("gate", a.act(obs_for(0, prompt="gate"))),
                              daemon=True)
        ta.start()
        assert policy.entered.wait(DEADLINE_S)
        # raw requests: B twice (steps 0 and 1), queued behind the gated batch
        replies: dict[int, dict] = {}

        def send(step):
            payload = packb(ActRequest("B", step, obs_for(10 + step)).to_wire())
            replies[step] = unpackb(transport.request(server.keys, "act", payload, DEADLINE_S))

        ts = [threading.Thread(target=send, args=(s,), daemon=True) for s in (0, 1)]
        for t in ts:
            t.start()
        until(lambda: server.health().queue_depth == 2, "both B requests queued")
        policy.gate_open.set()
        for t in [ta, *ts]:
            t.join(DEADLINE_S)
        assert [replies[s]["batch_size"] for s in (0, 1)] == [1, 1]
        assert server.health().batches == 3


def _act(eid="e", obs=None, v=PROTOCOL_VERSION, **kw):
    w = ActRequest(eid, 0, obs if obs is not None else obs_for(0)).to_wire()
    w["v"] = v
    w.update(kw)
    return packb(w)


def test_bad_inputs_get_typed_errors_and_server_keeps_serving(inproc_factory):
    server, transport = inproc_factory(limits=Limits(max_payload_bytes=1024 * 1024))
    keys = server.keys

    def call(endpoint: str, payload: bytes):
        try:
            return "ok", unpackb(transport.request(keys, endpoint, payload, DEADLINE_S))
        except RemoteError as exc:
            return "err", exc

    kind, _ = call("reset", packb(ResetRequest("good", "begin").to_wire()))
    assert kind == "ok"
    obj_arr = msgpack.packb({"v": PROTOCOL_VERSION, "episode_id": "good", "step": 0, "obs": {
        "observation/state": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}}},
        use_bin_type=True)
    cases = {
        "not msgpack": ("act", b"\xc1\xff\x00garbage", "bad_request"),
        "not a map": ("act", packb([1, 2, 3]), "bad_request"),
        "wrong type": ("act", _act("good", step="zero"), "bad_request"),
        "missing key": ("act", _act("good", obs={"prompt": "x"}), "bad_request"),
        "wrong shape": ("act", _act("good", obs={"observation/state": np.zeros((2, 4), np.float32)}),
                        "bad_request"),
        "wrong dtype": ("act", _act("good", obs={"observation/state": np.zeros(8, np.float64)}),
                        "bad_request"),
        "object dtype": ("act", obj_arr, "bad_request"),
        "oversize": ("act", _act("good", obs={**obs_for(0), "big": np.zeros(2 * 1024 * 1024, np.uint8)}),
                     "too_large"),
        "unknown episode": ("act", _act("never"), "unknown_episode"),
        "wrong version": ("act", _act("good", v=0), "version_mismatch"),
        "end never begun": ("reset", packb(ResetRequest("never", "end").to_wire()), "unknown_episode"),
        "bad event": ("reset", packb({"v": PROTOCOL_VERSION, "episode_id": "x", "event": "boom"}),
                      "bad_request"),
        "unknown endpoint": ("nope", b"", "bad_request"),
    }
    for name, (endpoint, payload, code) in cases.items():
        kind, err = call(endpoint, payload)
        assert kind == "err", (name, kind)
        assert err.code == code, (name, err)
        assert "Traceback" not in err.message and err.message, (name, err.message)
    # an ended episode
    call("reset", packb(ResetRequest("good", "end").to_wire()))
    kind, err = call("act", _act("good"))
    assert (kind, err.code) == ("err", "unknown_episode") and "ended" in err.message
    # and the server still serves
    call("reset", packb(ResetRequest("again", "begin").to_wire()))
    kind, rep = call("act", _act("again"))
    assert kind == "ok" and rep["actions"].shape == (10, 7)
    kind, meta = call("meta", b"")
    assert kind == "ok" and meta["v"] == PROTOCOL_VERSION
    assert server.health().errors == len(cases) + 1


def test_sessions_begin_replace_end(inproc_factory):
    server, transport = inproc_factory()
    with client(transport) as c:
        c.begin("ep")
        c.act(obs_for(0))
        c.act(obs_for(1))
        assert len(server.sessions) == 1
        c.begin("ep")  # the same id again: a fresh session replaces the old one
        assert len(server.sessions) == 1
        c.act(obs_for(2))
        assert c.end()["steps"] == 1
        assert len(server.sessions) == 0


def test_idle_sessions_are_evicted(inproc_factory):
    server, transport = inproc_factory(session_ttl_s=0.5)
    with client(transport) as c:
        c.begin("idle-one")
        c.act(obs_for(0))
        until(lambda: len(server.sessions) == 0, "the idle session evicted by the janitor")
        with pytest.raises(UnknownEpisode, match="evicted"):
            c.act(obs_for(1))
        assert c.health().episodes == 0


def test_full_queue_answers_overloaded(inproc_factory):
    policy = Gated()
    server, transport = inproc_factory(policy, batching={"workers": 1, "queue_capacity": 1, "max_batch": 1})
    results: dict[str, str] = {}

    def act(name: str, prompt: str | None = None) -> None:
        with client(transport) as c:
            c.begin()
            c.act(obs_for(len(results), prompt=prompt))
            results[name] = "ok"

    first = threading.Thread(target=act, args=("first", "gate"), daemon=True)
    first.start()
    try:
        assert policy.entered.wait(DEADLINE_S)  # the only worker is busy
        second = threading.Thread(target=act, args=("queued",), daemon=True)
        second.start()
        until(lambda: server.health().queue_depth == 1, "the second request queued")
        with client(transport) as c:
            c.begin()
            with pytest.raises(Overloaded, match="retry"):
                c.act(obs_for(9))
    finally:
        policy.gate_open.set()
    first.join(DEADLINE_S)
    second.join(DEADLINE_S)
    assert results == {"first": "ok", "queued": "ok"}
    with client(transport) as c:  # and it still serves
        assert c.act(obs_for(9)).actions.shape == (10, 7)


def test_inprocess_timeout_and_shutdown_map_like_zenoh(inproc_factory):
    """A held request past its timeout is RequestTimeout (server live); after shutdown, ServerGone, then
    EpisodeLost for the episode, and the server is no longer discovered."""
    policy = Gated()
    server, transport = inproc_factory(policy)
    with client(transport, timeout_s=0.3) as c:
        c.begin()
        try:
            with pytest.raises(RequestTimeout, match="still live"):
                c.act(obs_for(0, prompt="gate"))
        finally:
            policy.gate_open.set()  # before close(): ending the episode waits for its in-flight act
    c = client(transport)
    try:
        c.begin()
        c.act(obs_for(1))
        server.shutdown()
        with pytest.raises(ServerGone):
            c.act(obs_for(2))
        with pytest.raises(EpisodeLost):
            c.act(obs_for(3))
        assert transport.discover("inproc", "builtin", 1.0) == []
    finally:
        c.close()


# ---------------------------------------------------------------- real processes, real Zenoh


def test_client_maps_error_replies_over_zenoh(builtin_server, client_factory):
    c = client_factory(builtin_server)
    c.begin()
    with pytest.raises(BadRequest, match="dtype"):
        c.act({"observation/state": np.zeros(8, np.float64)})
    c.act(obs_for(0))  # the episode survives a bad request
    c.end()
    with pytest.raises(UnknownEpisode):
        c.act(obs_for(0))
    big = client_factory(builtin_server, limits=Limits(max_payload_bytes=1000))
    big.begin()
    with pytest.raises(TooLarge):
        big.act(obs_for(0, size=64))


def test_server_killed_client_raises_server_gone(server_factory, client_factory):
    sp = server_factory("builtin")
    c = client_factory(sp, timeout_s=DEADLINE_S)
    c.begin()
    c.act(obs_for(0))
    sp.kill()
    with pytest.raises(ServerGone):  # no reply and its token gone: not a RequestTimeout
        c.act(obs_for(1))
    with pytest.raises(EpisodeLost):
        c.act(obs_for(2))


def test_server_restart_client_recovers(server_factory, client_factory):
    sp = server_factory("builtin")
    c = client_factory(sp, timeout_s=DEADLINE_S, discover_timeout_s=DEADLINE_S)
    c.begin()
    c.act(obs_for(0))
    old_id = c.server_id
    sp.kill()
    with pytest.raises(ServerGone):
        c.act(obs_for(1))
    server_factory("builtin", port=sp.port, namespace=sp.namespace)
    c.begin()  # re-discovers the new server
    assert c.act(obs_for(2)).actions.shape == (10, 7)
    assert c.server_id != old_id


def test_sigterm_withdraws_the_token_and_answers_what_it_received(server_factory, client_factory):
    """SIGTERM while one request is in the backbone and one is queued: the token leaves, both are answered,
    the process exits 0 once both episodes have ended (a drain)."""
    sp = server_factory("builtin", "--arg", "allow_sleep=true", "--workers", "1", "--max-batch", "1")
    observer = open_session(ZenohOptions(mode="client", connect=(sp.endpoint,)))
    watch = observer.liveliness().declare_subscriber(policy_selector(sp.namespace, sp.name),
                                                     zenoh.handlers.FifoChannel(64), history=True)
    seen: list[str] = []

    def drain_watch() -> bool:
        while (s := watch.try_recv()) is not None:
            seen.append(str(s.kind).rsplit(".", 1)[-1])
        return bool(seen)

    out: dict[int, tuple] = {}
    clients = [client_factory(sp, timeout_s=DEADLINE_S) for _ in range(2)]

    def act(i: int) -> None:  # both requests are slow: whichever arrives second waits in the queue
        out[i] = clients[i].act({**obs_for(3), "debug/sleep_ms": np.array(2000.0)}).actions.shape

    try:
        until(drain_watch, "the observer sees the server's token")
        assert seen == ["PUT"]
        for c in clients:
            c.begin()
        threads = [threading.Thread(target=act, args=(i,), daemon=True) for i in range(2)]
        for t in threads:
            t.start()
        monitor = client_factory(sp)
        # workers=1, max_batch=1: one queued request means the other one is in the backbone
        until(lambda: monitor.health().queue_depth == 1, "one request in flight and one queued")
        sp.send_signal(signal.SIGTERM)
        until(lambda: drain_watch() and seen[-1] == "DELETE", "the token withdrawn")
        for t in threads:
            t.join(DEADLINE_S)
        assert out == {0: (10, 7), 1: (10, 7)}
        assert sp.proc.poll() is None, "a draining server waits for its live episodes to end"
        for c in clients:  # SIGTERM drains: the server exits once its live episodes have ended
            c.end()
        assert sp.proc.wait(DEADLINE_S) == 0, sp.output()
    finally:
        watch.undeclare()
        observer.close()


def test_over_zenoh_a_spare_act_thread_answers_overloaded_while_the_slot_is_busy(server_factory,
                                                                               client_factory):
    """The act threads receive and serve; with every backbone slot busy and the queue full, the spare one still
    receives and answers ``overloaded`` at once, and what was accepted is answered."""
    sp = server_factory("builtin", "--arg", "allow_sleep=true", "--workers", "1", "--max-batch", "1",
                        "--queue-capacity", "1")
    clients = [client_factory(sp, timeout_s=DEADLINE_S) for _ in range(3)]
    for c in clients:
        c.begin()
    out: dict[int, tuple] = {}

    def act(i: int) -> None:
        out[i] = clients[i].act({**obs_for(i), "debug/sleep_ms": np.array(1500.0)}).actions.shape

    threads = [threading.Thread(target=act, args=(i,), daemon=True) for i in range(2)]
    for t in threads:
        t.start()
    monitor = client_factory(sp)
    # workers=1, max_batch=1: one queued request means the other one holds the only slot
    until(lambda: monitor.health().queue_depth == 1, "one request in the backbone and one queued")
    with pytest.raises(Overloaded, match="retry"):
        clients[2].act(obs_for(2))
    for t in threads:
        t.join(DEADLINE_S)
    assert out == {0: (10, 7), 1: (10, 7)}
    assert clients[2].act(obs_for(2)).actions.shape == (10, 7)    # served once a slot is free


def test_info_lists_servers(builtin_server):
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "info", "--namespace", builtin_server.namespace,
                        "--connect", builtin_server.endpoint, "--json"],
                       capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode == 0, r.stderr
    assert '"backbone": "builtin"' in r.stdout


def test_info_with_nothing_listening_says_so_in_one_line():
    from dynamem.client.launch import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "info", "--connect", ep],
                       capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and ep in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert ".rs:" not in r.stderr


def test_unknown_backbone_is_a_clear_error():
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "serve", "bulitin", "--listen",
                        "tcp/127.0.0.1:1"], capture_output=True, text=True, check=False, timeout=60)
    assert r.returncode != 0 and "Did you mean 'builtin'" in r.stderr
