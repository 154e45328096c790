"""``pi05``: LeRobot's π0.5 (``PI05Policy`` / ``PI05Pytorch``, lerobot 0.4.4) in process, with DynaMem memory
tokens in its prefix.

    dynamem serve pi05 --arg checkpoint=lerobot/pi05_libero --arg device=cuda --memory dynamem

Observation map (ours -> LeRobot's batch, for the checkpoint's own pre-processor):

- ``observation/image`` (H, W, 3) uint8 -> the checkpoint's first camera feature, ``observation/wrist_image``
  (optional) -> its second (``--arg cameras=key1,key2`` names them instead); as (1, 3, H, W) float32 in [0, 1].
  LeRobot resizes with padding to its resolution; a declared camera we do not send is a masked empty camera;
- ``observation/state`` (n,) float32 -> ``observation.state`` (1, n) (LIBERO's 8-D eef position, axis-angle,
  gripper qpos, as ours); the pre-processor normalises, discretises and writes it into the prompt (π0.5);
- ``prompt`` -> ``task``, tokenised by the pre-processor (PaliGemma's tokenizer).

Out: the first ``chunk_len`` rows (default the checkpoint's ``n_action_steps``) of ``predict_action_chunk``, cut to
the checkpoint's action dimension (LIBERO: 7) and un-normalised by its post-processor: an (H, D) float32 chunk.

Memory (``spec.memory = "tokens"``, ``memory_token_dim`` = the PaliGemma width, 2048 for ``gemma_2b``): the
middleware's projector turns the bank into ``memory/tokens`` (S, D) + ``memory/mask`` (S,). The rows whose mask is
True are appended to the prefix that ``PI05Pytorch.embed_prefix`` builds, after the language block, with pad
mask 1 and attention mask 0: they are part of the bidirectional prefix (every prefix and suffix token sees them,
they see the whole prefix); ``sample_actions`` takes their position ids from the prefix pad mask (after the last
real language token) and ``denoise_step`` starts the suffix's positions after them. Masked rows are absent (the
memory contract of :mod:`dynamem.memory.projector`): an untrained projector's gate is closed, so every row is
masked, nothing is appended, and the actions are bit for bit those of the unwrapped policy under the same noise.
Appended zero tokens would not be inert (they take softmax weight and shift the suffix's positions).

Noise: flow matching starts from Gaussian noise; each request draws it from a generator seeded by (``seed``,
episode id, step) (:func:`request_noise`), so a retried or replayed request gets the same chunk.

Loading (:func:`from_pretrained`): ``PI05Policy.from_pretrained`` plus the checkpoint's saved pre/post-processors
(``make_pre_post_processors``). It needs the ``transformers`` branch of LeRobot's ``pi`` extra
(``fix/lerobot_openpi``, from git: ``PI05Pytorch`` refuses to build without ``transformers.models.siglip.check``),
checked before the 3B-parameter model is built, and the weights; neither is reachable here, so that path is not
run by the tests (docs/adapters.md, "pi05"). The tests wrap a real ``PI05Policy`` whose
PaliGemma-with-expert is a small stand-in (tests/adapters/pi05_stub.py).

Arguments: ``checkpoint`` (a directory or hub id, required), ``device`` (cpu), ``cameras`` (the checkpoint's
first two image features), ``chunk_len``, ``seed`` (0), ``num_steps`` (the checkpoint's denoising steps),
``threads`` (1; 0 = torch's default), ``memory`` (1; 0 serves the policy memory-unaware).
"""

from __future__ import annotations

import contextvars
import hashlib
import importlib.util
import logging
import types
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from dynamem.protocol import ActionChunk, ArraySpec, BadRequest, BasePolicy, EpisodeContext, PolicySpec

from . import flag_arg, register_backbone

__all__ = ["PI05Adapter", "from_pretrained", "import_pi05", "install_memory_injection", "request_noise"]

log = logging.getLogger(__name__)

INSTALL_HINT = ("install it next to torch 2.13 without dependency resolution: pip install --no-deps -r "
                "scripts/lerobot-nodeps.txt (a plain 'pip install lerobot' replaces torch with LeRobot's "
                "torch<2.11; docs/adapters.md, 'pi05')")

