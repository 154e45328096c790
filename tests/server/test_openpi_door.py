"""The openpi front door against real ``dynamem serve --openpi-port`` processes, driven by the published,
unmodified ``openpi-client`` (``WebsocketClientPolicy``, ``ActionChunkBroker``) the way openpi's LIBERO example
drives them: observation dicts with ``observation/image``, ``observation/state`` and ``prompt``, ``infer`` per
chunk, ``reset`` between episodes.

- the metadata frame on connect is our meta; replies are ``{"actions": (H, D), "server_timing", ...}``;
- one connection is one episode stream; ``{"__dynamem__": "reset"}`` ends it; a reconnect begins a new one;
- a Zenoh ``PolicyClient`` and an openpi client share one server (health counts both episodes);
- DynaMem in front sees the openpi episode's steps;
- DreamZero-style ``session_id``: a new one begins a new episode (``session-<id>``), one held by another open
  connection is refused, ``endpoint: reset`` ends it; ``zero_memory`` per observation and per connection;
- a bad observation is one text frame without a traceback, and the connection keeps serving;
- ``GET /healthz`` is 200 OK; a wildcard ``--openpi-host`` is refused without ``--allow-remote``.
"""

from __future__ import annotations

import http.client
import subprocess
import sys
import time

import numpy as np
import pytest
from dynamem.client import PolicyClient
from dynamem.client.launch import ServerProcess, free_port
from dynamem.protocol.transport import ZenohOptions
from openpi_client import action_chunk_broker, websocket_client_policy

CHUNK = 10
# the published client calls websockets' connect() without a context manager (its own choice, not ours)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


def _obs(rng: np.random.Generator, size: int = 32, prompt: str = "put the bowl on the plate") -> dict:
    """An observation shaped like openpi's LIBERO example's (our builtin backbone's keys)."""
    return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32),
            "prompt": prompt}


def _serve(*extra: str) -> tuple[ServerProcess, int]:
    port = free_port()
    sp = ServerProcess("builtin", "--arg", f"chunk_len={CHUNK}", "--openpi-port", str(port), *extra)
    sp.start(timeout_s=90)
    return sp, port


def _zenoh_client(sp: ServerProcess) -> PolicyClient:
    return PolicyClient("builtin", namespace=sp.namespace, discover_timeout_s=10.0,
                        zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)))


def _openpi(port: int) -> websocket_client_policy.WebsocketClientPolicy:
    return websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)


def _close(client: websocket_client_policy.WebsocketClientPolicy) -> None:
    client._ws.close()  # the published client has no close(); its connection object does


def _episodes(sp: ServerProcess) -> int:
    c = _zenoh_client(sp)
    try:
        return c.health().episodes
    finally:
        c.close()


def _wait_episodes(sp: ServerProcess, n: int, timeout_s: float = 10.0) -> int:
    """Poll health until the server holds ``n`` live episodes (a closed connection ends its episode
    asynchronously); the last count seen."""
    deadline = time.monotonic() + timeout_s
    seen = -1
    c = _zenoh_client(sp)
    try:
        for _ in range(1000):
            seen = c.health().episodes
            if seen == n or time.monotonic() > deadline:
                break
            time.sleep(0.02)
    finally:
        c.close()
    return seen


def test_libero_style_episodes_through_the_unmodified_openpi_client():
    sp, port = _serve()
    try:
        client = _openpi(port)
        meta = client.get_server_metadata()
        assert meta["policy"] == "builtin" and meta["spec"]["chunk_len"] == CHUNK
        broker = action_chunk_broker.ActionChunkBroker(client, action_horizon=CHUNK)
        rng = np.random.default_rng(0)
        zc = _zenoh_client(sp)
        replies, episode_ids = [], []
        for _episode in range(2):
            broker.reset()
            first = None
            for t in range(2 * CHUNK + 3):     # LIBERO: one infer per step; the broker calls the server per chunk
                obs = _obs(rng)
                out = broker.infer(obs)
                assert out["actions"].shape == (7,) and out["actions"].dtype == np.float32
                if t % CHUNK == 0:
                    replies.append(out)
                    first = first or out
            episode_ids.append(first["dynamem"]["episode_id"])
            steps = [r["dynamem"]["step"] for r in replies[-3:]]
            assert steps == [0, 1, 2]          # one step per inference request of this episode
            assert zc.health().episodes == 1
            ended = client.infer({"__dynamem__": "reset"})   # the episode boundary, on the same connection
            assert ended["__dynamem__"] == "reset" and ended["ended"]["episode_id"] == episode_ids[-1]
            assert ended["ended"]["steps"] == 3
            assert zc.health().episodes == 0
        assert episode_ids[0] != episode_ids[1]
        timing = replies[-1]["server_timing"]
        assert {"infer_ms", "queue_ms", "total_ms", "prev_total_ms"} <= set(timing)
        assert "prev_total_ms" not in replies[0]["server_timing"]   # nothing was sent before it

        # the actions are the backbone's: a Zenoh client asking with the same observation gets the same chunk
        obs = _obs(rng)
        direct = client.infer(obs)["actions"]
        assert direct.shape == (CHUNK, 7)
        zc.begin("zenoh-side")
        np.testing.assert_array_equal(zc.act(obs).actions, direct)
        assert zc.health().episodes == 2       # both doors' episodes live on one server
        zc.end()
        zc.close()
        _close(client)
        assert _wait_episodes(sp, 0) == 0      # closing the connection ended its episode
    finally:
        assert sp.stop() == 0
    assert "Traceback" not in sp.output()


