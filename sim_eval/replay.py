"""``dynamem replay demos.h5 --policy NAME``: recorded episodes through a server, step by step, open loop.

For each demo: ``begin(task, seed, options={"demo": name})``, then ``act`` on the recorded observation of
every step (plus its instruction as ``prompt``), comparing the first action of each reply with the recorded
action — per-step L2 and max-abs error, plotted per episode with the stage boundaries. With DynaMem on the
server (its meta carries a memory config), every act also asks for ``debug_memory`` and the server-side bank
is compared **byte for byte** with the offline cache at that step: the cache given by ``--cache``, or one
built here by ``dynamem memory cache`` with the server's own memory config (the user's tool, run as a
process, so sim_eval needs no memory internals).

Output directory: ``summary.json`` (per demo: steps, mean/max action error, memory steps compared and the
first mismatch), ``action_error.png``, ``steps.jsonl`` (per-step errors).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ReplayConfig", "compare_bank", "replay_demos", "run_replay"]


@dataclass(frozen=True)
class ReplayConfig:
    """``episodes``: demo names or indices, comma-separated (None: all). ``check_memory``: auto|on|off."""

    policy: str
    namespace: str = "default"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    episodes: str | None = None
    check_memory: str = "auto"
    cache: str | None = None
    timeout_s: float = 30.0


def compare_bank(online: Mapping[str, Any], cached: Mapping[str, np.ndarray]) -> list[str]:
    """[] when the server's bank state equals the cached one byte for byte (dtype, shape, bytes), else diffs."""
    from dynamem.protocol.bank_state import diff_bank_states

    return diff_bank_states(online, cached, ("server", "cache"))


class _Cache:
    """Reads a ``dynamem memory cache`` file (layout in ``memory/cache.py``): bank state after each step."""

    def __init__(self, path: Path):
        import h5py

        self._f = h5py.File(path, "r")
        if "episodes" not in self._f:
            raise ValueError(f"{path} is not a memory cache; build one with `dynamem memory cache`")

    def state_at(self, demo: str, t: int) -> dict[str, np.ndarray]:
        g = self._f["episodes"][demo]
        v = int(g["version"][t])
        return {k: g["state"][k][v] for k in g["state"].keys()}

    def has(self, demo: str) -> bool:
        return demo in self._f["episodes"]

    def close(self) -> None:
        self._f.close()


def _build_cache(demos: Path, memory_meta: Mapping, out: Path) -> Path:
    """``dynamem memory cache`` with the server's memory config (from its meta)."""
    cfg = {k: v for k, v in memory_meta.items() if k not in ("mode", "encoder_fingerprint", "step_keys")}
    cfg_path = out.with_suffix(".config.json")
    cfg_path.write_text(json.dumps(cfg))
    args = [sys.executable, "-m", "dynamem.cli", "memory", "cache", str(demos), "-o", str(out),
            "--memory-config", str(cfg_path), "--quiet"]
    res = subprocess.run(args, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"`dynamem memory cache` failed ({res.returncode}): {res.stderr[-2000:]}")
    return out


def _select(names: list[str], spec: str | None) -> list[int]:
    if not spec:
        return list(range(len(names)))
    out = []
    for part in (p.strip() for p in spec.split(",")):
        if part in names:
            out.append(names.index(part))
        elif part.isdigit() and int(part) < len(names):
            out.append(int(part))
        else:
            raise SystemExit(f"replay: no demo {part!r}; the file has {names[:8]}{'...' if len(names) > 8 else ''}")
    return out