OURS_IMAGES = ("observation/image", "observation/wrist_image")

# the memory rows of the request being served, (B, k, D), read by the patched embed_prefix (per thread)
_MEMORY: contextvars.ContextVar[Any] = contextvars.ContextVar("dynamem_pi05_memory", default=None)


def _declare_torchvision_ops_if_missing() -> None:
    """LeRobot imports torchvision (``lerobot.datasets.utils``: ``transforms``). PyPI's torchvision wheels link the
    CUDA build of torch; beside the CPU torch 2.13 their compiled ops do not load, and ``import torchvision`` then
    fails on its unguarded fake registrations of ``torchvision::nms`` and ``::qnms`` ("operator torchvision::nms
    does not exist"). Declaring those two schemas (no kernels) lets its Python part import; π0.5 calls neither
    (calling one raises torch's "no kernel" error). Nothing is done where the ops load."""
    import sys

    import torch

    if "torchvision" in sys.modules:
        return
    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.submodule_search_locations is None:
        return
    import glob
    import os

    libs = [p for d in spec.submodule_search_locations for p in glob.glob(os.path.join(d, "_C*.so"))]
    try:
        if libs:
            torch.ops.load_library(libs[0])
            return
    except (OSError, RuntimeError) as exc:
        reason = str(exc).splitlines()[0]
    else:
        reason = "no compiled ops in the wheel"
    for op in ("nms", "qnms"):
        try:
            getattr(torch.ops.torchvision, op)
        except (AttributeError, RuntimeError):
            torch.library.define(f"torchvision::{op}",
                                 "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    log.warning("pi05: torchvision's compiled ops do not load beside this torch (%s); torchvision::nms/qnms are "
                "declared without kernels so that its Python part imports (pi05 uses neither)", reason)


def import_pi05() -> types.ModuleType:
    """``lerobot.policies.pi05.modeling_pi05``, or ``ValueError`` saying what to install."""
    if importlib.util.find_spec("lerobot") is None:
        raise ValueError(f"backbone 'pi05' needs LeRobot 0.4.4, which is not installed: {INSTALL_HINT}")
    _declare_torchvision_ops_if_missing()
    try:
        return importlib.import_module("lerobot.policies.pi05.modeling_pi05")
    except ImportError as exc:
        raise ValueError(f"backbone 'pi05': LeRobot is installed but its pi05 module does not import ({exc}); "
                         f"{INSTALL_HINT}") from None


def request_noise(seed: int, episode_id: str, step: int, shape: Sequence[int]):
    """The flow-matching start noise of one request: float32 N(0, 1) of ``shape`` from a torch generator seeded by
    (seed, episode id, step)."""
    import torch

    h = hashlib.blake2b(f"{int(seed)}\0{episode_id}\0{int(step)}".encode(), digest_size=8).digest()
    g = torch.Generator().manual_seed(int.from_bytes(h, "little") & ((1 << 63) - 1))
    return torch.randn(tuple(shape), generator=g, dtype=torch.float32)


def install_memory_injection(model) -> None:
    """Wrap ``model.embed_prefix`` (a ``PI05Pytorch``) so that the memory rows of the request being served follow
    the language block: embeddings appended, pad mask 1, attention mask 0 (the bidirectional prefix). With no rows
    (no memory, or every slot masked) the original method's result is returned untouched. Idempotent."""
    if getattr(model, "_dynamem_memory_injection", False):
        return
    import torch

    original = model.embed_prefix

    def embed_prefix(images, img_masks, tokens, masks):
        embs, pad_masks, att_masks = original(images, img_masks, tokens, masks)
        mem = _MEMORY.get()
        if mem is None:
            return embs, pad_masks, att_masks
        b, k = mem.shape[:2]
        if b != embs.shape[0] or mem.shape[2] != embs.shape[2]:
            raise BadRequest(f"memory/tokens are {k} x {mem.shape[2]} for a batch of {b}; this pi05's prefix is "
                             f"{embs.shape[0]} x {embs.shape[2]} wide (memory_token_dim)")
        embs = torch.cat([embs, mem.to(device=embs.device, dtype=embs.dtype)], dim=1)
        pad_masks = torch.cat([pad_masks, torch.ones(b, k, dtype=pad_masks.dtype, device=pad_masks.device)], dim=1)
        att_masks = torch.cat([att_masks, torch.zeros(b, k, dtype=att_masks.dtype, device=att_masks.device)], dim=1)
        return embs, pad_masks, att_masks

    model.embed_prefix = embed_prefix
    model._dynamem_memory_injection = True


