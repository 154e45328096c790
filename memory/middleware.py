"""DynaMem: memory as a BasePolicy wrapping a BasePolicy (DynaMem thesis, §4.6; docs/memory.md).

Per control step: run the R5* detector on proprioception, push the frame into the rolling buffer, at anchors (and
only there) encode the 17-frame causal window and write the latent into the bank. Every control step reaches the
memory: the steps a chunk broker executed from its buffered chunk arrive with the next act in ``ctx.observed``
(only the keys ``describe()["memory"]["step_keys"]`` names) and are consumed in order before the act's own step.
Per ``act``: attach the bank to the observation in the form the inner backbone's spec asks for, delegate::

    spec.memory == "tokens"   ->  memory/tokens (S, D) float32 + memory/mask (S,) bool   (zero-gated projector)
    spec.memory == "latents"  ->  memory/latents (S, *entry) float32 + memory/mask (S,) bool
                                  + memory/times (S,) float32 (control steps) + memory/bank_ids (S,) int16
                                  (every bank; built by dynamem.memory.reads.latents_obs, as training reads them)
    spec.memory is None       ->  nothing attached; the bank is still maintained (replay, inspection)

(``*entry`` is (16, H/8, W/8) for the latent banks and (D,) = (512,) for the slot memory, whose slots are vectors.)

The attached arrays are read-only and never change after they are served (a recorder or an async batcher may
keep the observation): the bank's read is copied once per bank version.

Steps (``ctx.step``, the control step index; ``strict_steps``): they must arrive in order; a retried request (its
step is the one just served) returns the same memory without advancing it, and observed steps the memory has
already consumed are skipped, so a retry never advances the memory twice.

Per-episode state (:class:`MemorySession`) lives in ``ctx.state["dynamem"]``: created by ``setup_episode(ctx)``
(episode begin), freed by ``release(ctx)`` (end or eviction). The encoder and projector are shared, frozen, and
used at batch size 1.

Zeroing (thesis §4.5): ``MemoryConfig.zero_memory`` (server-wide) or ``ctx.request_options["zero_memory"]``
(per request) attaches all-zero memory with an all-False mask; the detector, buffer and bank keep running, so the
rest of the pipeline is unchanged and the switch can be flipped mid-episode.

Replies carry ``info["memory"] = {"bank", "slots_used", "anchor", "anchor_steps", "last_anchor_step", "memory_ms",
"zeroed", "step", "writes", "observed"}`` (``anchor``: at the act's own step; ``anchor_steps``: every step of this
request, observed ones included, at which an anchor fired; ``observed``: how many observed steps it consumed);
with ``ctx.request_options["debug_memory"]`` also ``info["memory_state"]``: the bank's exact contents (numpy
arrays, :meth:`MemoryBank.state`) plus ``step``, to compare with the offline cache byte for byte.

Deferred writes (``defer_writes``, set by a policy server that calls :meth:`DynaMem.complete_writes` after it
has sent the replies): a write whose result no read of the same request needs is recorded (its window of frames
and step) instead of encoded, and encoded after the reply, off the act's latency. That is every write of a
request when the backbone reads no memory (``spec.memory is None``) and the request does not ask for
``debug_memory``; with a backbone that reads the memory, the act's read includes every write up to its own step,
so nothing is deferred. Invariant: the next ``act`` (any read) first completes the episode's pending writes, in
order, so the bank a read sees is the bank the offline cache holds at that step. Replies with deferred writes
report ``slots_used`` as of the completed writes and ``pending_writes``: how many were recorded.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Sequence

import numpy as np
from dynamem.protocol import ActionChunk, ArraySpec, BadRequest, BasePolicy, EpisodeContext, PolicySpec
from dynamem.protocol.policy import ObservedStep

from .anchors import AnchorDetector, is_write_step
from .banks import MemoryBank, MultiBank
from .config import MemoryConfig
from .reads import latents_obs
from .window import RollingFrameBuffer, SlidingWindowEncoder, latent_shape

__all__ = ["STATE_NAME", "DynaMem", "MemorySession", "write_anchor"]

STATE_NAME = "dynamem"


def write_anchor(encoder: SlidingWindowEncoder, bank: MemoryBank, window_frames: Sequence[np.ndarray],
                 step: int) -> np.ndarray:
    """THE write of both paths (online middleware and offline cache): encode the window, append to the bank."""
    latent = encoder.latent_at(window_frames)
    bank.write(latent, step)
    return latent


@functools.lru_cache(maxsize=32)
def _zero_tokens(slots: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Zeroed (or closed-gate) memory tokens and their all-False mask: read-only, one pair for every request."""
    tokens, mask = np.zeros((slots, dim), np.float32), np.zeros(slots, np.bool_)
    tokens.setflags(write=False)
    mask.setflags(write=False)
    return tokens, mask


