"""Fuzzing a live `dynamem serve builtin --memory dynamem` process through its Zenoh queryables.

A seeded generator (no hypothesis: a fixed list of inputs, the same on every run) makes well over 10,000
requests for every queryable (act, reset, meta, health): random bytes, valid messages with one field broken,
wrong dtypes and shapes, huge declared sizes (msgpack headers and array shapes), deep nesting, malformed
``observed`` step lists, unknown episode ids and broken reset events, mixed with valid episodes. They are sent
as raw bytes with a Zenoh session's ``get`` on the server's keys, a few at a time. Each request must get
exactly one reply: a valid reply message for its endpoint, or a typed error reply ``{v, code, message}`` with a
code of protocol/errors.py and no traceback text. At the end the server is alive and answers meta, its own
error count equals the error replies seen, and its RSS grew by a bounded amount.
"""

from __future__ import annotations

import collections
import random
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
from dynamem.client.launch import ServerProcess
from dynamem.protocol import (
    ERROR_CODES,
    PROTOCOL_VERSION,
    ActReply,
    BadRequest,
    Health,
    Meta,
    ResetReply,
    decode_message,
    packb,
    unpackb,
)
from dynamem.protocol.codec import Limits
from dynamem.protocol.transport import ZenohOptions, open_session

SEED = 20261215
N_INPUTS = 10_400  # generated inputs in all (each endpoint gets its share, see _plan)
WINDOW = 8  # requests in flight at once
REPLY_TIMEOUT_S = 5.0  # per request: a reply that does not come within this is a hang
MAX_FAILURES = 20  # stop sending after this many failed checks (a hanging server would take long)
RUN_DEADLINE_S = 240.0  # the whole fuzz run; bounds the loop in time as N_INPUTS bounds it in count
RSS_BOUND_MB = 200.0  # generous: a leak per request (10k requests) would exceed it
TRACEBACK_MARKS = ("Traceback", 'File "', ".py\", line", "\n  ")

REPLY_TYPES: dict[str, Any] = {"act": ActReply, "reset": ResetReply, "meta": Meta, "health": Health}