def test_bad_observation_is_a_text_frame_and_the_connection_keeps_serving():
    sp, port = _serve()
    try:
        client = _openpi(port)
        rng = np.random.default_rng(1)
        good = client.infer(_obs(rng))
        bad = _obs(rng)
        bad["observation/state"] = bad["observation/state"].astype(np.float64)
        with pytest.raises(RuntimeError, match=r"dynamem bad_request: .*observation/state.*float64") as err:
            client.infer(bad)
        assert "Traceback" not in str(err.value)
        missing = _obs(rng)
        del missing["observation/state"]
        with pytest.raises(RuntimeError, match="missing required key"):
            client.infer(missing)
        with pytest.raises(RuntimeError, match="the control messages are"):
            client.infer({"__dynamem__": "rewind"})
        again = client.infer(_obs(rng))        # same connection, same episode, next step
        assert again["dynamem"]["episode_id"] == good["dynamem"]["episode_id"]
        assert (good["dynamem"]["step"], again["dynamem"]["step"]) == (0, 1)

        # a reconnect is a new episode, from step 0
        other = _openpi(port)
        fresh = other.infer(_obs(rng))
        assert fresh["dynamem"]["episode_id"] != good["dynamem"]["episode_id"]
        assert fresh["dynamem"]["step"] == 0
        assert _episodes(sp) == 2
        _close(other)
        _close(client)

        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/healthz")
        resp = conn.getresponse()
        assert (resp.status, resp.read()) == (200, b"OK\n")
        conn.close()
    finally:
        assert sp.stop() == 0
    assert "Traceback" not in sp.output()


def test_dynamem_in_front_sees_the_openpi_episode_steps():
    sp, port = _serve("--memory", "dynamem")
    try:
        client = _openpi(port)
        assert client.get_server_metadata()["memory"]          # the meta says DynaMem is in front
        rng = np.random.default_rng(2)
        prev = np.zeros(7, np.float32)
        mem = []
        for _ in range(4):                                     # DynaMem's spec asks for the previous action too
            out = client.infer({**_obs(rng, size=64), "observation/prev_action": prev})
            mem.append(out["dynamem"]["memory"])
            prev = out["actions"][-1]
        assert [m["step"] for m in mem] == [0, 1, 2, 3]
        assert all(m["bank"] for m in mem)
        ended = client.infer({"__dynamem__": "reset"})["ended"]
        assert ended["steps"] == 4
        again = client.infer({**_obs(rng, size=64), "observation/prev_action": prev})["dynamem"]["memory"]
        assert again["step"] == 0                              # a new episode's memory starts over
        _close(client)
    finally:
        assert sp.stop() == 0


