"""The serving core end to end: a real `dynamem serve` process, real Zenoh client sessions on 127.0.0.1."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from serverprocs import make_client, start_server
from dynamem.client import discover_servers
from dynamem.protocol import (
    PROTOCOL_VERSION, ActRequest, BadRequest, ErrorReply, RequestTimeout, ResetRequest, ServerGone, ServerKeys,
    TooLarge, UnknownEpisode, packb, unpackb,
)
from dynamem.protocol.transport import ZenohOptions, open_session
from dynamem.server.adapters.builtin import BuiltinPolicy


def obs_for(i: int, size: int = 16) -> dict:
    rng = np.random.default_rng(i)
    return {"observation/state": rng.standard_normal(8).astype(np.float32),
            "observation/image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
            "prompt": f"episode {i}"}


REFERENCE = BuiltinPolicy()  # same default weights as the served backbone


def test_concurrent_episodes_each_get_their_own_answer(builtin_server):
    errors, results = [], {}

    def run(i):
        try:
            with make_client(builtin_server) as c:
                c.begin(f"ep-{i}", task="t", seed=i)
                for step in range(5):
                    o = obs_for(100 * i + step)
                    results[(i, step)] = (c.act(o).actions, REFERENCE.act(o).actions)
                c.end()
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(8)]
    [t.start() for t in threads]
    [t.join(60) for t in threads]
    assert not errors, errors
    assert len(results) == 40
    for got, want in results.values():
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # different observations -> different answers (the check above is not vacuous)
    assert not np.allclose(results[(0, 0)][0], results[(1, 0)][0])


def test_slow_request_does_not_serialize_others(builtin_server):
    done = {}

    def slow():
        with make_client(builtin_server) as c:
            c.act({**obs_for(1), "debug/sleep_ms": np.array(2000.0)})
            done["slow"] = time.monotonic()

    t = threading.Thread(target=slow)
    t.start()
    time.sleep(0.4)  # the slow request is being served
    with make_client(builtin_server) as c:
        for i in range(5):
            c.act(obs_for(i))
        done["fast"] = time.monotonic()
    t.join(30)
    assert done["fast"] < done["slow"], "fast requests waited behind the slow one"


def test_dynamic_batching_forms_batches(server_factory):
    sp = server_factory("builtin", "--max-wait-ms", "20", "--workers", "1", "--arg", "width=256",
                        "--arg", "depth=4")
    sizes, errors = [], []
    barrier = threading.Barrier(8)

    def run(i):
        try:
            with make_client(sp) as c:
                c.begin()
                barrier.wait(10)
                for step in range(10):
                    sizes.append(c.act(obs_for(i * 10 + step)).info["batch_size"])
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(8)]
    [t.start() for t in threads]
    [t.join(60) for t in threads]
    assert not errors, errors
    assert max(sizes) > 1, sizes
    with make_client(sp) as c:
        assert c.health().mean_batch > 1.0


class Raw:
    """Raw Zenoh requests, to send what a well-behaved client never would."""

    def __init__(self, sp):
        self.z = open_session(ZenohOptions(mode="client", connect=(sp.endpoint,)))
        servers = []
        for _ in range(50):
            servers = discover_servers(self.z, sp.namespace, sp.name)
            if servers:
                break
            time.sleep(0.1)
        self.keys: ServerKeys = servers[0]

    def call(self, endpoint: str, payload: bytes):
        for r in self.z.get(self.keys.endpoint(endpoint), payload=payload, timeout=5):
            if r.ok is not None:
                return "ok", unpackb(r.ok.payload.to_bytes())
            return "err", ErrorReply.from_wire(unpackb(r.err.payload.to_bytes()))
        return "silence", None

    def close(self):
        self.z.close()


def _act(eid="e", obs=None, v=PROTOCOL_VERSION, **kw):
    w = ActRequest(eid, 0, obs if obs is not None else obs_for(0)).to_wire()
    w["v"] = v
    w.update(kw)
    return packb(w)


def test_bad_inputs_get_typed_errors_and_server_keeps_serving(server_factory):
    sp = server_factory("builtin", "--max-payload-mb", "1")
    raw = Raw(sp)
    try:
        kind, _ = raw.call("reset", packb(ResetRequest("good", "begin").to_wire()))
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
        }
        for name, (endpoint, payload, code) in cases.items():
            kind, err = raw.call(endpoint, payload)
            assert kind == "err", (name, kind)
            assert err.code == code, (name, err)
            assert "Traceback" not in err.message and err.message, (name, err.message)
        # an ended episode
        raw.call("reset", packb(ResetRequest("good", "end").to_wire()))
        kind, err = raw.call("act", _act("good"))
        assert (kind, err.code) == ("err", "unknown_episode") and "ended" in err.message
        # and the server still serves
        raw.call("reset", packb(ResetRequest("again", "begin").to_wire()))
        kind, rep = raw.call("act", _act("again"))
        assert kind == "ok" and rep["actions"].shape == (10, 7)
        kind, meta = raw.call("meta", b"")
        assert kind == "ok" and meta["v"] == PROTOCOL_VERSION
    finally:
        raw.close()


def test_client_maps_errors_to_exceptions(builtin_server):
    with make_client(builtin_server) as c:
        c.begin()
        with pytest.raises(BadRequest, match="dtype"):
            c.act({"observation/state": np.zeros(8, np.float64)})
        c.act(obs_for(0))  # the episode survives a bad request
        c.end()
        with pytest.raises(UnknownEpisode):
            c.act(obs_for(0))
        with pytest.raises(TooLarge):
            big = make_client(builtin_server, limits=__import__("dynamem.protocol", fromlist=["Limits"]).Limits(
                max_payload_bytes=1000))
            try:
                big.begin()
                big.act(obs_for(0, size=64))
            finally:
                big.close()


def test_server_killed_client_raises_within_timeout(server_factory):
    sp = server_factory("builtin")
    c = make_client(sp, timeout_s=3.0)
    try:
        c.begin()
        c.act(obs_for(0))
        sp.kill()
        t0 = time.monotonic()
        with pytest.raises((ServerGone, RequestTimeout)):
            c.act(obs_for(1))
        assert time.monotonic() - t0 < 3.0 + 1.5
    finally:
        c.close()


def test_server_restart_client_recovers(server_factory):
    sp = server_factory("builtin")
    c = make_client(sp, timeout_s=3.0, discover_timeout_s=20.0)
    try:
        c.begin()
        c.act(obs_for(0))
        old_id = c.server_id
        sp.kill()
        with pytest.raises((ServerGone, RequestTimeout)):
            c.act(obs_for(1))
        port = int(sp.endpoint.rsplit(":", 1)[1])
        sp2 = server_factory("builtin", port=port, namespace=sp.namespace)
        c.begin()  # re-discovers the new server
        assert c.act(obs_for(2)).actions.shape == (10, 7)
        assert c.server_id != old_id
        sp2.stop()
    finally:
        c.close()


def test_idle_sessions_are_evicted(server_factory):
    sp = server_factory("builtin", "--ttl", "1")
    with make_client(sp) as c:
        c.begin("idle-one")
        c.act(obs_for(0))
        time.sleep(2.5)
        with pytest.raises(UnknownEpisode, match="evicted"):
            c.act(obs_for(1))
        assert c.health().episodes == 0


def test_graceful_shutdown_answers_in_flight(server_factory):
    sp = server_factory("builtin", "--arg", "allow_sleep=true")
    out = {}

    def slow():
        with make_client(sp, timeout_s=10.0) as c:
            c.begin()
            out["actions"] = c.act({**obs_for(3), "debug/sleep_ms": np.array(1500.0)}).actions

    t = threading.Thread(target=slow)
    t.start()
    time.sleep(0.6)
    sp.proc.send_signal(signal.SIGTERM)
    t.join(20)
    assert sp.proc.wait(20) == 0
    assert out["actions"].shape == (10, 7)
    z = open_session(ZenohOptions(mode="peer", listen=()))
    try:
        assert discover_servers(z, sp.namespace, sp.name, timeout_s=0.5) == []
    finally:
        z.close()


def test_info_lists_servers(builtin_server):
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "info", "--namespace", builtin_server.namespace,
                        "--connect", builtin_server.endpoint, "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert '"backbone": "builtin"' in r.stdout


def test_unknown_backbone_is_a_clear_error():
    r = subprocess.run([sys.executable, "-m", "dynamem.cli", "serve", "bulitin", "--listen", "tcp/127.0.0.1:1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Did you mean 'builtin'" in r.stderr


def test_full_queue_answers_overloaded(server_factory):
    from dynamem.protocol import Overloaded

    sp = server_factory("builtin", "--arg", "allow_sleep=true", "--workers", "1", "--queue-capacity", "1")
    codes, lock = [], threading.Lock()

    def run(i):
        with make_client(sp, timeout_s=10.0) as c:
            c.begin()
            try:
                c.act({**obs_for(i), "debug/sleep_ms": np.array(800.0)})
                out = "ok"
            except Overloaded as exc:
                out = "overloaded"
                assert "retry" in str(exc)
            with lock:
                codes.append(out)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
        time.sleep(0.15)
    [t.join(30) for t in threads]
    assert "overloaded" in codes and "ok" in codes, codes
    with make_client(sp) as c:  # and it still serves
        assert c.act(obs_for(9)).actions.shape == (10, 7)