# ------------------------------------------------------------------ the generator
class Gen:
    """Makes fuzz inputs from one seeded ``random.Random``; ``obs()`` fits the live server's spec."""

    def __init__(self, rng: random.Random, meta: Meta):
        self.r = rng
        self.spec = meta.spec
        self.step_keys = list((meta.memory or {}).get("step_keys") or [])
        self.live: dict[str, int] = {}  # episode ids begun by valid reset requests -> their next step
        self.n = 0

    # -- valid pieces
    def array_for(self, key: str) -> Any:
        s = self.spec.observation[key]
        if s.dtype == "str":
            return "pick the cube"
        shape = tuple(8 if d is None else d for d in s.shape)
        dt = np.dtype(s.dtype)
        if dt.kind in "ui":
            return self.r_array(shape, dt)
        return np.asarray(np.random.default_rng(self.r.getrandbits(32)).standard_normal(shape), dtype=dt)

    def r_array(self, shape: tuple[int, ...], dt: np.dtype[Any]) -> np.ndarray[Any, Any]:
        rng = np.random.default_rng(self.r.getrandbits(32))
        return rng.integers(0, 255, size=shape).astype(dt)

    def obs(self) -> dict[str, Any]:
        return {k: self.array_for(k) for k in self.spec.observation}

    def eid(self) -> str:
        self.n += 1
        return f"fz-{self.n}-{self.r.getrandbits(24):06x}"

    def begin(self, register: bool = False) -> dict[str, Any]:
        """A valid begin of a new episode; ``register``: it is sent unbroken, so later acts may use it."""
        eid = self.eid()
        if register:
            self.live[eid] = 0
            while len(self.live) > 64:  # the oldest are left to the server's session TTL
                del self.live[next(iter(self.live))]
        return {"v": PROTOCOL_VERSION, "episode_id": eid, "event": "begin", "task": "fuzz",
                "seed": self.r.randrange(2**31), "options": {}}

    def end(self, register: bool = False) -> dict[str, Any]:
        """A valid end of a live episode; ``register``: it is sent unbroken, so the episode is gone."""
        if self.live:
            eid = self.r.choice(list(self.live))
            if register:
                del self.live[eid]
        else:
            eid = self.eid()
        return {"v": PROTOCOL_VERSION, "episode_id": eid, "event": "end", "task": None, "seed": None, "options": {}}

    def act(self, observed: bool = False, advance: bool = False) -> dict[str, Any]:
        """An act request for a live episode at its next step (with ``observed``: after a few executed steps,
        sent along); ``advance``: the generator moves the episode on, as a client would after the reply."""
        eid = self.r.choice(list(self.live)) if self.live else self.eid()
        nxt = self.live.get(eid, 0)
        k = self.r.randint(1, max(self.spec.chunk_len, 1)) if observed and self.step_keys else 0
        step = nxt + k
        if advance and eid in self.live:
            self.live[eid] = step + 1
        m: dict[str, Any] = {"v": PROTOCOL_VERSION, "episode_id": eid, "step": step, "obs": self.obs(),
                             "options": {}}
        if k:
            m["observed"] = [{"step": step - k + i, "obs": {sk: self.array_for(sk) for sk in self.step_keys
                                                           if sk in self.spec.observation}} for i in range(k)]
        return m

    # -- junk values
    def junk(self, depth: int = 0) -> Any:
        r = self.r
        c = r.randrange(16 if depth < 2 else 11)
        if c == 0:
            return None
        if c == 1:
            return r.choice([True, False])
        if c == 2:
            return r.choice([0, -1, 1, 2**31, -(2**31), 2**63 - 1, -(2**63), 2**64 - 1, r.randrange(-999, 999)])
        if c == 3:
            return r.choice([float("nan"), float("inf"), -float("inf"), -0.0, 1e308, r.random()])
        if c == 4:
            return r.choice(["", "x" * r.randrange(1, 600), "é\u0000\ud7ff", "begin", "end", "🤖" * 5])
        if c == 5:
            return r.randbytes(r.randrange(0, 64))
        if c == 6:
            return np.zeros(r.choice([(0,), (3,), (2, 2), ()]), dtype=r.choice(["<f4", "<i8", "|u1", "|b1"]))
        if c == 7:
            return np.float32(r.random())
        if c == 8:
            return msgpack.ExtType(r.randrange(0, 127), r.randbytes(r.randrange(0, 8)))
        if c == 9:
            return self.bad_array()
        if c == 10:
            return {"__ndarray__": True, "data": b"", "dtype": "<f4"}  # shape missing
        if c in (11, 12):
            return [self.junk(depth + 1) for _ in range(r.randrange(0, 4))]
        return {str(self.junk(2)) if r.random() < 0.8 else r.randrange(9): self.junk(depth + 1)
                for _ in range(r.randrange(0, 4))}

    def bad_array(self) -> dict[str, Any]:
        """An ndarray map with a broken header: wrong dtype, shape, data length, huge or odd dimensions."""
        r = self.r
        dtype = r.choice(["<f4", "|u1", "<f8", "|O", "O", "V8", "<c8", "|S0", "<U4", "M8[s]", "<m8", "bogus", "",
                          b"<f4", 7, None, [["a", "<f4"]], {"names": ["a"], "formats": ["<f4"]}, "(2,)f4", ">i2"])
        shape = r.choice([[3], [-1], [2**31, 2**31], [2**62, 4], [2**63], [2**64 - 1], [0, 2**62], [1.5], ["3"],
                          [[3]], [], None, 3, [True], [1] * 40, [-(2**63)], [2**20, 2**20, 2**20]])
        data = r.choice([b"", b"\x00" * 12, r.randbytes(r.randrange(0, 300)), "text", 5, None, [1, 2]])
        m: dict[str, Any] = {"__ndarray__": r.choice([True, 1, None, "yes"]), "data": data, "dtype": dtype,
                             "shape": shape}
        if r.random() < 0.2:
            del m[r.choice(["data", "dtype", "shape"])]
        if r.random() < 0.3:
            m = {k.encode(): v for k, v in m.items()}
        return m

    def bad_generic(self) -> dict[str, Any]:
        r = self.r
        return {"__npgeneric__": True, "data": self.junk(2),
                "dtype": r.choice(["<f4", "|O", "<c16", "bogus", "<i1", "|b1", b"<f8", None, 3, "V4", "<M8[D]"])}

    def wrong_obs_value(self, key: str) -> Any:
        """A value for an observation key with the wrong dtype or shape (or not an array at all)."""
        r = self.r
        s = self.spec.observation[key]
        if s.dtype == "str":
            return r.choice([5, b"bytes", None, np.zeros(3, np.float32), ["a"]])
        good = tuple(8 if d is None else d for d in s.shape)
        choice = r.randrange(6)
        if choice == 0:  # wrong dtype
            dt = r.choice([d for d in ("<f8", "<f2", "|u1", "<i4", "<i8", "|b1", "<u2", "<f4") if np.dtype(d) != s.dtype])
            return np.zeros(good, dtype=dt)
        if choice == 1:  # wrong rank
            return np.zeros((*good, 1), dtype=s.dtype) if r.random() < 0.5 else np.zeros(good[:-1], dtype=s.dtype)
        if choice == 2:  # a wrong size in one dimension
            if not good:
                return np.zeros((2,), dtype=s.dtype)
            bad = list(good)
            i = r.randrange(len(bad))
            bad[i] = bad[i] + r.choice([1, -1 if bad[i] > 0 else 2])
            return np.zeros(tuple(bad), dtype=s.dtype)
        if choice == 3:
            return self.junk()
        if choice == 4:
            return self.bad_array()
        return np.zeros((0,) * max(len(good), 1), dtype=s.dtype)

    # -- one broken field
    def broken(self, m: dict[str, Any]) -> dict[str, Any]:
        r = self.r
        m = dict(m)
        key = r.choice([*m, "v", "unknown_key"])
        if r.random() < 0.3 and key in m:
            del m[key]
        elif key == "obs" and isinstance(m.get("obs"), dict) and r.random() < 0.7:
            obs = dict(m["obs"])
            k = r.choice(list(obs) or ["x"])
            if r.random() < 0.2:
                obs.pop(k, None)
            elif k in self.spec.observation:
                obs[k] = self.wrong_obs_value(k)
            obs.update({r.randrange(5): 1} if r.random() < 0.1 else {})
            m["obs"] = obs
        elif key == "v":
            m["v"] = r.choice([0, 2, PROTOCOL_VERSION + 1, "1", 1.0, None, True, [1], -1])
        elif key == "episode_id":
            m["episode_id"] = r.choice(["", "x" * 257, "x" * 256, 5, None, b"fz", ["a"], "never-begun-" + self.eid()])
        elif key == "step":
            m["step"] = r.choice([-1, -(2**63), 2**63 - 1, 2**64 - 1, 1.5, "3", None, True, np.int64(3),
                                  np.uint8(2), np.float32(1)])
        elif key == "event":
            m["event"] = r.choice(["", "Begin", "restart", "end ", None, 1, b"begin", ["begin"]])
        elif key == "seed":
            m["seed"] = r.choice([-1, 2**64 - 1, -(2**63), 1.5, "7", b"7", [7], True, np.int32(3)])
        else:
            m[key] = self.junk()
        return m

    def observed_junk(self, m: dict[str, Any]) -> dict[str, Any]:
        """An act request whose ``observed`` list is malformed in one of many ways."""
        r = self.r
        step = m["step"] if isinstance(m["step"], int) else 10
        entry = (lambda s: {"step": s, "obs": {k: self.array_for(k) for k in self.step_keys
                                               if k in self.spec.observation}})
        c = r.randrange(12)
        if c == 0:
            m["observed"] = self.junk()
        elif c == 1:
            m["observed"] = [self.junk() for _ in range(r.randrange(1, 4))]
        elif c == 2:  # steps not consecutive / not ending at step - 1
            m["observed"] = [entry(step + r.choice([-5, 0, 1, 3])), entry(step + r.choice([-2, 0, 7]))]
        elif c == 3:  # more steps than a chunk
            k = max(self.spec.chunk_len, 1) + r.randrange(1, 20)
            m["observed"] = [entry(step - k + i) for i in range(k)]
        elif c == 4:  # over MAX_OBSERVED_STEPS
            m["observed"] = [{"step": 0, "obs": {}}] * 300
        elif c == 5:  # step of the wrong type
            m["observed"] = [{"step": r.choice([None, "1", 1.0, True, [1], -(2**63)]), "obs": {}}]
        elif c == 6:  # obs not a map
            m["observed"] = [{"step": step - 1, "obs": self.junk()}]
        elif c == 7:  # obs with a wrong value for a step key
            keys = [k for k in self.step_keys if k in self.spec.observation] or list(self.spec.observation)
            m["observed"] = [{"step": step - 1, "obs": {k: self.wrong_obs_value(k) for k in keys}}]
        elif c == 8:  # missing keys in an entry
            m["observed"] = [r.choice([{"step": step - 1}, {"obs": {}}, {}])]
        elif c == 9:  # obs keys not strings
            m["observed"] = [{"step": step - 1, "obs": {r.randrange(9): 1}}]
        elif c == 10:  # extra keys, bad nested arrays
            m["observed"] = [{"step": step - 1, "obs": {"extra": self.bad_array()}, "junk": self.junk()}]
        else:
            m["observed"] = {"step": step - 1, "obs": {}}
        return m

    # -- raw msgpack byte shapes that a packer would never produce
    def huge_declared(self) -> bytes:
        """Msgpack headers that declare far more than the payload holds (or than the limits allow)."""
        r = self.r
        head = r.choice([
            b"\xc6" + struct.pack(">I", 2**32 - 1),   # bin32
            b"\xdb" + struct.pack(">I", 2**31),       # str32
            b"\xdd" + struct.pack(">I", 2**32 - 1),   # array32
            b"\xdf" + struct.pack(">I", 2**32 - 1),   # map32
            b"\xdc" + struct.pack(">H", 65535),       # array16 at the length limit, short data
            b"\xc9" + struct.pack(">I", 2**31) + b"\x01",  # ext32
            b"\xdd" + struct.pack(">I", 70000) + b"\xc0" * 70000,  # over max_container_len, complete
        ])
        if r.random() < 0.5:  # inside an otherwise valid act request prefix
            return b"\x85\xa1v\x01\xaaepisode_id\xa2fz\xa4step\x00\xa3obs" + head + r.randbytes(r.randrange(0, 16))
        return head + r.randbytes(r.randrange(0, 16))

    def huge_array(self) -> dict[str, Any]:
        """A well-formed array whose element count is over the limit, declared with little or no data."""
        r = self.r
        shape = r.choice([[2**12, 2**12, 2], [2**25], [2**40], [2**16, 2**16]])
        return {"__ndarray__": True, "data": b"\x00" * r.choice([0, 8, 4096]), "dtype": "|u1", "shape": shape}

    def deep(self) -> bytes:
        r = self.r
        n = r.choice([17, 18, 40, 200, 1100, 5000, 100_000])
        c = r.randrange(4)
        if c == 0:
            return b"\x91" * n + b"\xc0"
        if c == 1:
            return b"\x81\xa1k" * n + b"\xc0"
        if c == 2:  # nested inside an act request's obs, the rest of the request valid
            inner = b"\x91" * n + b"\xc0"
            return (b"\x85\xa1v\x01\xaaepisode_id\xa2fz\xa4step\x00\xa7options\x80\xa3obs\x81\xa5extra" + inner)
        return b"\x91" * n  # truncated: no innermost value