def replay_demos(demos_path: Path, out_dir: Path, cfg: ReplayConfig, progress: bool = True) -> dict:
    """Replay the demos through the server of ``cfg.policy``; write and return the summary."""
    from dynamem.client import ClientConfig, PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    from .demos import DemoReader

    out_dir.mkdir(parents=True, exist_ok=True)
    client = PolicyClient(ClientConfig(policy=cfg.policy, namespace=cfg.namespace,
                                       zenoh=ZenohOptions(mode="client", connect=cfg.connect),
                                       timeout_s=cfg.timeout_s, discover_timeout_s=max(20.0, cfg.timeout_s)))
    meta = client.connect()
    mem_meta = dict(meta.memory or {})
    check = cfg.check_memory == "on" or (cfg.check_memory == "auto" and bool(mem_meta))
    if check and not mem_meta:
        raise SystemExit(f"replay --check-memory on: server of {cfg.policy!r} runs no memory middleware "
                         "(start it with --memory dynamem)")
    reader = DemoReader(demos_path)
    cache = None
    tmpdir = None
    summary: dict[str, Any] = {"demos_file": str(demos_path), "policy": cfg.policy, "backbone": meta.backbone,
                               "memory": bool(mem_meta), "memory_checked": check, "episodes": []}
    bar = None
    try:
        picks = _select(reader.names, cfg.episodes)
        if check:
            if cfg.cache:
                cache_path = Path(cfg.cache)
            else:
                tmpdir = tempfile.TemporaryDirectory(prefix="dynamem-replay-")
                cache_path = _build_cache(demos_path, mem_meta, Path(tmpdir.name) / "cache.h5")
            cache = _Cache(cache_path)
            summary["cache"] = str(cfg.cache or "built by `dynamem memory cache` with the server's config")
        total = sum(len(reader[reader.names[i]]) for i in picks) if progress else 0
        if progress:
            try:
                from tqdm import tqdm

                bar = tqdm(total=total, desc="replay", unit="step", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                bar = None
        steps_log = open(out_dir / "steps.jsonl", "w")
        curves = []
        for i in picks:
            demo = reader[reader.names[i]]
            T = len(demo)
            client.begin(f"replay-{demo.name}-{time.time_ns()}", task=reader.env_name, seed=demo.seed,
                         options={"demo": demo.name})
            err_l2 = np.zeros(T)
            err_max = np.zeros(T)
            mem_ok = 0
            mismatch = None
            writes = None
            try:
                for t in range(T):
                    obs = {k: v[t] for k, v in demo.obs.items()}
                    obs["prompt"] = demo.instruction
                    chunk = client.act(obs, options={"debug_memory": True} if check else None)
                    a = np.asarray(chunk.actions[0], np.float32)
                    d = a - demo.actions[t]
                    err_l2[t], err_max[t] = float(np.linalg.norm(d)), float(np.abs(d).max())
                    rec = {"demo": demo.name, "t": t, "l2": err_l2[t], "max_abs": err_max[t]}
                    mem = chunk.info.get("memory") or {}
                    if "writes" in mem:
                        writes = int(mem["writes"])
                    if check:
                        state = chunk.info.get("memory_state")
                        if state is None:
                            diffs = ["the reply has no memory_state (server ignores debug_memory?)"]
                        else:
                            diffs = compare_bank(state, cache.state_at(demo.name, t))
                        rec["bank_equal"] = not diffs
                        if diffs and mismatch is None:
                            mismatch = {"t": t, "diffs": diffs}
                        mem_ok += not diffs
                    steps_log.write(json.dumps(rec) + "\n")
                    if bar is not None:
                        bar.update(1)
            finally:
                client.end()
            ep = {"demo": demo.name, "seed": demo.seed, "steps": T, "action_l2_mean": float(err_l2.mean()),
                  "action_l2_max": float(err_l2.max()), "action_max_abs": float(err_max.max()),
                  "exact_action_steps": int(np.sum(err_max == 0.0)), "stage_steps": list(demo.stage_steps)}
            if check:
                ep.update({"memory_steps_compared": T, "memory_steps_equal": mem_ok, "memory_exact": mem_ok == T,
                           "first_mismatch": mismatch, "memory_writes": writes})
            summary["episodes"].append(ep)
            curves.append((demo.name, err_l2, demo.stage_steps))
        steps_log.close()
    finally:
        if bar is not None:
            bar.close()
        reader.close()
        if cache is not None:
            cache.close()
        if tmpdir is not None:
            tmpdir.cleanup()
        client.close()
    eps = summary["episodes"]
    summary["action_l2_mean"] = float(np.mean([e["action_l2_mean"] for e in eps])) if eps else None
    if check:
        summary["memory_exact"] = all(e["memory_exact"] for e in eps)
    _plot(out_dir / "action_error.png", curves, cfg.policy)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(path: Path, curves, policy: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=120)
    for name, err, stages in curves:
        line, = ax.plot(err, lw=1, label=name)
        for s in stages:
            ax.axvline(s, color=line.get_color(), ls=":", lw=0.8)
    ax.set_xlabel("step")
    ax.set_ylabel("‖a_server − a_recorded‖₂")
    ax.set_title(f"open-loop replay through {policy!r}: per-step action error (dotted: stage boundaries)",
                 fontsize=8)
    if len(curves) <= 10:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_replay(demos: Path, out_dir: Path, cfg: ReplayConfig, serve: str | None = None,
               serve_args: Mapping[str, str] | None = None, serve_flags: str | None = None) -> int:
    """CLI body: optional embedded server, replay, print the summary. Exit code 1 if memory is not exact."""
    from .evaluate import EmbeddedServer, ServeSpec, split_flags

    server = None
    try:
        if serve:
            spec = ServeSpec(serve, cfg.policy, dict(serve_args or {}), split_flags(serve_flags))
            server = EmbeddedServer(spec, cfg.namespace, out_dir / "server.log")
            server.wait_ready()
            cfg = ReplayConfig(cfg.policy, cfg.namespace, (server.endpoint,), cfg.episodes, cfg.check_memory,
                               cfg.cache, cfg.timeout_s)
        s = replay_demos(demos, out_dir, cfg)
    finally:
        if server is not None:
            server.stop()
    print(f"{'demo':<10} {'steps':>6} {'mean L2':>9} {'max |Δ|':>9} {'exact':>6}" +
          ("  memory == cache" if s["memory_checked"] else ""))
    for e in s["episodes"]:
        line = (f"{e['demo']:<10} {e['steps']:>6} {e['action_l2_mean']:>9.2e} {e['action_max_abs']:>9.2e} "
                f"{e['exact_action_steps']:>6}")
        if s["memory_checked"]:
            line += f"  {e['memory_steps_equal']}/{e['memory_steps_compared']}"
        print(line)
    print(f"written to {out_dir} (summary.json, action_error.png, steps.jsonl)")
    if s["memory_checked"] and not s.get("memory_exact", False):
        print("memory: the server's bank differs from the offline cache (see summary.json first_mismatch)",
              file=sys.stderr)
        return 1
    return 0
