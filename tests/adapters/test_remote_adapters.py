"""The remote adapters end to end: each upstream (openpi's real server, or a contract fake of the others) in its
own process on 127.0.0.1, a real ``dynamem serve <adapter>`` process in front of it, real Zenoh clients.

For every adapter: normal chunks (each episode gets the answer to its own observation, with the upstream's
timing), the upstream's error answer (our ``internal`` error, no traceback on our wire, the episode goes on), a
slow upstream (an episode on the other upstream is served while one request is held), an upstream timeout
(typed, the next act reconnects), and an upstream that dies mid-request (a typed error, the server keeps
serving).
"""

from __future__ import annotations

import importlib.util
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from dynamem.protocol import EpisodeContext, InternalError
from serverprocs import make_client, start_server
from upstream_fakes import reference_chunk, start_fake


def _have(*mods: str) -> bool:
    return all(importlib.util.find_spec(m) is not None for m in mods)


def obs_for(i: int, prompt: str = "go") -> dict:
    rng = np.random.default_rng(i)
    return {"observation/state": rng.standard_normal(8).astype(np.float32),
            "observation/image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/joint_pos": rng.standard_normal(7).astype(np.float32),
            "observation/prev_action": rng.standard_normal(7).astype(np.float32),
            "prompt": prompt}


@dataclass
class Kind:
    backbone: str
    fake: str
    needs: tuple[str, ...]
    expected: Callable[[dict], np.ndarray]
    timing_key: str | None  # the key of the upstream's own timing/extra in info["upstream"]
    args: tuple[str, ...] = ()
    horizon: int = 10


def _exp_openpi(obs):
    return reference_chunk(obs["observation/image"], obs["observation/state"], "", 10, 7)


def _exp_cosmos(obs):
    from dynamem.server.adapters.obsmap import interpolate_chunk

    chunk = reference_chunk(obs["observation/image"], obs["observation/state"], "", 10, 7)
    return interpolate_chunk(chunk, 10.0, 20.0, 20, (6,))


def _exp_dreamzero(obs):
    from dynamem.server.adapters.obsmap import resize_image

    state = np.concatenate([obs["observation/joint_pos"][:7], obs["observation/state"][6:7]])
    return reference_chunk(resize_image(obs["observation/image"], (180, 320)), state, "", 10, 8)


def _exp_gr00t(obs):
    return reference_chunk(obs["observation/image"], obs["observation/state"], "", 16, 7)


KINDS = {
    "openpi": Kind("openpi-remote", "openpi", ("websockets", "openpi_server"), _exp_openpi, "server_timing"),
    "cosmos": Kind("cosmos-http", "cosmos", ("httpx", "fastapi", "uvicorn", "json_numpy"), _exp_cosmos,
                   "value_prediction"),
    "dreamzero": Kind("dreamzero-ws", "dreamzero", ("websockets", "openpi_client"), _exp_dreamzero, "session_id"),
    "gr00t": Kind("gr00t-zmq", "gr00t", ("zmq", "openpi_client"), _exp_gr00t, None, horizon=16),
}


def _skip_unless(kind: Kind):
    if not _have(*kind.needs):
        pytest.skip(f"{kind.backbone} needs {', '.join(kind.needs)} (pip install 'dynamem[dev]')")


@pytest.fixture(scope="module", params=sorted(KINDS))
def stack(request, tmp_path_factory):
    """Two upstreams A and B and one server spreading episodes over them."""
    kind = KINDS[request.param]
    _skip_unless(kind)
    fakes = [start_fake(kind.fake, horizon=kind.horizon), start_fake(kind.fake, horizon=kind.horizon)]
    sp = None
    try:
        sp = start_server(kind.backbone, "--arg", f"url={fakes[0].url},{fakes[1].url}", "--arg", "timeout_s=30",
                          "--workers", "4", "--max-batch", "1", "--ttl", "600", *kind.args)
        yield kind, fakes, sp, tmp_path_factory.mktemp(kind.fake)
    finally:
        if sp is not None:
            sp.stop()
        for f in fakes:
            f.kill()


