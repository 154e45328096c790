"""The offline memory cache: anchors and bank contents at every step of every recorded episode.

Same definition as the online middleware, computed from the episode file: the same :class:`AnchorDetector` over
the recorded proprio stream, windows cut from the recorded frames by :func:`episode_window`, and the same
:func:`~dynamem.memory.middleware.write_anchor` (encoder at batch size 1, pinned threads) into the same bank
class. The online path differs only in where the window's frames come from (a rolling buffer), which is what the
exactness tests pin down: bank contents equal byte for byte at every step.

Episode files (robomimic-style, as ``dynamem collect`` writes them; keys nest on '/')::

    data/demo_<i>/obs/observation/image        (T, H, W, 3) uint8
    data/demo_<i>/obs/observation/state        (T, 8) float32
    data/demo_<i>/obs/observation/prev_action  (T, 7) float32   (if absent: actions shifted by one, zeros at 0)
    data/demo_<i>/actions                      (T, 7) float32

Cache file layout (HDF5; no pickle)::

    attrs: format = "dynamem-memory-cache/1", config (MemoryConfig JSON), encoder (fingerprint), source
    episodes/<demo name>/                      attrs: num_samples, stage_steps (if the demo has them)
        anchor        (T,) bool        a write happened at step t
        version       (T,) int32       index into state/* of the bank contents after step t (0 = empty bank)
        write_steps   (n,) int64       the steps that wrote
        latents       (n, 16, h, w)    the latent written at each of them
        events        (E, 2) int64     accepted detector events: (event frame, channel 0 gripper/1 motion/2 wrist)
        state/<key>   (n + 1, ...)     bank.state() before any write, then after each write
        proprio       (T, 8) float32, gripper (T,) float32, stored_frames (n, H, W, 3) uint8  (for inspection)
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from dynamem.protocol.bank_state import diff_bank_states

from .anchors import anchors_for_episode
from .config import IMAGE_KEY, PREV_ACTION_KEY, STATE_KEY, MemoryConfig
from .middleware import write_anchor
from .window import SlidingWindowEncoder, episode_window, latent_shape

__all__ = [
    "CACHE_FORMAT",
    "EpisodeCache",
    "RecordedEpisode",
    "build_cache_file",
    "build_episode_cache",
    "diff_states",
    "read_cache",
    "read_episodes",
    "write_cache",
]

CACHE_FORMAT = "dynamem-memory-cache/1"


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


def _demo_index(name: str) -> tuple[int, str]:
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


def read_episodes(path: str, episodes: list[int] | None = None, config: MemoryConfig | None = None
                  ) -> Iterator[RecordedEpisode]:
    """Yield the demos of a robomimic-style file in demo order (``episodes``: positions in that order)."""
    h5py = _need_h5py()
    c = config or MemoryConfig()
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path} is not an episode file: no 'data' group (robomimic layout "
                             "data/demo_i/obs/<key>)")
        names = sorted(f["data"].keys(), key=_demo_index)
        picks = range(len(names)) if episodes is None else episodes
        for i in picks:
            if not 0 <= i < len(names):
                raise IndexError(f"episode {i} not in {path} (it has {len(names)})")
            g = f["data"][names[i]]
            obs = g["obs"]
            for k in (c.image_key, c.state_key):
                if k not in obs:
                    raise ValueError(f"{path}:{names[i]} has no obs/{k}")
            frames = obs[c.image_key][()]
            states = obs[c.state_key][()].astype(np.float32, copy=False)
            if c.prev_action_key in obs:
                prev = obs[c.prev_action_key][()].astype(np.float32, copy=False)
            else:
                acts = g["actions"][()].astype(np.float32)
                prev = np.concatenate([np.zeros_like(acts[:1]), acts[:-1]])
            stage = np.asarray(g.attrs["stage_steps"]) if "stage_steps" in g.attrs else None
            yield RecordedEpisode(names[i], frames, states, prev, stage)


@dataclass
class EpisodeCache:
    name: str
    anchor: np.ndarray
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
    steps = np.flatnonzero(anchor).astype(np.int64)
    lat = []
    for g in steps:
        lat.append(write_anchor(encoder, bank, episode_window(frames, int(g), config.window), int(g)))
        snaps.append(bank.state())
    states = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    entry = latent_shape(frames.shape[1:3])
    return EpisodeCache(
        name=ep.name, anchor=anchor, version=np.cumsum(anchor).astype(np.int32), write_steps=steps,
        latents=np.stack(lat) if lat else np.zeros((0, *entry), np.float32),
        events=np.asarray(events, dtype=np.int64).reshape(-1, 2), states=states,
        proprio=ep.states.astype(np.float32), gripper=ep.gripper.astype(np.float32),
        stored_frames=frames[steps] if steps.size else np.zeros((0, *frames.shape[1:]), np.uint8),
        stage_steps=ep.stage_steps)


def write_cache(path: str, caches: list[EpisodeCache], config: MemoryConfig, encoder_fp: str, source: str = ""
                ) -> None:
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
            for k in ("anchor", "version", "write_steps", "latents", "events", "proprio", "gripper"):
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


def read_cache(path: str) -> tuple[dict, list[EpisodeCache]]:
    """-> (file attrs, episodes in file order)."""
    h5py = _need_h5py()
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != CACHE_FORMAT:
            raise ValueError(f"{path} is not a DynaMem memory cache (format {f.attrs.get('format')!r}); build one "
                             "with `dynamem memory cache EPISODES.h5 -o CACHE.h5`")
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        out = []
        for name in sorted(f["episodes"].keys(), key=_demo_index):
            g = f["episodes"][name]
            out.append(EpisodeCache(
                name=name, **{k: g[k][()] for k in ("anchor", "version", "write_steps", "latents", "events",
                                                      "proprio", "gripper", "stored_frames")},
                states={k: g["state"][k][()] for k in g["state"]},
                stage_steps=np.asarray(g.attrs["stage_steps"]) if "stage_steps" in g.attrs else None))
    return attrs, out


def build_cache_file(episodes_path: str, out_path: str, config: MemoryConfig,
                     encoder: SlidingWindowEncoder | None = None, episodes: list[int] | None = None,
                     log=None) -> list[EpisodeCache]:
    if encoder is None:
        encoder = SlidingWindowEncoder(config.encoder.build(), config.window, config.encoder.threads)
    caches = []
    for ep in read_episodes(episodes_path, episodes, config):
        c = build_episode_cache(ep, config, encoder)
        caches.append(c)
        if log:
            log(f"{ep.name}: {len(ep)} steps, {int(c.anchor.sum())} anchors")
    write_cache(out_path, caches, config, encoder.fingerprint, source=str(episodes_path))
    return caches


def diff_states(online: dict, cached: dict) -> list[str]:
    """Byte-for-byte comparison of two bank states; [] when equal, else what differs."""
    return diff_bank_states(online, cached, ("online", "cache"))


def config_from_cache(attrs: dict) -> MemoryConfig:
    return MemoryConfig.from_json(attrs["config"])