def test_wildcard_openpi_host_needs_allow_remote():
    p = subprocess.run([sys.executable, "-m", "dynamem.cli", "serve", "builtin", "--listen",
                        f"tcp/127.0.0.1:{free_port()}", "--openpi-port", str(free_port()),
                        "--openpi-host", "0.0.0.0"], check=False, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode != 0
    assert "--allow-remote" in p.stderr and "Traceback" not in p.stderr


def test_openpi_port_from_the_config_file_and_the_connection_cap(tmp_path):
    """``[server] openpi_port`` in a TOML file opens the door; past ``--max-sessions`` open connections a new one
    is refused with HTTP 503 (the first keeps serving); a reset before any observation ends nothing; SIGTERM with
    a connection open drains and exits 0, and the client sees the connection close."""
    from websockets.exceptions import ConnectionClosed, InvalidStatus

    port = free_port()
    cfg = tmp_path / "server.toml"
    cfg.write_text(f'[server]\nopenpi_port = {port}\nopenpi_host = "127.0.0.1"\nmax_sessions = 1\n')
    sp = ServerProcess("builtin", "--config", str(cfg))
    sp.start(timeout_s=90)
    try:
        client = _openpi(port)
        assert client.infer({"__dynamem__": "reset"}) == {"__dynamem__": "reset", "ended": {}}
        with pytest.raises(InvalidStatus, match="503"):
            _openpi(port)
        out = client.infer(_obs(np.random.default_rng(3)))
        assert out["actions"].shape == (CHUNK, 7) and out["dynamem"]["step"] == 0
    finally:
        assert sp.stop() == 0
    with pytest.raises(ConnectionClosed):
        client.infer(_obs(np.random.default_rng(4)))
    assert "episode end" in sp.output()         # the open connection's episode was ended by the drain


def test_an_evicted_episode_starts_over_on_the_same_connection():
    """An episode idle past ``--ttl`` is evicted; its connection's next observation gets an ``unknown_episode``
    text frame, and the one after begins a new episode from step 0 (the connection is never stuck)."""
    sp, port = _serve("--ttl", "1")
    try:
        client = _openpi(port)
        rng = np.random.default_rng(5)
        first = client.infer(_obs(rng))["dynamem"]
        assert _wait_episodes(sp, 0, timeout_s=30.0) == 0       # the janitor evicted it
        with pytest.raises(RuntimeError, match="dynamem unknown_episode: .*next observation begins a new"):
            client.infer(_obs(rng))
        fresh = client.infer(_obs(rng))["dynamem"]
        assert fresh["episode_id"] != first["episode_id"] and fresh["step"] == 0
        _close(client)
    finally:
        assert sp.stop() == 0


def test_session_ids_and_zero_memory_through_the_door():
    """DreamZero-style session ids on the openpi door, and DynaMem's zeroing switch per observation
    (``__dynamem_options__``) and per connection (the options control message), with the unmodified client."""
    sp, port = _serve("--memory", "dynamem")
    try:
        client = _openpi(port)
        rng = np.random.default_rng(6)
        prev = np.zeros(7, np.float32)

        def obs(**extra):
            return {**_obs(rng, size=64), "observation/prev_action": prev, **extra}

        a0 = client.infer(obs(session_id="ep-a"))["dynamem"]
        a1 = client.infer(obs(session_id="ep-a"))["dynamem"]
        a2 = client.infer(obs())["dynamem"]                  # no session id: the current session goes on
        assert [d["episode_id"] for d in (a0, a1, a2)] == ["session-ep-a"] * 3
        assert [d["step"] for d in (a0, a1, a2)] == [0, 1, 2]
        b0 = client.infer(obs(session_id=7))["dynamem"]      # a new session id: a new episode, from step 0
        assert (b0["episode_id"], b0["step"], b0["memory"]["step"]) == ("session-7", 0, 0)
        assert _wait_episodes(sp, 1) == 1                    # ep-a ended when session 7 began

        other = _openpi(port)
        with pytest.raises(RuntimeError, match="dynamem bad_request: session_id '7' is in use by another"):
            other.infer(obs(session_id=7))
        assert other.infer(obs(session_id="ep-c"))["dynamem"]["episode_id"] == "session-ep-c"
        _close(other)

        # zero_memory per observation: that act only
        z = client.infer(obs(__dynamem_options__={"zero_memory": True}))["dynamem"]["memory"]
        n = client.infer(obs())["dynamem"]["memory"]
        assert (z["zeroed"], n["zeroed"]) == (True, False)
        # ... and per connection, an observation's own options overriding it
        assert client.infer({"__dynamem__": "options", "options": {"zero_memory": True}}) == {
            "__dynamem__": "options", "options": {"zero_memory": True}}
        seen = [client.infer(obs())["dynamem"]["memory"]["zeroed"],
                client.infer(obs(__dynamem_options__={"zero_memory": False}))["dynamem"]["memory"]["zeroed"],
                client.infer(obs())["dynamem"]["memory"]["zeroed"]]
        assert seen == [True, False, True]
        client.infer({"__dynamem__": "options", "options": {}})
        assert client.infer(obs())["dynamem"]["memory"]["zeroed"] is False
        with pytest.raises(RuntimeError, match="must be a map with string keys"):
            client.infer(obs(__dynamem_options__=[1]))

        # DreamZero's reset endpoint ends the session's episode; the same session id then begins a fresh one
        ended = client.infer({"endpoint": "reset", "session_id": 7})
        assert ended["ended"]["episode_id"] == "session-7" and ended["ended"]["steps"] == 7
        again = client.infer(obs(endpoint="infer", session_id=7))["dynamem"]
        assert (again["episode_id"], again["step"], again["memory"]["step"]) == ("session-7", 0, 0)
        _close(client)
    finally:
        assert sp.stop() == 0
    assert "Traceback" not in sp.output()
