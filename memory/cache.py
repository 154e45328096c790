"""The offline memory cache: anchors and bank contents at every step of every recorded episode.

Same definition as the online middleware, computed from the episode file: the same :class:`AnchorDetector` over
the recorded proprio stream, the same write rule (:func:`~dynamem.memory.anchors.is_write_step`: anchors, plus
step 0 for a bank that asks for the initial state), windows cut from the recorded frames by
:func:`episode_window`, and the same :func:`~dynamem.memory.middleware.write_anchor` (encoder at batch size 1,
pinned threads) into the same bank class. The online path differs only in where the window's frames come from (a rolling buffer), which is what the
exactness tests pin down: bank contents equal byte for byte at every step.

Episode files (robomimic-style, as ``dynamem collect`` writes them; keys nest on '/')::

    data/demo_<i>/obs/observation/image        (T, H, W, 3) uint8
    data/demo_<i>/obs/observation/state        (T, 8) float32
    data/demo_<i>/obs/observation/prev_action  (T, 7) float32   (if absent: actions shifted by one, zeros at 0)
    data/demo_<i>/actions                      (T, 7) float32
    data/demo_<i>                              attrs: complete = True (written last)

:class:`DemoFile` is the one reader of which demos such a file holds and in which order; the offline cache, the
``replay`` backbone and sim_eval's ``DemoReader`` all list demos through it, so "demo 3" is the same demo to each.

Cache file layout (HDF5; no pickle)::

    attrs: format = "dynamem-memory-cache/2", config (MemoryConfig JSON), encoder (fingerprint), source
    episodes/<demo name>/                      attrs: num_samples, stage_steps (if the demo has them)
        anchor        (T,) bool        the R5* detector fired at step t
        write         (T,) bool        the bank was written at step t (anchors, and step 0 with initial_write)
        version       (T,) int32       index into state/* of the bank contents after step t (0 = empty bank)
        write_steps   (n,) int64       the steps that wrote
        latents       (n, 16, h, w)    the latent written at each of them
        events        (E, 2) int64     accepted detector events: (event frame, channel 0 gripper/1 motion/2 wrist)
        state/<key>   (n + 1, ...)     bank.state() before any write, then after each write
        proprio       (T, 8) float32, gripper (T,) float32, stored_frames (n, H, W, 3) uint8  (for inspection)

Format 1 files (no ``write``; built before banks could write the initial state) are refused with a message to
rebuild, rather than read with another write rule than the server's.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np

from dynamem.atomic import atomic_path

from .anchors import anchors_for_episode, is_write_step
from .config import IMAGE_KEY, PREV_ACTION_KEY, STATE_KEY, MemoryConfig
from .middleware import write_anchor
from .window import SlidingWindowEncoder, episode_window, latent_shape

__all__ = [
    "CACHE_FORMAT",
    "DemoFile",
    "EpisodeCache",
    "RecordedEpisode",
    "build_cache_file",
    "build_episode_cache",
    "cache_encoder",
    "config_from_meta",
    "demo_order",
    "diff_states",
    "read_cache",
    "read_episodes",
    "write_cache",
]

CACHE_FORMAT = "dynamem-memory-cache/2"


def _need_h5py():
    try:
        import h5py
    except ImportError as exc:
        raise ImportError("episode and cache files need h5py: pip install 'dynamem[sim]'") from exc
    return h5py


@dataclass
class RecordedEpisode:
    name: str
    frames: np.ndarray          # (T, H, W, 3) uint8
    states: np.ndarray          # (T, 8) float32
    prev_actions: np.ndarray    # (T, 7) float32
    stage_steps: np.ndarray | None = None

    @property
    def gripper(self) -> np.ndarray:
        return self.prev_actions[:, -1]

    def __len__(self) -> int:
        return len(self.frames)

    def obs(self, t: int) -> dict:
        """The observation of step t as a client sends it."""
        return {IMAGE_KEY: self.frames[t], STATE_KEY: self.states[t], PREV_ACTION_KEY: self.prev_actions[t]}


def demo_order(name: str) -> tuple[int, str]:
    """Sort key of demo names: by the number the name ends with (``demo_2`` before ``demo_10``); a name without
    one (a part file's single ``data/demo``) comes first; ties by name."""
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


class DemoFile:
    """The demos of an episode file: the one rule for which demos count and in which order they come.

    - A demo is a group in ``data/`` (``data/demo_<n>``; a collect part file holds one, ``data/demo``).
    - Only complete demos count: those whose ``complete`` attribute is true. ``dynamem collect`` writes that
      attribute last, so a demo it was appending when it was killed is skipped (:attr:`skipped`) until a resumed
      collect finishes it. A file written by another tool needs ``complete = True`` on each demo.
    - Order: by the number the name ends with (:func:`demo_order`: ``demo_2`` before ``demo_10``). A position
      ("episode 3", ``--episodes 3``, ``options={"demo": "3"}``) indexes :attr:`names`, so it means the same
      demo to every reader.

    Opens the file read-only until :meth:`close` (or the end of a ``with`` block). Needs h5py; no robosuite.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        h5py = _need_h5py()
        self._f = h5py.File(self.path, "r")
        if "data" not in self._f:
            self._f.close()
            raise ValueError(f"{path} is not an episode file: no 'data' group (robomimic layout "
                             "data/demo_<n>/obs/<key>; write one with `dynamem collect`)")
        self.data = self._f["data"]
        demos = sorted((n for n, g in self.data.items() if isinstance(g, h5py.Group)), key=demo_order)
        complete = {n: bool(self.data[n].attrs.get("complete", False)) for n in demos}
        self.names: list[str] = [n for n in demos if complete[n]]
        self.skipped: list[str] = [n for n in demos if not complete[n]]

    def __len__(self) -> int:
        return len(self.names)

    def name(self, demo: int | str) -> str:
        """The name of a demo given by position in :attr:`names` or by name; IndexError/KeyError if none."""
        if isinstance(demo, str):
            if demo not in self.names:
                why = " (incomplete: no 'complete' attribute)" if demo in self.skipped else ""
                raise KeyError(f"{self.path} has no complete demo {demo!r}{why}; complete demos: "
                               f"{self.names[:5]}{'...' if len(self.names) > 5 else ''}")
            return demo
        if not 0 <= demo < len(self.names):
            raise IndexError(f"episode {demo} not in {self.path} (it has {len(self.names)} complete demo(s))")
        return self.names[demo]

    def group(self, demo: int | str):
        """The h5py group of a demo (by position or name)."""
        return self.data[self.name(demo)]

    @property
    def env_args(self) -> dict[str, Any] | None:
        """``data.attrs["env_args"]`` parsed (``env_name``, ``env_kwargs``), or None when absent or not JSON."""
        raw = _attr_str(self.data.attrs, ("env_args",))
        try:
            out = json.loads(raw) if raw else None
        except ValueError:
            return None
        return out if isinstance(out, dict) else None

    @property
    def task(self) -> str | None:
        """The file's task: ``data.attrs["task"]`` (or ``env_name``/``env``), else ``env_args["env_name"]``."""
        return _attr_str(self.data.attrs, ("task", "env_name", "env")) or (self.env_args or {}).get("env_name")

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _attr_str(attrs: Mapping[str, Any], keys: tuple[str, ...]) -> str | None:
    for k in keys:
        if k in attrs:
            v = attrs[k]
            return v.decode() if isinstance(v, bytes) else str(v)
    return None


def read_episodes(path: str | Path, episodes: list[int] | None = None, config: MemoryConfig | None = None
                  ) -> Iterator[RecordedEpisode]:
    """Yield the complete demos of an episode file in :class:`DemoFile` order (``episodes``: positions in it)."""
    c = config or MemoryConfig()
    with DemoFile(path) as f:
        if not f.names and f.skipped:
            raise ValueError(f"{path}: none of its {len(f.skipped)} demo(s) is complete (the 'complete' attribute "
                             "`dynamem collect` writes last is missing); resume the collect, or set "
                             "attrs['complete'] = True on demos written by another tool")
        for i in range(len(f)) if episodes is None else episodes:
            yield _recorded_episode(f, f.name(i), c)


def _recorded_episode(f: DemoFile, name: str, c: MemoryConfig) -> RecordedEpisode:
    g = f.data[name]
    obs = g["obs"]
    for k in (c.image_key, c.state_key):
        if k not in obs:
            raise ValueError(f"{f.path}:{name} has no obs/{k}")
    frames = obs[c.image_key][()]
    states = obs[c.state_key][()].astype(np.float32, copy=False)
    if c.prev_action_key in obs:
        prev = obs[c.prev_action_key][()].astype(np.float32, copy=False)
    else:
        acts = g["actions"][()].astype(np.float32)
        prev = np.concatenate([np.zeros_like(acts[:1]), acts[:-1]])
    stage = np.asarray(g.attrs["stage_steps"]) if "stage_steps" in g.attrs else None
    return RecordedEpisode(name, frames, states, prev, stage)


@dataclass
class EpisodeCache:
    name: str
    anchor: np.ndarray          # (T,) bool: the detector fired
    write: np.ndarray           # (T,) bool: the bank was written (anchors, plus step 0 with initial_write)
    version: np.ndarray
    write_steps: np.ndarray
    latents: np.ndarray
    events: np.ndarray
    states: dict[str, np.ndarray]
    proprio: np.ndarray
    gripper: np.ndarray
    stored_frames: np.ndarray
    stage_steps: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)

    def state_at(self, t: int) -> dict[str, np.ndarray]:
        """Bank contents after step t (what the server's debug_memory reply holds at step t)."""
        v = int(self.version[t])
        return {k: a[v] for k, a in self.states.items()}