def test_normal_chunks_each_episode_its_own(stack):
    kind, _, sp, _ = stack
    with make_client(sp, timeout_s=15) as a, make_client(sp, timeout_s=15) as b:
        meta = a.meta
        assert meta.backbone == kind.backbone
        assert meta.memory.get("reaches_backbone") is False
        a.begin(task="t")
        b.begin(task="t")
        for step in range(3):
            for j, c in enumerate((a, b)):
                obs = obs_for(10 * j + step)
                chunk = c.act(obs)
                assert chunk.actions.shape == (meta.spec.chunk_len, meta.spec.action_dim)
                np.testing.assert_allclose(chunk.actions, kind.expected(obs)[: meta.spec.chunk_len], atol=1e-5)
                if kind.timing_key:
                    assert kind.timing_key in chunk.info["upstream"]


def test_upstream_error_is_internal_without_traceback(stack):
    kind, _, sp, _ = stack
    with make_client(sp, timeout_s=15) as c:
        c.begin()
        c.act(obs_for(1))
        with pytest.raises(InternalError) as ei:
            c.act(obs_for(2, prompt="boom"))
        assert ei.value.details["reason"] in ("upstream_error", "bad_reply")
        text = ei.value.message + repr(ei.value.details)
        assert "Traceback" not in text and "on purpose" not in text
        obs = obs_for(3)
        np.testing.assert_allclose(c.act(obs).actions, kind.expected(obs)[: c.spec.chunk_len], atol=1e-5)


def test_slow_upstream_does_not_hold_up_other_episodes(stack):
    kind, _, sp, tmp = stack
    gate = tmp / f"gate-{uuid.uuid4().hex}"
    with make_client(sp, timeout_s=60) as slow, make_client(sp, timeout_s=15) as other:
        slow.begin()
        slow.act(obs_for(1))   # connects to the least-loaded upstream
        other.begin()
        other.act(obs_for(2))  # ... and this one to the other upstream
        held: dict = {}
        t = threading.Thread(target=lambda: held.setdefault("chunk", slow.act(obs_for(3, prompt=f"wait:{gate}"))))
        t.start()
        try:
            for i in range(4):
                obs = obs_for(20 + i)
                np.testing.assert_allclose(other.act(obs).actions, kind.expected(obs)[: other.spec.chunk_len],
                                           atol=1e-5)
            assert t.is_alive() and "chunk" not in held  # the held request is still held: only the gate frees it
        finally:
            gate.touch()
            t.join(60)
        assert "chunk" in held
        np.testing.assert_allclose(held["chunk"].actions, kind.expected(obs_for(3))[: slow.spec.chunk_len],
                                   atol=1e-5)


def test_upstream_timeout_is_typed_and_the_episode_reconnects(stack, tmp_path):
    kind, fakes, _, _ = stack
    from dynamem.server.adapters import make_backbone

    gate = tmp_path / "gate"
    policy = make_backbone(kind.backbone, url=fakes[0].url, timeout_s=0.5)
    ctx = EpisodeContext("timeout-episode")
    policy.setup_episode(ctx)
    try:
        with pytest.raises(InternalError) as ei:
            policy.act(obs_for(1, prompt=f"wait:{gate}"), ctx)
        assert ei.value.details["reason"] == "timeout"
        gate.touch()
        policy.timeout_s = 30.0
        obs = obs_for(2)
        np.testing.assert_allclose(policy.act(obs, ctx).actions, kind.expected(obs)[: policy.spec.chunk_len],
                                   atol=1e-5)
    finally:
        policy.release(ctx)


