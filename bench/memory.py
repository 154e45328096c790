"""DynaMem overheads (DynaMem thesis, §5.5; docs/memory.md), one JSON object on stdout.

    .venv/bin/python bench/memory.py [--quick]

- ``detector_us_per_step``: the incremental R5* detector, floats in (best of 5 passes over a 3000-step stream);
  ``detector_us_per_step_from_arrays`` adds the ``state.tolist()`` the middleware does per act;
  ``detector_ratio_vs_numpy``: a straightforward vectorised NumPy re-scan of the history at every step
  (:func:`rescan_fires_now_numpy`) divided by the incremental detector, same stream, same run (both must agree on
  every anchor). ``numpy_per_step_us`` / ``detector_ratio_vs_numpy_per_step``: the same incremental rule with
  its per-step maths in NumPy (the thesis's "pure NumPy" detector: 11.6 us/step). Target: <= 2 us/step.
- ``encode_ms_128`` / ``encode_ms_256``: one memory write's encode (17-frame window, built-in encoder, batch 1,
  torch pinned to 1 thread), median; ``write_ms_128`` adds the bank append. Target: <= 50 ms at 128^2.
- ``inject_ms_per_act``: the middleware's per-act memory time on steps without an anchor (detector, frame buffer,
  attach cached tokens + mask), tokens backbone with D=1024, 128^2 frames; ``memory_ms_per_act_amortized``: the
  same over all steps, writes included; ``encoder_calls`` == ``anchors`` (steps without an anchor never encode).
- ``anchor_p99_ratio``: through a real ``dynamem serve noop --memory dynamem`` process (Zenoh, another process),
  a PolicyClient behind ``ActionChunkBroker(replan=5)`` drives synthetic 128^2 episodes, the client spending
  ``--step-ms`` (default 10 ms, a robosuite step with a 128^2 render on this CPU) per executed control step, as a
  sim does: p99 act latency over the requests that wrote the memory (an anchor at any of their steps, observed
  ones included) / p99 over the requests that did not. The server defers writes no read of the request needs
  (a backbone that reads no memory) until after the reply, so the encode leaves the act's latency as long as
  the client's slack covers it. ``anchor_p99_ratio_inline``: the same run with ``debug_memory`` (every write
  in the request, the exact bank returned), the cost without deferral. Target: ``anchor_p99_ratio`` <= 1.5.
  Ten episodes give ~80 anchor requests, so their p99 is their slowest one (one scheduler hiccup on a shared
  machine); ``anchor_p95_ratio`` and ``anchor_share_over_non_anchor_p99`` (the share of anchor requests slower
  than the non-anchor p99: ~0.01 when anchor steps cost nothing extra) are the statistics that one outlier does
  not move.
- ``session_bytes_128`` / ``session_bytes_256``: a live DynaMem session (frame buffer + full K=32 bank + cached
  detector; a latents backbone) at 128^2 / 256^2; ``session_bytes_256_<bank>`` for the other banks, full. Target: <= 8 MB
  at 256^2 for the default.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np


def _stream(T: int, seed: int = 0):
    """Piecewise-constant eef velocities / wrist rates / gripper commands, like a scripted expert."""
    rng = np.random.default_rng(seed)
    pos, ang = np.zeros(3), 0.0
    states, grip = [], []
    g = -1.0
    while len(states) < T:
        n = int(rng.integers(8, 60))
        v = rng.choice([0.0, 0.008]) * rng.standard_normal(3)
        w = rng.choice([0.0, 0.0, 0.06])
        if rng.random() < 0.3:
            g = -g
        for _ in range(n):
            th = np.pi - 0.05
            states.append([*pos, th * np.cos(ang), th * np.sin(ang), 0.0, 0.04, -0.04])
            grip.append(g)
            pos = pos + v + rng.normal(0, 2e-4, 3)
            ang += w
    return np.asarray(states[:T], np.float32), np.asarray(grip[:T], np.float32)


class NumpyStepDetector:
    """The same incremental rule with its per-step maths in NumPy (the thesis's detector was 'pure NumPy',
    11.6 us/step): a second baseline, so the ratio is not only about O(t) re-scanning."""

    def __init__(self, c):
        self.c, self.t = c, -1
        self.prev_p = np.zeros(3)
        self.prev_q = np.array([1.0, 0.0, 0.0, 0.0])
        self.acc = np.zeros(3, dtype=bool)
        self.n = np.zeros(3, dtype=np.int64)
        self.r_thr = 1.0 - np.cos(c.rotation_threshold / 2.0)
        self.pending: list[int] = []

    def step(self, state: np.ndarray, grip: float) -> bool:
        c = self.c
        self.t += 1
        t = self.t
        s = np.asarray(state, dtype=np.float64)
        th = np.linalg.norm(s[3:6])
        if th > 1e-12:
            q = np.concatenate([[np.cos(th / 2)], np.sin(th / 2) / th * s[3:6]])
        else:
            q = np.array([1.0, 0.0, 0.0, 0.0])
        raw = np.array([grip > c.gripper_threshold,
                        t > 0 and np.sum((s[:3] - self.prev_p) ** 2) > c.motion_threshold ** 2,
                        t > 0 and 1.0 - abs(np.dot(q, self.prev_q)) > self.r_thr])
        self.prev_p, self.prev_q = s[:3], q
        diff = raw != self.acc
        self.n = np.where(diff, self.n + 1, 0)
        flip = self.n >= c.debounce
        confirmed = bool(flip[0] or flip[1] or (flip[2] and raw[2]))
        self.acc = np.where(flip, raw, self.acc)
        self.n = np.where(flip, 0, self.n)
        if confirmed:
            w = c.write_step(t - c.debounce + 1)
            if not self.pending or self.pending[-1] != w:
                self.pending.append(w)
        if self.pending and self.pending[0] == t:
            self.pending.pop(0)
            return True
        return False


def bench_detector(T: int, rescan_T: int) -> dict:
    from dynamem.memory.anchors import (
        AnchorConfig,
        AnchorDetector,
        rescan_anchors_numpy,
        rescan_fires_now_numpy,
    )

    states, grip = _stream(T)
    rows, gl = states.tolist(), grip.tolist()
    best = float("inf")
    fired = None
    for _ in range(5):
        det = AnchorDetector()
        step = det.step
        t0 = time.perf_counter()
        f = [step(r[0], r[1], r[2], r[3], r[4], r[5], g) for r, g in zip(rows, gl)]
        best = min(best, (time.perf_counter() - t0) / T)
        fired = f
    best_arr = float("inf")
    for _ in range(3):
        det = AnchorDetector()
        t0 = time.perf_counter()
        for s, p in zip(states, grip):
            det.step_obs(s, (p,))
        best_arr = min(best_arr, (time.perf_counter() - t0) / T)
    c = AnchorConfig()
    best_np_step = float("inf")
    for _ in range(3):
        nd = NumpyStepDetector(c)
        t0 = time.perf_counter()
        f_np = [nd.step(st, g) for st, g in zip(states, gl)]
        best_np_step = min(best_np_step, (time.perf_counter() - t0) / T)
    assert f_np == fired, "incremental detector and the NumPy-per-step variant disagree"
    # the baseline: at every step, re-scan the whole history with vectorised numpy
    n = min(T, rescan_T)
    t0 = time.perf_counter()
    fired_np = [rescan_fires_now_numpy(states[: t + 1], grip[: t + 1], c) for t in range(n)]
    np_per_step = (time.perf_counter() - t0) / n
    assert fired_np == fired[:n], "incremental detector and NumPy re-scan disagree"
    assert np.flatnonzero(fired).tolist() == rescan_anchors_numpy(states, grip, c).tolist()
    return {"detector_us_per_step": round(best * 1e6, 3),
            "detector_us_per_step_from_arrays": round(best_arr * 1e6, 3),
            "numpy_rescan_us_per_step": round(np_per_step * 1e6, 1),
            "numpy_rescan_steps": n,
            "detector_ratio_vs_numpy": round(np_per_step / best, 1),
            "numpy_per_step_us": round(best_np_step * 1e6, 2),
            "detector_ratio_vs_numpy_per_step": round(best_np_step / best, 1),
            "detector_episode_steps": T, "detector_anchors": int(sum(fired))}


def bench_encode(size: int, reps: int) -> tuple[float, float]:
    from dynamem.memory.banks import AppendOnlyBank
    from dynamem.memory.encoders import BuiltinCausalEncoder
    from dynamem.memory.middleware import write_anchor
    from dynamem.memory.window import SlidingWindowEncoder

    sw = SlidingWindowEncoder(BuiltinCausalEncoder(), threads=1)
    rng = np.random.default_rng(0)
    frames = list(rng.integers(0, 256, (17, size, size, 3), dtype=np.uint8))
    for _ in range(2):
        sw.latent_at(frames)
    enc = []
    for _ in range(reps):
        t0 = time.perf_counter()
        sw.latent_at(frames)
        enc.append(time.perf_counter() - t0)
    bank = AppendOnlyBank((16, size // 8, size // 8))
    wr = []
    for i in range(reps):
        t0 = time.perf_counter()
        write_anchor(sw, bank, frames, 4 * i)
        wr.append(time.perf_counter() - t0)
    return statistics.median(enc) * 1e3, statistics.median(wr) * 1e3


def bench_middleware(size: int, token_dim: int) -> dict:
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import DynaMem
    from dynamem.memory.synthetic import synthetic_episode
    from dynamem.protocol import ActionChunk, BasePolicy, EpisodeContext, PolicySpec

    class Tokens(BasePolicy):
        spec = PolicySpec(chunk_len=10, memory="tokens", memory_token_dim=token_dim)

        def act(self, obs, ctx=None):
            return ActionChunk(np.zeros((10, 7), np.float32))

    mw = DynaMem(Tokens(), MemoryConfig())
    ep, _ = synthetic_episode(size=size, scale=2)
    ctx = EpisodeContext("bench")
    mw.setup_episode(ctx)
    quiet, every = [], []
    for t in range(len(ep)):
        ctx.step = t
        info = mw.act(ep.obs(t), ctx).info["memory"]
        every.append(info["memory_ms"])
        if not info["anchor"]:
            quiet.append(info["memory_ms"])
    sess = ctx.state["dynamem"]
    return {"inject_ms_per_act": round(statistics.median(quiet), 4),
            "inject_ms_per_act_mean": round(statistics.fmean(quiet), 4),
            "memory_ms_per_act_amortized": round(statistics.fmean(every), 4),
            "anchors": int(sess.writes), "encoder_calls": int(mw.encoder.calls), "episode_steps": len(ep),
            "inject_token_dim": token_dim}


def bench_anchor_latency(episodes: int, step_ms: float) -> dict:
    from dataclasses import replace

    from dynamem.client import ActionChunkBroker, PolicyClient
    from dynamem.client.launch import ServerProcess
    from dynamem.memory.synthetic import synthetic_episode
    from dynamem.protocol.transport import ZenohOptions

    out: dict = {}
    eps = [synthetic_episode(size=128, seed=i, scale=2)[0] for i in range(episodes)]
    with ServerProcess("noop", "--memory", "dynamem", "--max-batch", "1") as sp:
        client = PolicyClient(sp.name, namespace=sp.namespace,
                              zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)), timeout_s=30)
        for tag, opts in (("", {}), ("_inline", {"debug_memory": True})):
            client.config = replace(client.config, request_options=opts)
            broker = ActionChunkBroker(client, replan=5)
            anchor, quiet, srv_a, srv_q = [], [], [], []
            for i, ep in enumerate(eps):
                broker.begin(f"anchor-bench{tag}-{i}")
                for t in range(len(ep)):
                    obs = ep.obs(t)
                    t0 = time.perf_counter()
                    chunk = broker.act(obs)
                    dt = (time.perf_counter() - t0) * 1e3
                    if broker.fresh:
                        wrote = bool(chunk.info["memory"]["anchor_steps"])
                        (anchor if wrote else quiet).append(dt)
                        (srv_a if wrote else srv_q).append(chunk.info["timing"]["total_ms"])
                    time.sleep(step_ms / 1e3)          # the sim executes the action
                broker.end()
            p99a, p99q = float(np.percentile(anchor, 99)), float(np.percentile(quiet, 99))
            out.update({f"anchor_p99_ms{tag}": round(p99a, 3), f"non_anchor_p99_ms{tag}": round(p99q, 3),
                        f"anchor_p50_ms{tag}": round(float(np.median(anchor)), 3),
                        f"non_anchor_p50_ms{tag}": round(float(np.median(quiet)), 3),
                        f"anchor_p99_ratio{tag}": round(p99a / p99q, 3),
                        f"anchor_server_p50_ms{tag}": round(float(np.median(srv_a)), 3),
                        f"non_anchor_server_p50_ms{tag}": round(float(np.median(srv_q)), 3),
                        f"anchor_requests{tag}": len(anchor), f"non_anchor_requests{tag}": len(quiet),
                        # p99 over ~80 anchor requests is their slowest one: two statistics that are not
                        f"anchor_p95_ratio{tag}": round(float(np.percentile(anchor, 95))
                                                        / float(np.percentile(quiet, 95)), 3),
                        f"anchor_share_over_non_anchor_p99{tag}": round(float(np.mean(np.array(anchor) > p99q)), 4)})
        client.close()
    out["anchor_bench_step_ms"] = step_ms
    return out


def session_bytes(size: int, bank_cfg) -> int:
    from dynamem.memory.config import MemoryConfig
    from dynamem.memory.middleware import MemorySession

    cfg = MemoryConfig(bank=bank_cfg)
    rng = np.random.default_rng(0)
    sess = MemorySession(cfg)
    sess.bank = cfg.bank.build((16, size // 8, size // 8))
    for t in range(40):                        # a full frame buffer
        sess.buffer.push(rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
    for i in range(200):                       # a full bank (fill without encoding: the contents' size matters)
        sess.bank.write(rng.standard_normal((16, size // 8, size // 8)).astype(np.float32), 4 * i)
        sess.detector.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    sess.bank.read()                           # reads are cached per bank version: count them too
    return int(sess.nbytes())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--step-ms", type=float, default=10.0, help="client time per executed control step")
    ap.add_argument("--only-anchor", action="store_true", help="only the through-a-server anchor latency")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from dynamem.memory.banks import AppendOnlyConfig, MultiBankConfig, SlotMemoryConfig, TokenMergeConfig

    out: dict = {"load_avg_start": list(os.getloadavg())}
    out.update(bench_anchor_latency(3 if args.quick else 10, args.step_ms))
    if args.only_anchor:
        out["targets"] = {"anchor_p99_ratio<=1.5": out["anchor_p99_ratio"] <= 1.5}
        out["load_avg_end"] = list(os.getloadavg())
        print(json.dumps(out))
        return 0
    out.update(bench_detector(3000, 600 if args.quick else 3000))
    reps = 5 if args.quick else 15
    e128, w128 = bench_encode(128, reps)
    e256, w256 = bench_encode(256, reps)
    out.update({"encode_ms_128": round(e128, 2), "write_ms_128": round(w128, 2), "encode_ms_256": round(e256, 2),
                "write_ms_256": round(w256, 2)})
    out.update(bench_middleware(128, 1024))
    out["session_bytes_128"] = session_bytes(128, AppendOnlyConfig())
    out["session_bytes_256"] = session_bytes(256, AppendOnlyConfig())
    for name, cfg in (("multibank", MultiBankConfig()), ("tokenmerge", TokenMergeConfig()),
                      ("slot", SlotMemoryConfig())):
        out[f"session_bytes_256_{name}"] = session_bytes(256, cfg)
    out["targets"] = {"detector_us_per_step<=2": out["detector_us_per_step"] <= 2.0,
                      "write_ms_128<=50": out["write_ms_128"] <= 50.0,
                      "session_bytes_256<=8MB": out["session_bytes_256"] <= 8 * 1024 * 1024,
                      "encoder_calls==anchors": out["encoder_calls"] == out["anchors"],
                      "anchor_p99_ratio<=1.5": out["anchor_p99_ratio"] <= 1.5}
    out["load_avg_end"] = list(os.getloadavg())
    out["env"] = {"python": platform.python_version(), "torch": torch.__version__, "torch_threads": 1,
                  "machine": platform.machine()}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