def build_episode_cache(ep: RecordedEpisode, config: MemoryConfig, encoder: SlidingWindowEncoder) -> EpisodeCache:
    """The offline pass over one recorded episode."""
    anchor, events = anchors_for_episode(ep.states, ep.gripper, config.anchors)
    frames = ep.frames
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"{ep.name}: frames must be (T, H, W, 3) uint8, got {frames.dtype}{frames.shape}")
    bank = config.bank.build(latent_shape(frames.shape[1:3]))
    snaps = [bank.state()]
    write = np.array([is_write_step(t, a, bank.initial_write) for t, a in enumerate(anchor.tolist())], dtype=bool)
    steps = np.flatnonzero(write).astype(np.int64)
    lat = []
    for g in steps:
        lat.append(write_anchor(encoder, bank, episode_window(frames, int(g), config.window), int(g)))
        snaps.append(bank.state())
    states = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    entry = latent_shape(frames.shape[1:3])
    return EpisodeCache(
        name=ep.name, anchor=anchor, write=write, version=np.cumsum(write).astype(np.int32), write_steps=steps,
        latents=np.stack(lat) if lat else np.zeros((0, *entry), np.float32),
        events=np.asarray(events, dtype=np.int64).reshape(-1, 2), states=states,
        proprio=ep.states.astype(np.float32), gripper=ep.gripper.astype(np.float32),
        stored_frames=frames[steps] if steps.size else np.zeros((0, *frames.shape[1:]), np.uint8),
        stage_steps=ep.stage_steps)