# ------------------------------------------------------------------ the plan
def _plan(gen: Gen, n: int) -> Iterator[tuple[str, str, bytes | None]]:
    """``n`` inputs ``(category, endpoint, payload)``; every category hits every endpoint some of the time."""
    r = gen.r
    endpoints = ("act", "reset", "meta", "health")
    for _ in range(n):
        c = r.random()
        ep = r.choice(endpoints) if r.random() < 0.25 else None
        if c < 0.10:
            yield "random_bytes", ep or r.choice(endpoints), r.randbytes(r.choice([0, 1, 2, 5, 30, 200, 3000]))
        elif c < 0.14:
            yield "random_msgpack", ep or r.choice(endpoints), packb(gen.junk())
        elif c < 0.18:
            yield "empty", r.choice(endpoints), r.choice([None, b""])
        elif c < 0.24:
            yield "valid_reset", "reset", packb(gen.begin(True) if r.random() < 0.6 or not gen.live
                                                 else gen.end(True))
        elif c < 0.30:
            yield "valid_act", "act", packb(gen.act(observed=r.random() < 0.5, advance=True))
        elif c < 0.45:
            base = gen.act() if r.random() < 0.55 else (gen.begin() if r.random() < 0.5 else gen.end())
            yield "one_field_broken", ep or ("act" if "step" in base else "reset"), packb(gen.broken(base))
        elif c < 0.55:
            m = gen.act()
            k = r.choice(list(m["obs"]))
            m["obs"][k] = gen.wrong_obs_value(k)
            yield "wrong_dtype_shape", ep or "act", packb(m)
        elif c < 0.59:
            m = gen.act()
            m["obs"]["extra" if r.random() < 0.5 else r.choice(list(m["obs"]))] = (
                gen.bad_generic() if r.random() < 0.3 else gen.bad_array())
            yield "bad_array_header", ep or "act", packb(m)
        elif c < 0.64:
            yield "huge_declared", ep or r.choice(endpoints), gen.huge_declared()
        elif c < 0.67:
            m = gen.act()
            m["obs"][r.choice(list(m["obs"]))] = gen.huge_array()
            yield "huge_array", ep or "act", packb(m)
        elif c < 0.72:
            yield "deep_nesting", ep or r.choice(endpoints), gen.deep()
        elif c < 0.82:
            m = gen.observed_junk(gen.act())
            yield "observed_malformed", ep or "act", packb(m)
        elif c < 0.89:
            eid = r.choice(["never-begun-" + gen.eid(), "fz-0", "x" * 256, "é"])
            if r.random() < 0.6:
                m = gen.act()
                m["episode_id"] = eid
                yield "unknown_episode", "act", packb(m)
            else:
                yield "unknown_episode", "reset", packb({"v": PROTOCOL_VERSION, "episode_id": eid, "event": "end"})
        elif c < 0.96:
            m = gen.begin() if r.random() < 0.5 else gen.end()
            m = gen.broken(m) if r.random() < 0.6 else {**m, "event": gen.junk()}
            yield "reset_broken", ep or "reset", packb(m)
        else:
            m = gen.act() if r.random() < 0.5 else gen.begin()
            raw = packb(m)
            cut = r.choice([1, len(raw) // 2, len(raw) - 1])
            tail = r.choice([b"", b"\xc1", b"\x00", r.randbytes(3)])
            yield "truncated_or_trailing", ep or r.choice(endpoints), (raw[:cut] if r.random() < 0.5 else raw + tail
                                                                      if tail else raw[:cut])


# ------------------------------------------------------------------ checking one reply
class Tally:
    def __init__(self) -> None:
        self.by_endpoint: collections.Counter[str] = collections.Counter()
        self.by_category: collections.Counter[str] = collections.Counter()
        self.by_code: collections.Counter[str] = collections.Counter()
        self.ok_by_endpoint: collections.Counter[str] = collections.Counter()
        self.failures: list[str] = []
        self.errors = 0

    def fail(self, what: str) -> None:
        self.failures.append(what)


def check_replies(replies: list[Any], endpoint: str, category: str, payload: bytes | None, tally: Tally) -> None:
    import zenoh

    what = f"{category} -> {endpoint} ({'no payload' if payload is None else f'{len(payload)} bytes'}: " \
           f"{(payload or b'')[:60]!r})"
    tally.by_endpoint[endpoint] += 1
    tally.by_category[category] += 1
    if not replies:
        tally.by_code["<no reply>"] += 1
        return tally.fail(f"silent drop: {what}")
    if len(replies) > 1:
        tally.fail(f"{len(replies)} replies to one request: {what}")
    rep = replies[0]
    if rep.ok is not None:
        tally.by_code["ok"] += 1
        tally.ok_by_endpoint[endpoint] += 1
        try:
            decode_message(bytes(rep.ok.payload.to_bytes()), REPLY_TYPES[endpoint], Limits())
        except Exception as exc:  # noqa: BLE001 - reported as a failure
            tally.fail(f"ok reply that is not a valid {endpoint} reply ({exc}): {what}")
        return None
    raw = bytes(rep.err.payload.to_bytes())
    if raw == b"Timeout" and rep.err.encoding in (zenoh.Encoding.ZENOH_STRING, zenoh.Encoding.ZENOH_BYTES):
        tally.by_code["<timeout>"] += 1
        return tally.fail(f"no reply within {REPLY_TIMEOUT_S} s (a hang): {what}")
    tally.errors += 1
    try:
        m = unpackb(raw)
    except Exception as exc:  # noqa: BLE001
        tally.by_code["<undecodable>"] += 1
        return tally.fail(f"error reply that is not msgpack ({exc}): {raw[:80]!r} for {what}")
    if not (isinstance(m, dict) and m.get("v") == PROTOCOL_VERSION and isinstance(m.get("code"), str)
            and isinstance(m.get("message"), str)):
        tally.by_code["<untyped>"] += 1
        return tally.fail(f"error reply is not {{v, code, message}}: {str(m)[:200]} for {what}")
    code, message = m["code"], m["message"]
    tally.by_code[code] += 1
    if code not in ERROR_CODES:
        tally.fail(f"unknown error code {code!r} ({message[:200]}) for {what}")
    if code == "internal":
        tally.fail(f"internal error for a malformed request (should say what to fix): {message[:200]} for {what}")
    if any(mark in message for mark in TRACEBACK_MARKS):
        tally.fail(f"traceback text in an error message: {message[:300]!r} for {what}")
    return None


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS line")


def run_inputs(session: Any, sp: ServerProcess, inputs: list[tuple[str, str, bytes | None]], tally: Tally,
               deadline: float) -> None:
    """Send ``inputs`` with at most WINDOW in flight; collect each query's replies in order."""
    inflight: collections.deque[tuple[Any, str, str, bytes | None]] = collections.deque()

    def collect() -> None:
        handler, ep, cat, payload = inflight.popleft()
        check_replies(list(handler), ep, cat, payload, tally)

    for cat, ep, payload in inputs:
        if len(tally.failures) >= MAX_FAILURES:
            break
        if time.monotonic() > deadline:
            pytest.fail(f"fuzz run over its {RUN_DEADLINE_S:g} s deadline after {sum(tally.by_endpoint.values())} "
                        "inputs")
        key = sp.keys.endpoint(ep)
        handler = (session.get(key, timeout=REPLY_TIMEOUT_S) if payload is None
                   else session.get(key, payload=payload, timeout=REPLY_TIMEOUT_S))
        inflight.append((handler, ep, cat, payload))
        if len(inflight) >= WINDOW:
            collect()
    while inflight:
        collect()


# ------------------------------------------------------------------ the test
@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    with ServerProcess("builtin", "--memory", "dynamem") as sp:
        yield sp


def test_fuzz_every_queryable_of_a_live_server(server: ServerProcess, record_property: Callable[..., None]) -> None:
    sp = server
    assert sp.meta is not None and sp.proc is not None
    gen = Gen(random.Random(SEED), sp.meta)
    inputs = list(_plan(gen, N_INPUTS))
    assert len(inputs) >= 10_000
    per_endpoint = collections.Counter(ep for _, ep, _ in inputs)
    assert all(per_endpoint[ep] >= 500 for ep in REPLY_TYPES), per_endpoint

    session = open_session(ZenohOptions(mode="client", connect=(sp.endpoint,)))
    tally = Tally()
    t0 = time.monotonic()
    deadline = t0 + RUN_DEADLINE_S
    try:
        warm = 500
        run_inputs(session, sp, inputs[:warm], tally, deadline)
        rss0 = rss_kb(sp.proc.pid)
        run_inputs(session, sp, inputs[warm:], tally, deadline)
        wall = time.monotonic() - t0
        rss1 = rss_kb(sp.proc.pid)
        assert sp.running(), f"the server died under fuzzing:\n{sp.output()[-3000:]}"
        meta = decode_message(bytes(next(iter(session.get(sp.keys.endpoint("meta"), timeout=10))).ok.payload
                                    .to_bytes()), Meta)
        assert meta.server_id == sp.server_id
        health = decode_message(bytes(next(iter(session.get(sp.keys.endpoint("health"), timeout=10))).ok.payload
                                      .to_bytes()), Health)
    finally:
        session.close()

    summary = {"inputs": len(inputs), "wall_s": round(wall, 2), "per_endpoint": dict(per_endpoint),
               "per_category": dict(tally.by_category), "replies_by_code": dict(tally.by_code),
               "ok_by_endpoint": dict(tally.ok_by_endpoint), "rss_mb": [round(rss0 / 1024, 1), round(rss1 / 1024, 1)]}
    print("fuzz summary:", summary)
    record_property("fuzz", summary)
    assert not tally.failures, "\n".join(tally.failures[:MAX_FAILURES])
    assert sum(tally.by_endpoint.values()) == len(inputs)
    # the server counted every error reply it sent; none went missing between its count and ours
    assert health.errors == tally.errors, (health.errors, tally.errors)
    assert tally.ok_by_endpoint["act"] >= 50 and tally.by_code["bad_request"] >= 1000, summary
    assert (rss1 - rss0) / 1024 < RSS_BOUND_MB, summary


# ------------------------------------------------------------------ regressions the fuzzing found
ZERO_SIZE_HUGE = [([2**62, 4], "|S0"), ([2**32, 2**32], "|S0"), ([3, 0, 2**63 - 1], "|V0"), ([2**40], "<U0")]


@pytest.mark.parametrize(("shape", "dtype"), ZERO_SIZE_HUGE)
def test_zero_size_dtypes_cannot_slip_past_the_element_limit(shape: list[int], dtype: str) -> None:
    """A zero-size dtype fits any shape in 0 data bytes, and numpy's element count wraps past 2**63, so a
    2**64-element array passed the element limit and reached the backbone as an extra key. Now refused."""
    raw = packb({"x": {"__ndarray__": True, "data": b"", "dtype": dtype, "shape": shape}})
    with pytest.raises(BadRequest, match="dtype"):
        unpackb(raw)


def test_zero_size_dtype_array_is_refused_by_a_live_server(server: ServerProcess) -> None:
    sp = server
    assert sp.meta is not None
    gen = Gen(random.Random(SEED + 1), sp.meta)
    session = open_session(ZenohOptions(mode="client", connect=(sp.endpoint,)))
    try:
        begin = gen.begin(True)
        rep = list(session.get(sp.keys.endpoint("reset"), payload=packb(begin), timeout=REPLY_TIMEOUT_S))
        assert len(rep) == 1 and rep[0].ok is not None
        for shape, dtype in ZERO_SIZE_HUGE:
            m = gen.act()
            m["obs"]["extra"] = {"__ndarray__": True, "data": b"", "dtype": dtype, "shape": shape}
            rep = list(session.get(sp.keys.endpoint("act"), payload=packb(m), timeout=REPLY_TIMEOUT_S))
            assert len(rep) == 1 and rep[0].err is not None, f"{dtype}{shape} was accepted"
            err = unpackb(bytes(rep[0].err.payload.to_bytes()))
            assert err["code"] == "bad_request" and "dtype" in err["message"], err
        m = gen.act()  # the episode still works after the refusals
        rep = list(session.get(sp.keys.endpoint("act"), payload=packb(m), timeout=REPLY_TIMEOUT_S))
        assert len(rep) == 1 and rep[0].ok is not None, unpackb(bytes(rep[0].err.payload.to_bytes()))
    finally:
        session.close()