class MemorySession:
    """One episode's memory state: detector, rolling frame buffer, bank (built at the first frame, when the image
    size is known), and the projected tokens cached per bank version."""

    __slots__ = (
        "bank",
        "buffer",
        "config",
        "detector",
        "encode_ms",
        "last_anchor",
        "pending",
        "t",
        "tokens",
        "tokens_version",
        "writes",
    )

    def __init__(self, config: MemoryConfig):
        self.config = config
        self.detector = AnchorDetector(config.anchors)
        self.buffer = RollingFrameBuffer(config.window)
        self.bank: MemoryBank | None = None
        self.t = -1
        self.writes = 0
        self.tokens: np.ndarray | None = None
        self.tokens_version = -1
        self.last_anchor = False
        self.encode_ms = 0.0
        self.pending: list[tuple[list[np.ndarray], int]] = []
        """Deferred writes, oldest first: (the window's frames, the anchor step)."""

    def nbytes(self) -> int:
        n = self.buffer.nbytes() + self.detector.nbytes() + 512
        if self.bank is not None:
            n += self.bank.nbytes()
        if self.tokens is not None:
            n += self.tokens.nbytes
        return n


class DynaMem(BasePolicy):
    """Memory middleware. ``inner``: any BasePolicy; ``config``: :class:`MemoryConfig`; ``encoder``: a
    :class:`SlidingWindowEncoder` or a bare VideoEncoder to share (default: built from ``config.encoder``)."""

    def __init__(self, inner: BasePolicy, config: MemoryConfig | None = None, encoder=None):
        self.inner = inner
        self.config = config or MemoryConfig()
        self.mode = inner.spec.memory
        if self.mode not in (None, "tokens", "latents"):
            raise ValueError(f"backbone spec.memory is {self.mode!r}; DynaMem knows 'tokens', 'latents' or None")
        if self.mode == "tokens" and inner.spec.memory_token_dim < 1:
            raise ValueError("a backbone with spec.memory='tokens' must declare memory_token_dim >= 1")
        if encoder is not None and not isinstance(encoder, SlidingWindowEncoder):
            encoder = SlidingWindowEncoder(encoder, self.config.window, self.config.encoder.threads)
        self._encoder = encoder
        self._projectors: dict[tuple, object] = {}
        self._lock = threading.Lock()
        self._local = EpisodeContext("local")
        self._spec = self._extend_spec(inner.spec)
        self.defer_writes = False
        """Record writes no read of the request needs and encode them in :meth:`complete_writes` (a server
        sets this when it calls ``complete_writes`` after each reply)."""

    # ----------------------------------------------------------------- contract
    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def _extend_spec(self, spec: PolicySpec) -> PolicySpec:
        c = self.config
        obs = dict(spec.observation)
        obs.setdefault(c.state_key, ArraySpec((None,), "float32"))
        obs.setdefault(c.prev_action_key, ArraySpec((None,), "float32"))
        obs.setdefault(c.image_key, ArraySpec((None, None, 3), "uint8"))
        return PolicySpec(observation=obs, action_dim=spec.action_dim, chunk_len=spec.chunk_len,
                          control_hz=spec.control_hz, memory=spec.memory, memory_token_dim=spec.memory_token_dim)

    @property
    def encoder(self) -> SlidingWindowEncoder:
        with self._lock:
            if self._encoder is None:
                self._encoder = SlidingWindowEncoder(self.config.encoder.build(), self.config.window,
                                                     self.config.encoder.threads)
            return self._encoder

    def setup_episode(self, ctx: EpisodeContext) -> None:
        self.inner.setup_episode(ctx)
        ctx.state[STATE_NAME] = MemorySession(self.config)

    def release(self, ctx: EpisodeContext) -> None:
        ctx.state.pop(STATE_NAME, None)
        self.inner.release(ctx)

    def act(self, obs, ctx: EpisodeContext | None = None) -> ActionChunk:
        ctx = ctx if ctx is not None else self._local
        obs2, info, dbg = self._prepare(obs, ctx)
        return self._finish(self.inner.act(obs2, ctx), info, dbg)

    def act_batch(self, obs, ctxs) -> list[ActionChunk]:
        ctxs = [c if c is not None else self._local for c in ctxs]
        prepared = [self._prepare(o, c) for o, c in zip(obs, ctxs)]
        chunks = self.inner.act_batch([p[0] for p in prepared], ctxs)
        return [self._finish(ch, info, dbg) for ch, (_, info, dbg) in zip(chunks, prepared)]

    def to(self, device: str) -> DynaMem:
        """Move a torch backbone (one with ``to``); the memory encoder's device is ``config.encoder.device``."""
        if hasattr(self.inner, "to"):
            self.inner.to(device)
        return self

    def eval(self) -> DynaMem:
        if hasattr(self.inner, "eval"):
            self.inner.eval()
        return self

    def train(self) -> DynaMem:
        if hasattr(self.inner, "train"):
            self.inner.train()
        return self

    @property
    def step_keys(self) -> tuple[str, ...]:
        """The observation keys the memory reads at every control step (what an observed step must carry)."""
        c = self.config
        return (c.image_key, c.state_key, c.prev_action_key)

    def describe(self) -> dict:
        d = dict(self.inner.describe())
        mem = self.config.to_dict()
        mem["mode"] = self.mode
        mem["step_keys"] = list(self.step_keys)
        mem["encoder_fingerprint"] = self.encoder.fingerprint
        d["memory"] = mem
        return d

    # ----------------------------------------------------------------- memory
    def session(self, ctx: EpisodeContext | None = None) -> MemorySession:
        ctx = ctx if ctx is not None else self._local
        sess = ctx.state.get(STATE_NAME)
        if sess is None:                       # a plain loop that never set up an episode: one implicit one
            sess = ctx.state[STATE_NAME] = MemorySession(self.config)
        return sess

    def _read_inputs(self, obs):
        c = self.config
        if not isinstance(obs, dict):
            raise BadRequest(f"'obs' must be a map of named arrays, got {type(obs).__name__}")
        for k in (c.state_key, c.prev_action_key, c.image_key):
            if k not in obs:
                raise BadRequest(f"DynaMem needs observation key {k!r} (proprio state, previously executed action "
                                 f"and agent-view image); got keys {sorted(obs)}")
        state = np.asarray(obs[c.state_key])
        prev = np.asarray(obs[c.prev_action_key])
        frame = obs[c.image_key]
        if state.ndim != 1 or state.size < 6 or state.dtype.kind != "f":
            raise BadRequest(f"{c.state_key!r} must be float (>= 6,) (eef pos 3 + axis-angle 3 + ...), got "
                             f"{state.dtype}{state.shape}")
        if prev.ndim != 1 or prev.size < 1 or prev.dtype.kind != "f":
            raise BadRequest(f"{c.prev_action_key!r} must be float (D,) with the gripper command last, got "
                             f"{prev.dtype}{prev.shape}")
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise BadRequest(f"{c.image_key!r} must be (H, W, 3) uint8")
        if frame.shape[0] % 8 or frame.shape[1] % 8:
            raise BadRequest(f"{c.image_key!r} is {frame.shape[0]}x{frame.shape[1]}; the memory encoder needs "
                             "sides that are multiples of 8 (e.g. 128x128 or 256x256)")
        s = state.tolist()
        if not all(np.isfinite(s[:6])):
            raise BadRequest(f"{c.state_key!r} has non-finite values")
        return s, float(prev[-1]), frame

    def complete_writes(self, ctxs) -> int:
        """Encode and append every deferred write of these episodes, in order (call it after the replies are
        sent, before the episode's next request is served). Returns how many writes it made."""
        n = 0
        for ctx in ctxs:
            sess = (ctx if ctx is not None else self._local).state.get(STATE_NAME)
            if sess is not None:
                n += self._flush(sess)
        return n

    def pending_writes(self, ctx: EpisodeContext | None) -> int:
        """How many deferred writes this episode holds (0: nothing for :meth:`complete_writes` to do)."""
        sess = (ctx if ctx is not None else self._local).state.get(STATE_NAME)
        return len(sess.pending) if sess is not None else 0

    def _flush(self, sess: MemorySession) -> int:
        n = 0
        while sess.pending:
            frames, step = sess.pending[0]
            t0 = time.perf_counter()
            write_anchor(self.encoder, sess.bank, frames, step)
            sess.encode_ms = (time.perf_counter() - t0) * 1e3
            sess.pending.pop(0)
            n += 1
        return n

    def _step(self, sess: MemorySession, inputs, defer: bool = False) -> bool:
        """Advance one control step (``inputs`` from :meth:`_read_inputs`). Returns whether an anchor fired (and
        the bank was written, or with ``defer`` the write recorded in ``sess.pending``)."""
        s, grip, frame = inputs
        if sess.bank is None:
            sess.bank = self.config.bank.build(latent_shape(frame.shape))
        try:
            sess.buffer.push(frame)
        except ValueError as exc:
            raise BadRequest(f"{self.config.image_key!r}: {exc}") from None
        anchor = sess.detector.step(s[0], s[1], s[2], s[3], s[4], s[5], grip)
        sess.t += 1
        write = is_write_step(sess.t, anchor, sess.bank.initial_write)
        if write and defer:
            sess.pending.append((sess.buffer.window_frames(), sess.t))
            sess.writes += 1
        elif write:                             # the only place the encoder runs (and _flush, deferred)
            t0 = time.perf_counter()
            write_anchor(self.encoder, sess.bank, sess.buffer.window_frames(), sess.t)
            sess.encode_ms = (time.perf_counter() - t0) * 1e3
            sess.writes += 1
        sess.last_anchor = anchor
        return anchor

    def _advance(self, sess: MemorySession, obs, ctx: EpisodeContext,
                 defer: bool = False) -> tuple[bool, list[int], int]:
        """Consume ``ctx.observed`` then the act's own step (writes deferred with ``defer``). Returns (anchor at
        the act's step, the steps of this request at which an anchor fired, how many observed steps were
        consumed)."""
        self._flush(sess)                      # a read sees every earlier write
        step = ctx.step if ctx.step is not None else -1
        observed: Sequence[ObservedStep] = ctx.observed or ()
        if step >= 0 and step == sess.t:
            return sess.last_anchor, [], 0     # a retry of the step just served: same memory, no advance
        if step >= 0:
            for i, o in enumerate(observed):
                if o.step != step - len(observed) + i:
                    raise BadRequest(f"observed steps must be consecutive and end at the act's step - 1 "
                                     f"({step - 1}); got {[int(x.step) for x in observed]}")
            first = observed[0].step if observed else step
            if self.config.strict_steps and (step < sess.t or first > sess.t + 1):
                raise BadRequest(f"act step {step} (observed from {first}) for episode {ctx.episode_id!r}, but its "
                                 f"memory is at step {sess.t}: steps must arrive in order (next is {sess.t + 1}); "
                                 "send every executed step, or reset(begin) to restart an episode")
            observed = [o for o in observed if o.step > sess.t]   # a retry skips what was consumed
        # read (and so validate) every input before the first one changes the memory
        pending = [self._read_inputs(o.obs) for o in observed] + [self._read_inputs(obs)]
        shape0 = sess.buffer.frame_shape or pending[0][2].shape
        for _, _, f in pending:
            if f.shape != shape0:
                raise BadRequest(f"{self.config.image_key!r}: frame size changed within an episode: {f.shape} "
                                 f"after {shape0}")
        fired = []
        anchor = False
        for inputs in pending:
            anchor = self._step(sess, inputs, defer)
            if anchor:
                fired.append(int(sess.t))
        return anchor, fired, len(observed)

    def _prepare(self, obs, ctx: EpisodeContext):
        t0 = time.perf_counter()
        sess = self.session(ctx)
        opts = ctx.request_options or {}
        debug = bool(opts.get("debug_memory", False))
        defer = self.defer_writes and self.mode is None and not debug
        anchor, fired, n_observed = self._advance(sess, obs, ctx, defer)
        zeroed = bool(self.config.zero_memory or opts.get("zero_memory", False))
        read = sess.bank.read()
        obs2 = obs
        if self.mode == "tokens":
            obs2 = dict(obs)
            projector = None if zeroed else self._projector(sess.bank)
            if projector is None or not projector.open:      # zeroed, or a closed (untrained) gate: no memory
                obs2["memory/tokens"], obs2["memory/mask"] = _zero_tokens(sess.bank.slots,
                                                                          self.inner.spec.memory_token_dim)
            else:
                if sess.tokens_version != sess.bank.version:
                    sess.tokens = projector.project(read)
                    sess.tokens.setflags(write=False)
                    sess.tokens_version = sess.bank.version
                obs2["memory/tokens"] = sess.tokens
                obs2["memory/mask"] = read.mask
        elif self.mode == "latents":
            obs2 = dict(obs)
            obs2.update(latents_obs(read, zeroed))
        info = {"bank": sess.bank.kind, "slots_used": int(read.used), "anchor": bool(anchor),
                "anchor_steps": fired, "last_anchor_step": int(sess.detector.last_anchor_step),
                "step": int(sess.t), "writes": int(sess.writes), "zeroed": zeroed, "observed": n_observed,
                "memory_ms": (time.perf_counter() - t0) * 1e3}
        if defer:
            info["pending_writes"] = len(sess.pending)
        dbg = None
        if debug:
            dbg = sess.bank.state()
            dbg["step"] = np.array(sess.t, dtype=np.int64)
        return obs2, info, dbg

    def _projector(self, bank: MemoryBank):
        from .projector import MemoryProjector

        in_dim = int(np.prod(bank.read_entry_shape))
        n_banks = bank.n_banks if isinstance(bank, MultiBank) else 1
        key = (in_dim, n_banks)
        with self._lock:
            p = self._projectors.get(key)
            if p is None:
                p = MemoryProjector(in_dim, self.inner.spec.memory_token_dim, n_banks=n_banks,
                                    rope=self.config.rope).eval().requires_grad_(False)
                if self.config.projector_path:
                    p.load_npz(self.config.projector_path)
                self._projectors[key] = p
            return p

    @staticmethod
    def _finish(chunk: ActionChunk, info: dict, dbg) -> ActionChunk:
        chunk.info = dict(chunk.info)
        chunk.info["memory"] = info
        if dbg is not None:
            chunk.info["memory_state"] = dbg
        return chunk
