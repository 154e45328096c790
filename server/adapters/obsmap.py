"""Observation maps: how one remote backbone's observation/action conventions line up with ours, as data.

An :class:`ObsMap` says, for one adapter, which of our observation keys (``dynamem.protocol.observation``) go to
which upstream key, how images are brought to the upstream resolution (resize with letterbox padding, or plain
resize), how many frames of an image stack the upstream wants, how our proprio state vector is cut into the
upstream's state fields, the prompt key, and the chunk length, action dimension and chunk rate of the replies.
The adapter code only runs the map; ``dynamem serve --list`` prints it; :meth:`ObsMap.check` runs at start-up.

Upstream keys are paths: a tuple of names, so nested request bodies (GR00T's ``{"video": {"ego_view": ...}}``)
and flat keys that contain ``/`` (openpi's ``"observation/image"``) are both plain data. Overrides come from
``--arg`` flags: ``image_size=224x224``, ``chunk_len=10``, ``action_dim=7``, ``upstream_hz=5``, ``frames=2``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from dynamem.protocol import ArraySpec, BadRequest, PolicySpec
from dynamem.protocol.observation import IMAGE_KEYS, PROMPT_KEY, STATE_KEY

__all__ = ["ImageField", "ObsMap", "StateField", "interpolate_chunk", "parse_size", "resize_image"]

Path = tuple[str, ...]


def _fmt_path(path: Path) -> str:
    return ".".join(path)


@dataclass(frozen=True)
class ImageField:
    """One camera: our ``src`` key -> upstream ``dst`` path, at ``size`` (H, W) (None: as sent), ``resize`` in
    ``"pad"`` (aspect-preserving resize, zero letterbox, openpi's ``resize_with_pad``), ``"stretch"`` or
    ``"none"``; ``frames`` > 1: a (frames, H, W, 3) stack of the latest frames of the episode (the first frame
    repeated until enough have been seen); ``batch_dims``: leading singleton axes the upstream wants (GR00T's
    batch and time axes); ``required``: a request without ``src`` is refused (otherwise a black image is sent
    when ``size`` is known, else the key is left out)."""

    src: str
    dst: Path
    size: tuple[int, int] | None = None
    resize: str = "pad"
    frames: int = 1
    batch_dims: int = 0
    required: bool = True

    def describe(self) -> str:
        size = f"{self.size[0]}x{self.size[1]}" if self.size else "as sent"
        extra = f", {self.frames} frames" if self.frames > 1 else ""
        return f"{self.src} -> {_fmt_path(self.dst)} ({size}, {self.resize}{extra})"


@dataclass(frozen=True)
class StateField:
    """A slice ``[start, stop)`` of one of our float vectors (``src``: the proprio state by default, or e.g. the
    joint positions) -> an upstream ``dst`` path, zero-padded to ``pad_to`` entries when given; ``batch_dims``
    leading singleton axes."""

    dst: Path
    start: int = 0
    stop: int | None = None
    pad_to: int | None = None
    batch_dims: int = 0
    src: str = STATE_KEY

    def describe(self) -> str:
        stop = "" if self.stop is None else str(self.stop)
        pad = f", padded to {self.pad_to}" if self.pad_to else ""
        return f"{self.src}[{self.start}:{stop}] -> {_fmt_path(self.dst)}{pad}"


@dataclass(frozen=True)
class ObsMap:
    """The whole map of one adapter (see the module docstring).

    ``state_dim``: the length of our state vector the map expects (the spec declares it); ``prompt_dst``: the
    upstream path of the instruction (None: not sent); ``prompt_nest``: the prompt is wrapped as ``[[text]]``
    (GR00T's batch x time layout); ``constants``: fixed upstream fields sent with every request;
    ``chunk_len``/``action_dim``: the (H, D) chunk the adapter returns; ``upstream_hz``: the rate of the
    upstream's chunk when it differs from ``control_hz`` (the chunk is then interpolated, see
    :func:`interpolate_chunk`); ``hold_dims``: action dimensions taken from the nearest upstream step instead of
    interpolated (gripper open/close).
    """

    name: str
    images: tuple[ImageField, ...] = ()
    state: tuple[StateField, ...] = ()
    state_dim: int | None = 8
    prompt_dst: Path | None = ("prompt",)
    prompt_nest: bool = False
    constants: Mapping[Path, Any] = field(default_factory=dict)
    chunk_len: int = 10
    action_dim: int = 7
    control_hz: float = 20.0
    upstream_hz: float | None = None
    hold_dims: tuple[int, ...] = ()

    # ---------------------------------------------------------------- construction
    def with_overrides(self, **kw: Any) -> ObsMap:
        """The map with ``--arg`` overrides applied (``image_size``, ``frames``, ``chunk_len``, ``action_dim``,
        ``control_hz``, ``upstream_hz``, ``state_dim``); unknown keys are refused by the caller's factory."""
        m = self
        if kw.get("image_size") is not None:
            size = parse_size(kw["image_size"])
            m = replace(m, images=tuple(replace(f, size=size) for f in m.images))
        if kw.get("frames") is not None:
            m = replace(m, images=tuple(replace(f, frames=int(kw["frames"])) for f in m.images))
        for key, conv in (("chunk_len", int), ("action_dim", int), ("control_hz", float), ("state_dim", int)):
            if kw.get(key) is not None:
                m = replace(m, **{key: conv(kw[key])})
        if kw.get("upstream_hz") is not None:
            hz = float(kw["upstream_hz"])
            m = replace(m, upstream_hz=hz if hz > 0 else None)
        m.check()
        return m

    def check(self, spec: PolicySpec | None = None) -> None:
        """Raise ``ValueError`` saying what to fix when the map is inconsistent, or (with ``spec``) does not fit
        the spec the server will publish (every source key declared with the right kind, the chunk shape)."""
        if self.chunk_len < 1 or self.action_dim < 1 or not self.control_hz > 0:
            raise ValueError(f"{self.name}: chunk_len and action_dim must be >= 1 and control_hz > 0")
        if self.upstream_hz is not None and not self.upstream_hz > 0:
            raise ValueError(f"{self.name}: upstream_hz must be > 0")
        dsts = [f.dst for f in self.images] + [s.dst for s in self.state] + list(self.constants)
        if self.prompt_dst is not None:
            dsts.append(self.prompt_dst)
        dup = sorted({_fmt_path(d) for d in dsts if dsts.count(d) > 1})
        if dup:
            raise ValueError(f"{self.name}: upstream key(s) {dup} are mapped twice")
        for f in self.images:
            if f.resize not in ("pad", "stretch", "none"):
                raise ValueError(f"{self.name}: image resize must be pad, stretch or none, got {f.resize!r}")
            if f.size is not None and (len(f.size) != 2 or min(f.size) < 1):
                raise ValueError(f"{self.name}: image size must be two positive ints, got {f.size}")
            if f.frames < 1 or f.frames > 64:
                raise ValueError(f"{self.name}: frames must be in 1..64, got {f.frames}")
        for s in self.state:
            dim = self.state_dim if s.src == STATE_KEY else None
            stop = dim if s.stop is None else s.stop
            if s.start < 0 or (stop is not None and (stop <= s.start or (dim and stop > dim))):
                raise ValueError(f"{self.name}: state slice [{s.start}:{s.stop}] does not fit a state of "
                                 f"{self.state_dim} entries")
            if s.pad_to is not None and stop is not None and s.pad_to < stop - s.start:
                raise ValueError(f"{self.name}: pad_to {s.pad_to} is shorter than the slice [{s.start}:{stop}]")
        for i in self.hold_dims:
            if not 0 <= i < self.action_dim:
                raise ValueError(f"{self.name}: hold dimension {i} is outside the action dimension {self.action_dim}")
        if spec is None:
            return
        for f in self.images:
            a = spec.observation.get(f.src)
            if a is None or a.dtype != "uint8" or len(a.shape) != 3:
                raise ValueError(f"{self.name}: the map reads image {f.src!r} but the spec does not declare it as an "
                                 "(H, W, 3) uint8 image")
        for src in {s.src for s in self.state}:
            a = spec.observation.get(src)
            if a is None or a.dtype != "float32":
                raise ValueError(f"{self.name}: the map reads {src!r} but the spec does not declare it float32")
        if (spec.chunk_len, spec.action_dim) != (self.chunk_len, self.action_dim):
            raise ValueError(f"{self.name}: the spec's chunk ({spec.chunk_len}, {spec.action_dim}) differs from the "
                             f"map's ({self.chunk_len}, {self.action_dim})")

    def spec(self) -> PolicySpec:
        """The spec our server publishes for this map: the source keys it reads, the chunk it returns."""
        obs: dict[str, ArraySpec] = {}
        for f in self.images:
            obs[f.src] = ArraySpec((None, None, 3), "uint8", required=f.required)
        for src in dict.fromkeys(s.src for s in self.state):
            fixed = src == STATE_KEY and self.state_dim
            obs[src] = ArraySpec((self.state_dim,) if fixed else (None,), "float32")
        if self.prompt_dst is not None:
            obs[PROMPT_KEY] = ArraySpec((), "str", required=False)
        spec = PolicySpec(observation=obs, action_dim=self.action_dim, chunk_len=self.chunk_len,
                          control_hz=self.control_hz, memory=None)
        self.check(spec)
        return spec

    def describe(self) -> dict[str, Any]:
        """JSON-able summary (``meta`` and ``dynamem serve --list``)."""
        d: dict[str, Any] = {
            "images": [f.describe() for f in self.images],
            "state": [s.describe() for s in self.state],
            "prompt": f"{PROMPT_KEY} -> {_fmt_path(self.prompt_dst)}" if self.prompt_dst else None,
            "chunk": f"({self.chunk_len}, {self.action_dim}) at {self.control_hz:g} Hz",
        }
        if self.upstream_hz:
            d["chunk"] += f", interpolated from the upstream's {self.upstream_hz:g} Hz"
        if self.constants:
            d["constants"] = {_fmt_path(k): v for k, v in self.constants.items()}
        return d

    # ---------------------------------------------------------------- running
    def new_history(self) -> dict[str, list[np.ndarray]]:
        """Per-episode frame history for image stacks (keep it in ``ctx.state``)."""
        return {_fmt_path(f.dst): [] for f in self.images if f.frames > 1}

    def apply(self, obs: Mapping[str, Any], history: dict[str, list[np.ndarray]] | None = None) -> dict[str, Any]:
        """Our observation -> the upstream's request body (nested dict). Raises :class:`BadRequest` for a missing
        required key or a state vector too short for the layout."""
        out: dict[str, Any] = {}
        resized: dict[tuple, np.ndarray] = {}  # one camera feeding two upstream cameras is resized once
        for f in self.images:
            img = obs.get(f.src)
            if img is None:
                if f.required:
                    raise BadRequest(f"{self.name} needs image {f.src!r} (it becomes upstream "
                                     f"{_fmt_path(f.dst)!r})")
                if f.size is None:
                    continue
                img = np.zeros((*f.size, 3), np.uint8)
            key = (f.src, f.size, f.resize)
            if key not in resized:
                resized[key] = resize_image(img if type(img) is np.ndarray else np.asarray(img), f.size, f.resize)
            img = resized[key]
            if f.frames > 1:
                hist = history.setdefault(_fmt_path(f.dst), []) if history is not None else []
                hist.append(img)
                del hist[:-f.frames]
                frames = [hist[0]] * (f.frames - len(hist)) + hist
                img = np.stack(frames)
            _put(out, f.dst, img.reshape((1,) * f.batch_dims + img.shape) if f.batch_dims else img)
        vectors: dict[str, np.ndarray] = {}  # one conversion per source vector, however many fields slice it
        for s in self.state:
            state = vectors.get(s.src)
            if state is None:
                if s.src not in obs:
                    raise BadRequest(f"{self.name} needs {s.src!r} (it becomes upstream {_fmt_path(s.dst)!r})")
                state = obs[s.src]
                if type(state) is not np.ndarray or state.dtype != np.float32 or state.ndim != 1:
                    state = np.asarray(state, np.float32).ravel()
                vectors[s.src] = state
            stop = state.size if s.stop is None else s.stop
            if stop > state.size:
                raise BadRequest(f"{self.name}: {s.src!r} has {state.size} entries; the map reads "
                                 f"[{s.start}:{stop}]")
            v = state[s.start:stop]
            if s.pad_to is not None and v.size < s.pad_to:
                v = np.concatenate([v, np.zeros(s.pad_to - v.size, np.float32)])
            # a slice of a vector is contiguous; the codecs make any array contiguous anyway
            _put(out, s.dst, v.reshape((1,) * s.batch_dims + v.shape) if s.batch_dims else v)
        if self.prompt_dst is not None:
            text = obs.get(PROMPT_KEY, "")
            _put(out, self.prompt_dst, [[text]] if self.prompt_nest else text)
        for k, v in self.constants.items():
            _put(out, k, v)
        return out

    def actions_from(self, actions: Any, what: str) -> np.ndarray:
        """The upstream's action chunk -> our (chunk_len, action_dim) float32 chunk: interpolated to the control
        rate when ``upstream_hz`` is set, then cut to ``chunk_len`` rows. Raises ``ValueError`` (the adapter
        maps it to an upstream error) when the shape cannot give that."""
        a = actions if type(actions) is np.ndarray and actions.dtype == np.float32 else \
            np.asarray(actions, dtype=np.float32)
        while a.ndim > 2 and a.shape[0] == 1:  # a leading batch axis
            a = a[0]
        if a.ndim != 2 or a.shape[1] != self.action_dim:
            raise ValueError(f"{what} returned actions of shape {a.shape}; the map expects (N, {self.action_dim}) "
                             "(set --arg action_dim=... to the upstream's action dimension)")
        if self.upstream_hz:
            a = interpolate_chunk(a, self.upstream_hz, self.control_hz, self.chunk_len, self.hold_dims)
        if a.shape[0] < self.chunk_len:
            raise ValueError(f"{what} returned a chunk of {a.shape[0]} actions; the map serves chunks of "
                             f"{self.chunk_len} (set --arg chunk_len=... to at most the upstream's chunk)")
        if a.shape[0] > self.chunk_len:
            a = a[: self.chunk_len]
        if not np.isfinite(a).all():
            raise ValueError(f"{what} returned non-finite actions")
        return a if a.flags.c_contiguous else np.ascontiguousarray(a)


def _put(out: dict[str, Any], path: Path, value: Any) -> None:
    d = out
    for name in path[:-1]:
        d = d.setdefault(name, {})
    d[path[-1]] = value


def parse_size(v: Any) -> tuple[int, int] | None:
    """``"224x224"`` / ``"224"`` / ``(224, 224)`` -> (H, W); ``"none"`` / None -> None."""
    if v is None or (isinstance(v, str) and v.lower() in ("", "none")):
        return None
    if isinstance(v, (tuple, list)):
        h, w = v
    else:
        parts = str(v).lower().split("x")
        h, w = (parts[0], parts[0]) if len(parts) == 1 else parts
    size = (int(h), int(w))
    if min(size) < 1:
        raise ValueError(f"image size must be positive, got {v!r}")
    return size


def resize_image(img: np.ndarray, size: tuple[int, int] | None, mode: str = "pad") -> np.ndarray:
    """(H, W, 3) uint8 -> (size[0], size[1], 3) uint8. ``pad``: scale to fit keeping the aspect ratio (bilinear),
    centre on black (openpi's ``resize_with_pad``); ``stretch``: scale each axis; a frame already at ``size`` is
    returned as is."""
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise BadRequest(f"an image must be (H, W, 3) uint8, got {img.dtype}{img.shape}")
    if size is None or mode == "none" or img.shape[:2] == tuple(size):
        return img
    from PIL import Image

    th, tw = size
    h, w = img.shape[:2]
    if mode == "stretch":
        return np.asarray(Image.fromarray(img).resize((tw, th), Image.BILINEAR))
    scale = min(th / h, tw / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    small = np.asarray(Image.fromarray(img).resize((nw, nh), Image.BILINEAR))
    out = np.zeros((th, tw, 3), np.uint8)
    top, left = (th - nh) // 2, (tw - nw) // 2
    out[top:top + nh, left:left + nw] = small
    return out


def interpolate_chunk(actions: np.ndarray, upstream_hz: float, control_hz: float, n_out: int,
                      hold_dims: tuple[int, ...] = ()) -> np.ndarray:
    """Resample an (N, D) chunk whose step i is at time i / upstream_hz to ``n_out`` steps at control_hz:
    linear interpolation per dimension, the last upstream action held past the chunk's end; ``hold_dims`` take
    the latest upstream step at or before each output time (a gripper command is not averaged)."""
    n, d = actions.shape
    t_in = np.arange(n, dtype=np.float64) / upstream_hz
    t_out = np.arange(n_out, dtype=np.float64) / control_hz
    out = np.empty((n_out, d), np.float32)
    for j in range(d):
        out[:, j] = np.interp(t_out, t_in, actions[:, j])
    if hold_dims:
        idx = np.minimum(np.floor(t_out * upstream_hz + 1e-9).astype(int), n - 1)
        for j in hold_dims:
            out[:, j] = actions[idx, j]
    return out


def default_images(size: tuple[int, int] | None, names: tuple[Path, Path], frames: int = 1,
                   batch_dims: int = 0, wrist_required: bool = False) -> tuple[ImageField, ...]:
    """Our two cameras (agent view required, wrist optional) -> two upstream paths."""
    return (ImageField(IMAGE_KEYS[0], names[0], size, frames=frames, batch_dims=batch_dims),
            ImageField(IMAGE_KEYS[1], names[1], size, frames=frames, batch_dims=batch_dims,
                       required=wrist_required))


def list_backbones() -> str:
    """The text of ``dynamem serve --list``: every backbone name; for the remote adapters also the extra that
    installs their client, what they talk to, and their observation map. An adapter module lists itself in a
    module-level ``LISTING = {name: (extra, summary, ObsMap)}``."""
    import importlib

    from . import _LAZY, available_backbones

    lines: list[str] = []
    for name in available_backbones():
        listing = None
        module = _LAZY.get(name)
        if module is not None and module.rsplit(".", 1)[-1] in _LISTED_MODULES:
            try:
                listing = getattr(importlib.import_module(module), "LISTING", {}).get(name)
            except ImportError as exc:
                lines.append(f"{name}  (cannot import {module}: {exc})")
                continue
        if listing is None:
            lines.append(name)
            continue
        extra, summary, m = listing
        lines.append(f"{name}  [pip install 'dynamem[{extra}]']  {summary}")
        d = m.describe()
        for key in ("images", "state"):
            for item in d[key]:
                lines.append(f"    {key[:-1] if key == 'images' else key}: {item}")
        if d.get("prompt"):
            lines.append(f"    prompt: {d['prompt']}")
        for k, v in (d.get("constants") or {}).items():
            lines.append(f"    constant: {k} = {v!r}")
        lines.append(f"    chunk: {d['chunk']}")
    return "\n".join(lines)


_LISTED_MODULES = ("openpi_remote", "cosmos_http", "dreamzero_ws", "gr00t_zmq", "pi05")
