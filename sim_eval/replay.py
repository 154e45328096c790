"""``dynamem replay demos.h5 --policy NAME``: recorded episodes through a server, step by step, open loop.

For each demo: ``begin(task, seed, options={"demo": name})``, then ``act`` on the recorded observation of
every step (plus its instruction as ``prompt``), comparing the first action of each reply with the recorded
action — per-step L2 and max-abs error, plotted per episode with the stage boundaries. With DynaMem on the
server (its meta carries a memory config), every act also asks for ``debug_memory`` and the server-side bank
is compared **byte for byte** with the offline cache at that step: the cache given by ``--cache``, or one
built here (``dynamem.memory.cache``, the code behind ``dynamem memory cache``) with the server's own memory
config. Demos are listed and numbered as :class:`dynamem.memory.cache.DemoFile` says, for the server's
``replay`` backbone and the cache alike.

Output directory: ``summary.json`` (per demo: steps, mean/max action error, memory steps compared and the
first mismatch), ``action_error.png``, ``steps.jsonl`` (per-step errors).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from dynamem.memory.cache import (
    EpisodeCache,
    build_episode_cache,
    cache_encoder,
    config_from_meta,
    diff_states,
    read_cache,
    read_episodes,
)
from dynamem.memory.config import MemoryConfig

from dynamem.atomic import write_text

from .demos import Demo, DemoReader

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
    return diff_states(online, cached, ("server", "cache"))


class _ExpectedBanks:
    """The bank state the server should hold after each step of a demo: read from a ``--cache`` file, or built
    here, one demo at a time, with the server's memory config (the same code as ``dynamem memory cache``)."""

    def __init__(self, demos_path: Path, cache_path: str | None, config: MemoryConfig):
        self.demos_path, self.cache_path, self.config = demos_path, cache_path, config
        self._encoder = None

    def describe(self) -> str:
        return self.cache_path or "built by dynamem.memory.cache with the server's memory config"

    def episode(self, position: int, name: str) -> EpisodeCache:
        """The cache of demo ``name`` (at ``position`` in the demo file's order)."""
        if self.cache_path:
            try:
                return read_cache(self.cache_path, [name])[1][0]
            except KeyError as exc:
                raise SystemExit(f"replay --cache: {exc.args[0]}") from None
        if self._encoder is None:
            self._encoder = cache_encoder(self.config)
        ep = next(read_episodes(self.demos_path, [position], self.config))
        return build_episode_cache(ep, self.config, self._encoder)


@dataclass
class _Step:
    """One replayed step: action error, and (memory checked) what differs from the expected bank."""

    l2: float
    max_abs: float
    diffs: list[str] | None = None  # None: memory not checked
    writes: int | None = None       # the server's count of bank writes so far, when it reports one

    def record(self, demo: str, t: int) -> dict:
        rec: dict[str, Any] = {"demo": demo, "t": t, "l2": self.l2, "max_abs": self.max_abs}
        if self.diffs is not None:
            rec["bank_equal"] = not self.diffs
        return rec


def _memory_config(cfg: ReplayConfig, meta) -> MemoryConfig | None:
    """The server's memory config when this replay checks memory, else None."""
    mem_meta = dict(meta.memory or {})
    if cfg.check_memory == "off" or (cfg.check_memory == "auto" and not mem_meta):
        return None
    if not mem_meta:
        raise SystemExit(f"replay --check-memory on: server of {cfg.policy!r} runs no memory middleware "
                         "(start it with --memory dynamem)")
    return config_from_meta(mem_meta)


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


@contextlib.contextmanager
def _progress_bar(total: int, enabled: bool) -> Iterator[Any]:
    """A tqdm bar over ``total`` steps, or None (disabled, or tqdm missing)."""
    bar = None
    if enabled:
        try:
            from tqdm import tqdm

            bar = tqdm(total=total, desc="replay", unit="step", dynamic_ncols=True)
        except ImportError:  # pragma: no cover
            bar = None
    try:
        yield bar
    finally:
        if bar is not None:
            bar.close()


def _replay_step(client, demo: Demo, t: int, bank: EpisodeCache | None) -> _Step:
    obs = {k: v[t] for k, v in demo.obs.items()}
    obs["prompt"] = demo.instruction
    chunk = client.act(obs, options={"debug_memory": True} if bank is not None else None)
    d = np.asarray(chunk.actions[0], np.float32) - demo.actions[t]
    mem = chunk.info.get("memory") or {}
    step = _Step(float(np.linalg.norm(d)), float(np.abs(d).max()),
                 writes=int(mem["writes"]) if "writes" in mem else None)
    if bank is not None:
        state = chunk.info.get("memory_state")
        step.diffs = (["the reply has no memory_state (server ignores debug_memory?)"] if state is None
                      else compare_bank(state, bank.state_at(t)))
    return step