def write_cache(path: str | Path, caches: list[EpisodeCache], config: MemoryConfig, encoder_fp: str,
                source: str = "") -> None:
    """Write the cache file atomically (:func:`dynamem.atomic.atomic_path`; the folder is made): a run stopped halfway
    leaves no file that a resumed study would take for a finished cache."""
    with atomic_path(path) as part:
        _write_cache_h5(part, caches, config, encoder_fp, source)


def _write_cache_h5(path: Path, caches: list[EpisodeCache], config: MemoryConfig, encoder_fp: str,
                    source: str) -> None:
    h5py = _need_h5py()
    with h5py.File(path, "w") as f:
        f.attrs["format"] = CACHE_FORMAT
        f.attrs["config"] = config.to_json()
        f.attrs["encoder"] = encoder_fp
        f.attrs["source"] = source
        f.attrs["built_with"] = _build_env()    # bitwise equality is per machine + library build
        root = f.create_group("episodes")
        for c in caches:
            g = root.create_group(c.name)
            g.attrs["num_samples"] = len(c.anchor)
            if c.stage_steps is not None:
                g.attrs["stage_steps"] = np.asarray(c.stage_steps, dtype=np.int64)
            for k in ("anchor", "write", "version", "write_steps", "latents", "events", "proprio", "gripper"):
                g.create_dataset(k, data=getattr(c, k))
            g.create_dataset("stored_frames", data=c.stored_frames, compression="gzip", compression_opts=1)
            s = g.create_group("state")
            for k, a in c.states.items():
                kw = {"compression": "gzip", "compression_opts": 1} if a.ndim >= 3 else {}
                s.create_dataset(k, data=a, **kw)


def _build_env() -> str:
    import json
    import platform
    import sys

    torch = sys.modules.get("torch")
    return json.dumps({"numpy": np.__version__, "torch": getattr(torch, "__version__", None),
                       "python": platform.python_version(), "machine": platform.machine(),
                       "processor": platform.processor()})