class PI05Adapter(BasePolicy):
    """A LeRobot ``PI05Policy`` behind our observation map, with the memory injection installed on its model.

    ``preprocess`` / ``postprocess``: the checkpoint's pipelines (LeRobot's ``PolicyProcessorPipeline``: batch dict
    -> batch dict with ``observation.language.tokens`` / ``.attention_mask``; action tensor -> action tensor)."""

    def __init__(self, policy, preprocess: Callable[[dict], dict], postprocess: Callable[[Any], Any], *,
                 cameras: Sequence[str] | None = None, chunk_len: int | None = None, seed: int = 0,
                 num_steps: int | None = None, memory: bool = True, checkpoint: str = ""):
        import torch

        self._torch = torch
        self.policy, self.pre, self.post = policy, preprocess, postprocess
        cfg = policy.config
        self.cfg = cfg
        declared = list(cfg.image_features)
        self.cameras = list(cameras) if cameras else declared[:2]
        if not self.cameras or len(self.cameras) > 2 or any(c not in declared for c in self.cameras):
            raise ValueError(f"pi05 cameras {self.cameras}: name one or two of the checkpoint's image features "
                             f"{declared} (--arg cameras=KEY[,KEY]) for observation/image[, observation/wrist_image]")
        from lerobot.utils.constants import ACTION, OBS_STATE

        self.state_key = OBS_STATE
        feat = cfg.input_features.get(OBS_STATE)
        self.state_dim = int(feat.shape[0]) if feat is not None and feat.shape else None
        self.action_dim = int(cfg.output_features[ACTION].shape[0])
        self.chunk_len = int(chunk_len or cfg.n_action_steps)
        if not 1 <= self.chunk_len <= cfg.chunk_size:
            raise ValueError(f"pi05 chunk_len={self.chunk_len}: the checkpoint predicts {cfg.chunk_size} steps")
        self.seed, self.num_steps, self.use_memory = int(seed), num_steps, bool(memory)
        self.checkpoint = checkpoint
        self.model = policy.model
        install_memory_injection(self.model)
        with torch.no_grad():
            probe = self.model.paligemma_with_expert.embed_language_tokens(torch.zeros(1, 1, dtype=torch.long,
                                                                                      device=self._device()))
        self.token_dim = int(probe.shape[-1])
        observation = {OURS_IMAGES[0]: ArraySpec((None, None, 3), "uint8"),
                       "observation/state": ArraySpec((None,), "float32"),
                       "prompt": ArraySpec((), "str")}
        if len(self.cameras) == 2:
            observation[OURS_IMAGES[1]] = ArraySpec((None, None, 3), "uint8", required=False)
        self._spec = PolicySpec(observation=observation, action_dim=self.action_dim, chunk_len=self.chunk_len,
                                memory="tokens" if self.use_memory else None,
                                memory_token_dim=self.token_dim if self.use_memory else 0)

    def _device(self):
        return next(self.model.parameters()).device

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def describe(self) -> dict:
        return {"backbone": "pi05", "checkpoint": self.checkpoint, "cameras": self.cameras,
                "state_dim": self.state_dim, "chunk_size": self.cfg.chunk_size, "memory": self.use_memory,
                "memory_token_dim": self.token_dim, "device": str(self._device()), "seed": self.seed,
                "params": sum(p.numel() for p in self.model.parameters())}

    # ------------------------------------------------------------------ observation map

    def _memory_rows(self, obs: dict):
        """-> (k, D) float32 tensor of the unmasked memory rows (k may be 0), or None without memory."""
        if not self.use_memory or "memory/tokens" not in obs:
            return None
        tok = np.asarray(obs["memory/tokens"])
        mask = np.asarray(obs.get("memory/mask", np.ones(len(tok), np.bool_)))
        if tok.ndim != 2 or tok.shape[1] != self.token_dim or tok.dtype.kind != "f":
            raise BadRequest(f"memory/tokens is {tok.dtype}{tok.shape}; this pi05 takes float (S, {self.token_dim}) "
                             f"tokens (memory_token_dim; serve with --memory dynamem, which projects to it)")
        if mask.shape != (tok.shape[0],) or mask.dtype != np.bool_:
            raise BadRequest(f"memory/mask is {mask.dtype}{mask.shape}; it must be bool ({tok.shape[0]},), one per "
                             f"memory/tokens row")
        rows = tok[mask]
        if not np.isfinite(rows).all():
            raise BadRequest("memory/tokens has non-finite values in unmasked rows")
        return self._torch.tensor(rows, dtype=self._torch.float32)

    def _frame(self, obs: dict) -> dict:
        torch = self._torch
        self._spec.validate(obs)
        out: dict[str, Any] = {}
        for ours, key in zip(OURS_IMAGES, self.cameras, strict=False):
            if ours not in obs:
                continue
            img = np.asarray(obs[ours])
            if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 1:
                raise BadRequest(f"{ours} is {img.shape}; pi05 takes (H, W, 3) uint8 RGB")
            out[key] = torch.tensor(img).permute(2, 0, 1).float().div_(255.0)  # a copy: served arrays are read-only
        state = np.asarray(obs["observation/state"], np.float32).reshape(-1)
        if self.state_dim is not None and state.shape[0] != self.state_dim:
            raise BadRequest(f"observation/state has {state.shape[0]} values; this checkpoint's "
                             f"{self.state_key} has {self.state_dim}")
        if state.shape[0] > self.cfg.max_state_dim:
            raise BadRequest(f"observation/state has {state.shape[0]} values; pi05 pads to at most "
                             f"max_state_dim={self.cfg.max_state_dim}")
        if not np.isfinite(state).all():
            raise BadRequest("observation/state has non-finite values")
        out[self.state_key] = torch.from_numpy(state.copy())
        prompt = obs["prompt"]
        out["task"] = str(prompt.item() if isinstance(prompt, np.ndarray) else prompt)
        return out

    def lerobot_batch(self, frames: Sequence[dict]) -> dict:
        """Our mapped frames -> the pre-processed LeRobot batch (tokens, masks, normalised state, images)."""
        torch = self._torch
        batch: dict[str, Any] = {"task": [f["task"] for f in frames]}
        for key in frames[0]:  # act_batch groups requests by the keys they carry
            if key != "task":
                batch[key] = torch.stack([f[key] for f in frames])
        return self.pre(batch)

    # ------------------------------------------------------------------ acting

    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        return self.act_batch([obs], [ctx])[0]

    threads = 0  # torch CPU threads for each calling thread (make_pi05 sets its --arg threads; 0: torch's own)

    def act_batch(self, obs: Sequence[dict], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        from dynamem.memory.encoders import pin_torch_threads

        pin_torch_threads(self.threads)  # in the calling thread: the server's act threads did not build us
        frames = [self._frame(o) for o in obs]
        mems = [self._memory_rows(o) for o in obs]
        # one forward per group of requests with the same cameras and the same number of memory rows
        groups: dict[tuple, list[int]] = {}
        for i, (f, m) in enumerate(zip(frames, mems, strict=True)):
            groups.setdefault((tuple(sorted(k for k in f if k != "task")), 0 if m is None else len(m)), []).append(i)
        out: list[ActionChunk | None] = [None] * len(obs)
        for (_, k), idx in groups.items():
            noise = self._torch.cat([self.noise_for(ctxs[i]) for i in idx])
            mem = self._torch.stack([mems[i] for i in idx]) if k else None
            acts = self._run(self.lerobot_batch([frames[i] for i in idx]), noise, mem)
            for j, i in enumerate(idx):
                out[i] = ActionChunk(acts[j], {"pi05": {"memory_tokens": k}})
        return out  # type: ignore[return-value]

    def noise_for(self, ctx: EpisodeContext | None):
        """(1, chunk_size, max_action_dim) start noise of this request (:func:`request_noise`)."""
        eid, step = (ctx.episode_id, ctx.step) if ctx is not None else ("", -1)
        return request_noise(self.seed, eid, step, (1, self.cfg.chunk_size, self.cfg.max_action_dim))

    def _run(self, batch: dict, noise, mem) -> np.ndarray:
        torch = self._torch
        kw = {"noise": noise.to(self._device())}
        if self.num_steps:
            kw["num_steps"] = int(self.num_steps)
        token = _MEMORY.set(mem)
        try:
            with torch.inference_mode():
                chunk = self.policy.predict_action_chunk(batch, **kw)
                chunk = self.post(chunk)
        finally:
            _MEMORY.reset(token)
        a = chunk.float().cpu().numpy()[:, : self.chunk_len, : self.action_dim]
        return np.ascontiguousarray(a, np.float32)


def from_pretrained(checkpoint: str, device: str = "cpu", **kw: Any) -> PI05Adapter:
    """A LeRobot π0.5 checkpoint (a local directory with config.json, model.safetensors and the processors'
    files, or a hub id) -> :class:`PI05Adapter`. Needs LeRobot's ``transformers`` fork (see the module docstring)
    and the weights; not run by this repository's tests."""
    import os

    modeling = import_pi05()
    if os.path.isdir(checkpoint) and not os.path.isfile(os.path.join(checkpoint, "model.safetensors")):
        # LeRobot's from_pretrained prints and returns a randomly initialised model when the weights do not load
        raise ValueError(f"pi05 checkpoint {checkpoint} has no model.safetensors")
    from lerobot.policies.factory import make_pre_post_processors

    # PI05Pytorch checks for LeRobot's transformers fork only after building the 3B-parameter model: check first
    try:
        from transformers.models.siglip import check  # type: ignore[attr-defined]

        patched = bool(check.check_whether_transformers_replace_is_installed_correctly())
    except ImportError:
        patched = False
    if not patched:
        raise ValueError("pi05: LeRobot's PI05Pytorch needs the transformers branch its 'pi' extra names "
                         "(huggingface/transformers, fix/lerobot_openpi, with tokenizers 0.21; it reports itself in "
                         "transformers.models.siglip.check); this environment has a plain transformers or none. "
                         "That branch is not on PyPI: install it from git, --no-deps (docs/adapters.md, 'pi05')")
    try:
        policy = modeling.PI05Policy.from_pretrained(checkpoint)
    except (OSError, ValueError, KeyError) as exc:  # a missing/garbled config, an unreachable hub id
        raise ValueError(f"pi05: cannot load checkpoint {checkpoint!r}: {str(exc).splitlines()[0]}") from None
    policy.to(device).eval()
    pre, post = make_pre_post_processors(policy.config, checkpoint,
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return PI05Adapter(policy, pre, post, checkpoint=checkpoint, **kw)




@register_backbone("pi05")
def make_pi05(checkpoint: str = "", device: str = "cpu", cameras: str = "", chunk_len: int = 0, seed: int = 0,
              num_steps: int = 0, threads: int = 1, memory=True):
    if not checkpoint:
        raise ValueError("backbone 'pi05' needs --arg checkpoint=DIR_OR_HUB_ID (a LeRobot pi05 checkpoint, e.g. "
                         "lerobot/pi05_libero)")
    import_pi05()

    from dynamem.memory.encoders import pin_torch_threads

    pin_torch_threads(int(threads))
    cams = [c for c in str(cameras).split(",") if c] or None
    adapter = from_pretrained(str(checkpoint), str(device), cameras=cams, chunk_len=int(chunk_len) or None,
                              seed=int(seed), num_steps=int(num_steps) or None, memory=flag_arg(memory, "memory"))
    adapter.threads = int(threads)
    return adapter