def _replay_episode(client, task: str, demo: Demo, bank: EpisodeCache | None, log: IO[str], bar) -> list[_Step]:
    """One demo through the server, one act per recorded step; each step's record goes to ``log``."""
    client.begin(f"replay-{demo.name}-{time.time_ns()}", task=task, seed=demo.seed, options={"demo": demo.name})
    steps = []
    try:
        for t in range(len(demo)):
            steps.append(_replay_step(client, demo, t, bank))
            log.write(json.dumps(steps[-1].record(demo.name, t)) + "\n")
            if bar is not None:
                bar.update(1)
    finally:
        client.end()
    return steps


def _episode_summary(demo: Demo, steps: list[_Step], checked: bool) -> dict:
    err_l2 = np.array([s.l2 for s in steps])
    err_max = np.array([s.max_abs for s in steps])
    ep = {"demo": demo.name, "seed": demo.seed, "steps": len(steps), "action_l2_mean": float(err_l2.mean()),
          "action_l2_max": float(err_l2.max()), "action_max_abs": float(err_max.max()),
          "exact_action_steps": int(np.sum(err_max == 0.0)), "stage_steps": list(demo.stage_steps)}
    if checked:
        equal = sum(not s.diffs for s in steps)
        first = next(({"t": t, "diffs": s.diffs} for t, s in enumerate(steps) if s.diffs), None)
        writes = [s.writes for s in steps if s.writes is not None]
        ep.update({"memory_steps_compared": len(steps), "memory_steps_equal": equal,
                   "memory_exact": equal == len(steps), "first_mismatch": first,
                   "memory_writes": writes[-1] if writes else None})
    return ep


def _connect(cfg: ReplayConfig):
    from dynamem.client import ClientConfig, PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    return PolicyClient(ClientConfig(policy=cfg.policy, namespace=cfg.namespace,
                                     zenoh=ZenohOptions(mode="client", connect=cfg.connect),
                                     timeout_s=cfg.timeout_s, discover_timeout_s=max(20.0, cfg.timeout_s)))


def replay_demos(demos_path: Path, out_dir: Path, cfg: ReplayConfig, progress: bool = True) -> dict:
    """Replay the demos through the server of ``cfg.policy``; write and return the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    client = _connect(cfg)
    try:
        meta = client.connect()
        mem_config = _memory_config(cfg, meta)
        banks = _ExpectedBanks(demos_path, cfg.cache, mem_config) if mem_config is not None else None
        summary: dict[str, Any] = {"demos_file": str(demos_path), "policy": cfg.policy, "backbone": meta.backbone,
                                   "memory": bool(meta.memory), "memory_checked": banks is not None,
                                   "episodes": []}
        if banks is not None:
            summary["cache"] = banks.describe()
        curves = []
        with DemoReader(demos_path) as reader:
            picks = _select(reader.names, cfg.episodes)
            total = sum(reader.length(i) for i in picks)
            with _progress_bar(total, progress) as bar, open(out_dir / "steps.jsonl", "w") as log:
                for i in picks:
                    demo = reader[i]
                    bank = banks.episode(i, demo.name) if banks is not None else None
                    steps = _replay_episode(client, reader.env_name, demo, bank, log, bar)
                    summary["episodes"].append(_episode_summary(demo, steps, bank is not None))
                    curves.append((demo.name, np.array([s.l2 for s in steps]), demo.stage_steps))
    finally:
        client.close()
    eps = summary["episodes"]
    summary["action_l2_mean"] = float(np.mean([e["action_l2_mean"] for e in eps])) if eps else None
    if banks is not None:
        summary["memory_exact"] = all(e["memory_exact"] for e in eps)
    _plot(out_dir / "action_error.png", curves, cfg.policy)
    write_text(out_dir / "summary.json", json.dumps(summary, indent=2))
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
            args = dict(serve_args or {})
            if serve == "replay":
                args.setdefault("path", str(demos.resolve()))  # the replay backbone serves this very file
            spec = ServeSpec(serve, cfg.policy, args, split_flags(serve_flags))
            server = EmbeddedServer(spec, cfg.namespace, out_dir / "server.log")
            server.wait_ready()
            cfg = dataclasses.replace(cfg, connect=(server.endpoint,))
        s = replay_demos(demos, out_dir, cfg)
    finally:
        if server is not None:
            server.stop()
    return _print_summary(s, out_dir)


def _print_summary(s: Mapping[str, Any], out_dir: Path) -> int:
    """The per-demo table on stdout; 1 (and a line on stderr) if the server's memory differs from the cache."""
    checked = s["memory_checked"]
    print(f"{'demo':<10} {'steps':>6} {'mean L2':>9} {'max |Δ|':>9} {'exact':>6}" +
          ("  memory == cache" if checked else ""))
    for e in s["episodes"]:
        line = (f"{e['demo']:<10} {e['steps']:>6} {e['action_l2_mean']:>9.2e} {e['action_max_abs']:>9.2e} "
                f"{e['exact_action_steps']:>6}")
        if checked:
            line += f"  {e['memory_steps_equal']}/{e['memory_steps_compared']}"
        print(line)
    print(f"written to {out_dir} (summary.json, action_error.png, steps.jsonl)")
    if checked and not s.get("memory_exact", False):
        print("memory: the server's bank differs from the offline cache (see summary.json first_mismatch)",
              file=sys.stderr)
        return 1
    return 0