def test_batch_fans_out_and_a_failed_batch_is_not_sent_twice(stack):
    """``act_batch`` (a server with --max-batch > 1): each request its own upstream call; when one fails the
    server re-runs each request alone and the adapter answers from what the upstream already said."""
    kind, fakes, _, _ = stack
    from dynamem.server.adapters import make_backbone

    policy = make_backbone(kind.backbone, url=f"{fakes[0].url},{fakes[1].url}", timeout_s=30)
    ctxs = [EpisodeContext(f"batch-{i}-{uuid.uuid4().hex[:6]}", step=0) for i in range(3)]
    for c in ctxs:
        policy.setup_episode(c)
    try:
        obs = [obs_for(40 + i) for i in range(3)]
        for chunk, o in zip(policy.act_batch(obs, ctxs), obs):
            np.testing.assert_allclose(chunk.actions, kind.expected(o)[: policy.spec.chunk_len], atol=1e-5)
        for c in ctxs:
            c.step = 1
        obs[1] = obs_for(50, prompt="boom")
        with pytest.raises(InternalError):
            policy.act_batch(obs, ctxs)
        calls = [c.state[kind.backbone]["calls"] for c in ctxs]
        assert calls == [2, 1, 2]
        again = policy.act(obs[0], ctxs[0])  # the server's per-request re-run
        np.testing.assert_allclose(again.actions, kind.expected(obs[0])[: policy.spec.chunk_len], atol=1e-5)
        with pytest.raises(InternalError):
            policy.act(obs[1], ctxs[1])
        assert [c.state[kind.backbone]["calls"] for c in ctxs] == calls  # nothing sent twice
        ctxs[0].step = 2
        policy.act(obs[0], ctxs[0])
        assert ctxs[0].state[kind.backbone]["calls"] == 3
    finally:
        for c in ctxs:
            policy.release(c)


def test_dynamem_runs_in_front_of_a_remote_adapter(stack):
    """The bank, anchors and per-step records run on our server; the backbone's actions are its own (its wire
    takes no memory)."""
    kind, fakes, _, _ = stack
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.server.adapters import make_backbone

    policy = DynaMem(make_backbone(kind.backbone, url=fakes[0].url, timeout_s=30), MemoryConfig())
    ctx = EpisodeContext(f"mem-{uuid.uuid4().hex[:6]}")
    policy.setup_episode(ctx)
    try:
        for step in range(3):
            ctx.step = step
            obs = obs_for(60 + step)
            chunk = policy.act(obs, ctx)
            np.testing.assert_allclose(chunk.actions, kind.expected(obs)[: policy.spec.chunk_len], atol=1e-5)
            assert chunk.info["memory"]["step"] == step
    finally:
        policy.release(ctx)


def test_an_oversized_upstream_reply_is_refused(stack):
    kind, fakes, _, _ = stack
    from dynamem.server.adapters import make_backbone

    kw = {} if kind.fake == "cosmos" else {"probe": "false"}
    policy = make_backbone(kind.backbone, url=fakes[0].url, max_reply_mb=16 / (1024 * 1024), **kw)
    ctx = EpisodeContext(f"big-{uuid.uuid4().hex[:6]}")
    policy.setup_episode(ctx)
    try:
        with pytest.raises(InternalError) as ei:
            policy.act(obs_for(1), ctx)
        assert ei.value.details["reason"] in ("bad_reply", "closed", "unreachable")
    finally:
        policy.release(ctx)


def test_dreamzero_session_is_reset_at_episode_end():
    _skip_unless(KINDS["dreamzero"])
    import time

    from dynamem.server.adapters import make_backbone
    from dynamem.server.adapters.upstream import msgpack_numpy_unpackb
    from websockets.sync.client import connect

    def live_sessions(url: str) -> list:
        with connect(url, open_timeout=5) as ws:
            return msgpack_numpy_unpackb(ws.recv(timeout=5), 1 << 20)["live_sessions"]

    fake = start_fake("dreamzero")
    try:
        policy = make_backbone("dreamzero-ws", url=fake.url, timeout_s=30)
        ctx = EpisodeContext(f"dz-{uuid.uuid4().hex[:6]}")
        policy.setup_episode(ctx)
        policy.act(obs_for(1), ctx)
        assert ctx.episode_id in live_sessions(fake.url)  # the session id is our episode id
        policy.release(ctx)
        deadline = time.monotonic() + 30
        while ctx.episode_id in live_sessions(fake.url) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ctx.episode_id not in live_sessions(fake.url)
    finally:
        fake.kill()


def test_upstream_dies_mid_episode_typed_error_server_keeps_serving(stack):
    kind, _, sp, _ = stack
    with make_client(sp, timeout_s=15) as doomed, make_client(sp, timeout_s=15) as other:
        doomed.begin()
        doomed.act(obs_for(1))
        other.begin()
        other.act(obs_for(2))
        with pytest.raises(InternalError) as ei:  # not RequestTimeout: our server answers
            doomed.act(obs_for(3, prompt="die"))
        assert ei.value.details["reason"] in ("closed", "timeout")
        doomed.health()  # the server itself answers
        obs = obs_for(4)
        np.testing.assert_allclose(other.act(obs).actions, kind.expected(obs)[: other.spec.chunk_len], atol=1e-5)
        with make_client(sp, timeout_s=15) as fresh:  # the dead upstream is skipped for the live one
            fresh.begin()
            obs = obs_for(5)
            np.testing.assert_allclose(fresh.act(obs).actions, kind.expected(obs)[: fresh.spec.chunk_len],
                                       atol=1e-5)