def read_cache(path: str | Path, names: list[str] | None = None) -> tuple[dict, list[EpisodeCache]]:
    """-> (file attrs, episodes in demo order). ``names``: read only these episodes (KeyError if one is absent)."""
    h5py = _need_h5py()
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if isinstance(fmt, str) and fmt.startswith("dynamem-memory-cache/") and fmt != CACHE_FORMAT:
            raise ValueError(f"{path} is a DynaMem memory cache of format {fmt!r}; this build reads {CACHE_FORMAT!r} "
                             "(banks that ask for it are also written the initial state at step 0, which older "
                             "caches lack): rebuild it with `dynamem memory cache EPISODES.h5 -o CACHE.h5`")
        if fmt != CACHE_FORMAT:
            raise ValueError(f"{path} is not a DynaMem memory cache (format {f.attrs.get('format')!r}); build one "
                             "with `dynamem memory cache EPISODES.h5 -o CACHE.h5`")
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        have = sorted(f["episodes"].keys(), key=demo_order)
        missing = [n for n in names or () if n not in have]
        if missing:
            raise KeyError(f"{path} holds no cache of episode(s) {missing}; it has {have[:8]}"
                           f"{'...' if len(have) > 8 else ''} (build it from the same episode file)")
        out = []
        for name in have if names is None else names:
            g = f["episodes"][name]
            out.append(EpisodeCache(
                name=name, **{k: g[k][()] for k in ("anchor", "write", "version", "write_steps", "latents",
                                                      "events", "proprio", "gripper", "stored_frames")},
                states={k: g["state"][k][()] for k in g["state"]},
                stage_steps=np.asarray(g.attrs["stage_steps"]) if "stage_steps" in g.attrs else None))
    return attrs, out


def build_cache_file(episodes_path: str, out_path: str, config: MemoryConfig,
                     encoder: SlidingWindowEncoder | None = None, episodes: list[int] | None = None,
                     log=None) -> list[EpisodeCache]:
    if encoder is None:
        encoder = cache_encoder(config)
    caches = []
    for ep in read_episodes(episodes_path, episodes, config):
        c = build_episode_cache(ep, config, encoder)
        caches.append(c)
        if log:
            log(f"{ep.name}: {len(ep)} steps, {int(c.anchor.sum())} anchors, {len(c.write_steps)} writes")
    write_cache(out_path, caches, config, encoder.fingerprint, source=str(episodes_path))
    return caches


def diff_states(online: Mapping[str, Any], cached: Mapping[str, Any], names: tuple[str, str] = ("online", "cache"),
                ignore: tuple[str, ...] = ("step",)) -> list[str]:
    """Byte-for-byte comparison of two bank states (``info["memory_state"]`` with ``debug_memory``, or
    :meth:`EpisodeCache.state_at`): [] when every array equals the other's in dtype, shape and bytes, else one
    line per difference, naming the two sides by ``names``. Keys in ``ignore`` are not compared."""
    na, nb = names
    out = []
    ka, kb = set(online) - set(ignore), set(cached) - set(ignore)
    if ka != kb:
        out.append(f"keys differ: {na} {sorted(ka)} vs {nb} {sorted(kb)}")
    for k in sorted(ka & kb):
        x, y = np.asarray(online[k]), np.asarray(cached[k])
        if x.dtype != y.dtype or x.shape != y.shape:
            out.append(f"{k}: {na} {x.dtype}{x.shape} vs {nb} {y.dtype}{y.shape}")
        else:
            bx = np.ascontiguousarray(x).view(np.uint8).reshape(x.size, -1)
            by = np.ascontiguousarray(y).view(np.uint8).reshape(y.size, -1)
            n = int((bx != by).any(axis=1).sum())  # elements whose bytes differ (NaN payloads included)
            if n:
                out.append(f"{k}: {n} element(s) differ")
    return out


def cache_encoder(config: MemoryConfig) -> SlidingWindowEncoder:
    """A fresh encoder of ``config`` as the cache runs it (batch size 1, ``config.encoder.threads`` threads)."""
    return SlidingWindowEncoder(config.encoder.build(), config.window, config.encoder.threads)


def config_from_cache(attrs: dict) -> MemoryConfig:
    return MemoryConfig.from_json(attrs["config"])


META_DERIVED_KEYS = ("mode", "encoder_fingerprint", "step_keys")
"""Keys of a server's ``meta.memory`` that DynaMem derives (not part of its MemoryConfig)."""


def config_from_meta(memory: Mapping[str, Any]) -> MemoryConfig:
    """The MemoryConfig a server's DynaMem runs, from the ``memory`` table of its meta (``describe()``)."""
    return MemoryConfig.from_dict({k: v for k, v in memory.items() if k not in META_DERIVED_KEYS})