def test_a_remote_backbone_is_not_batched_so_a_slow_reply_holds_only_its_episode(tmp_path):
    """A server started with batching on (``--max-batch 16`` and a 300 ms window) in front of ONE slow upstream:
    the remote adapter declares ``describe()["batching"] = {"max_batch": 1}`` and the server honours it, so an
    episode whose request arrives while another episode's request is held by the upstream is answered at once,
    not collected into the held request's batch (which the server would answer only when the upstream lets go).
    Also through DynaMem in front (its describe carries the backbone's)."""
    kind = KINDS["cosmos"]
    _skip_unless(kind)
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.server.adapters import make_backbone
    from dynamem.server.daemon import PolicyServer, ServerConfig

    fake = start_fake(kind.fake)
    sp = None
    try:
        inner = make_backbone(kind.backbone, url=fake.url)
        assert PolicyServer(DynaMem(inner, MemoryConfig()), ServerConfig()).meta.batching["max_batch"] == 1
        inner.close()
        sp = start_server(kind.backbone, "--arg", f"url={fake.url}", "--arg", "timeout_s=30", "--max-batch", "16",
                          "--max-wait-ms", "300", "--workers", "4", "--ttl", "600")
        gate = tmp_path / "gate"
        with make_client(sp, timeout_s=60) as slow, make_client(sp, timeout_s=10) as other:
            assert slow.meta.batching["max_batch"] == 1     # capped from the configured 16
            slow.begin()
            other.begin()
            held: dict = {}
            t = threading.Thread(target=lambda: held.setdefault("chunk", slow.act(obs_for(3, prompt=f"wait:{gate}"))))
            t.start()
            try:
                time.sleep(0.05)  # the held request first; the next one lands inside its 300 ms batch window
                for i in range(3):
                    obs = obs_for(20 + i)
                    np.testing.assert_allclose(other.act(obs).actions, kind.expected(obs)[: other.spec.chunk_len],
                                               atol=1e-5)
                assert t.is_alive() and "chunk" not in held  # only the gate frees the held request
            finally:
                gate.touch()
                t.join(60)
            assert "chunk" in held
            assert other.health().mean_batch == 1.0
    finally:
        if sp is not None:
            sp.stop()
        fake.kill()


def test_cosmos_encoded_body_form():
    """``--arg encoded=true``: Cosmos Policy's double-encoded form (``{"encoded": <json_numpy text>}``, the
    reply a JSON string of json_numpy text) against the contract fake, which counts the forms it received:
    the same chunks as the plain form, its ``"error"`` answer still our typed ``upstream_error``."""
    kind = KINDS["cosmos"]
    _skip_unless(kind)
    import httpx
    from dynamem.server.adapters import make_backbone

    fake = start_fake(kind.fake)
    policy = make_backbone(kind.backbone, url=fake.url, encoded="true", timeout_s=30)
    ctx = EpisodeContext(f"enc-{uuid.uuid4().hex[:6]}")
    policy.setup_episode(ctx)
    try:
        assert policy.describe()["body_form"] == "encoded"
        for i in range(2):
            obs = obs_for(70 + i)
            chunk = policy.act(obs, ctx)
            np.testing.assert_allclose(chunk.actions, kind.expected(obs)[: policy.spec.chunk_len], atol=1e-5)
            assert chunk.info["upstream"]["value_prediction"] == 0.5
        with pytest.raises(InternalError) as ei:
            policy.act(obs_for(72, prompt="boom"), ctx)
        assert ei.value.details["reason"] == "upstream_error"
        counts = httpx.get(f"{fake.url}/healthz", timeout=10).json()
        assert (counts["encoded"], counts["plain"]) == (3, 0)
    finally:
        policy.release(ctx)
        policy.close()
        fake.kill()
