"""The memvla policy network: a small multi-task torch policy that reads its DynaMem bank.

Per control step it sees the agent-view image (uint8 HWC), the proprio ``observation/state`` and the ``prompt``,
and the bank as the middleware hands a ``latents`` backbone: ``memory/latents`` (S, 16, H/8, W/8),
``memory/mask`` (S,) and ``memory/times`` (S,) (control steps, every bank kind). It returns an (H, 7) action chunk.

Architecture::

    image   -> 4 strided convs -> 4x4 avg pool -> linear ─┐
    state   -> normalise -> linear                         ├─ sum -> LayerNorm -> 2 residual MLP blocks -> h
    prompt  -> vocabulary id -> embedding ─────────────────┘
    bank    -> per-slot conv encoder + slot-position (+ time) embedding -> 1 masked self-attention block -> M
    r       =  masked cross-attention(query = W h, keys/values = M)            (memory readout)
    h'      =  h + tanh(gate) * W_o r   where some slot is valid,   h' = h   where none is
    actions =  MLP(h') -> (H, 7), de-normalised with the training set's statistics

    inject="decision" (the memory never reaches h):
    s       =  masked attention(query = learned + prompt embedding, keys/values = M) + count embedding
    z       =  [softmax(task_head(s)), softmax(stage_head(s))], detached (trained by the label losses only)
    actions =  MLP(h) + tanh(res_gate) * res_head([h detached, z])   where some slot is valid

    inject="belief" (the committed checkpoints; docs/memvla.md):
    s       =  the same heads' summary (+ an MLP of the current scene vector and proprio with head_scene)
    b       =  one-hot(argmax task head) ++ one-hot(argmax stage head)    (labels' one-hot in training, per sample)
    x'      =  x + tanh(gate_scale * gate) * W_b b   added to the trunk's input sum x, where some slot is valid

The memory path is exactly inert until trained: ``gate`` starts at zero, so ``tanh(gate) * x == 0`` and
``h' == h`` bit for bit (``W_o`` is a normal init so that the gate receives gradient). Masked slots are excluded
from both attentions with -inf scores, and a bank with no valid slot (empty, or zeroed by the middleware) skips
the memory path through ``torch.where``: an all-masked bank gives the memory-free output exactly, with no NaN.

Output (``action_head``): ``"regression"`` (the default and every committed checkpoint): one forward pass,
``MLP(h')`` -> (H, 7), trained with L1 on normalised actions. ``"flow"``: flow matching in the style of pi0, on the
same features ``h'``. A velocity MLP ``v(x, t | h')`` reads the noisy chunk ``x`` and the time ``t``; training
draws ``x_t = (1 - t) e + t a`` (``e`` Gaussian, ``a`` the normalised expert chunk, ``t`` drawn toward the noisy
end as pi0 does: ``t = 0.999 (1 - U^(2/3))``, that is Beta(1.5, 1) on ``1 - t / 0.999``) and regresses
``v`` onto ``a - e`` (MSE). Inference integrates ``dx/dt = v`` from ``t = 0`` to 1 in ``flow_steps`` Euler
steps, starting from the noise's mean (zero: temperature 0). Every row starts from the same point, so the served
chunk is a deterministic function of the observation and the bank, independent of the batch it is computed in,
and served == in-process bit for bit holds for both heads. The model card measures one against the other
(docs/memvla.md, "Flow matching against chunked regression").

Auxiliary heads on the readout ``r`` (the memory path only, so they train the memory encoder even while the gate
is near zero): ``progress`` (task-progress bins, stage-completion ratio, cross-entropy) and ``past`` (the H
actions before the current step, Past-Token Prediction, L1).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["ACTION_HEADS", "INJECTIONS", "MemVLAConfig", "MemVLANet", "prepare_batch"]

INJECTIONS = ("trunk", "decision", "belief")
ACTION_HEADS = ("regression", "flow")
FLOW_T_MAX = 0.999       # pi0's s: the latest time drawn in training

IMAGE_KEY = "observation/image"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
PREV_ACTION_KEY = "observation/prev_action"


@dataclass(frozen=True)
class MemVLAConfig:
    """Everything that fixes the network's tensors (stored in the checkpoint's metadata as JSON).

    ``prompts``: the prompt vocabulary (one learned embedding each; an unknown prompt is refused);
    ``state_dim``/``action_dim``/``chunk_len``; ``dim``: width; ``max_slots``: most memory slots read;
    ``entry_channels``: latent channels per slot (16 for the DynaMem encoders); ``heads``: attention heads;
    ``progress_bins``: classes of the progress head; ``use_times``: add a time embedding when the read has
    ``memory/times`` (control steps; every bank kind attaches them); ``scene_keys``: the scene-vector layout
    (:mod:`dynamem.memvla.scene`; empty = no scene input); ``image_size``: the image is average-pooled down to
    this side inside the network (0 = as given); ``mem_pool``: each memory latent is average-pooled to
    ``mem_pool`` x ``mem_pool`` before its MLP encoder; ``trunk_blocks``: residual MLP blocks of the trunk; ``prev_action``: also read ``observation/prev_action`` (the
    previously executed action, part of every observation: it tells a rising arm from a descending one at the
    same pose, which the state alone cannot). ``action_head``: ``"regression"`` or ``"flow"`` (flow matching,
    integrated in ``flow_steps`` Euler steps; the module docstring gives both).

    ``inject``: where the memory enters. ``"trunk"``: the readout is added to the trunk features ``h`` (gated).
    ``"decision"``: the memory never touches ``h``; a learned query (plus the prompt embedding) reads the memory
    tokens into a summary ``s`` whose two heads predict the task's hidden variable (``task_classes``: the
    episode's instruction, stage-name list and the task's ``hidden_variant``, e.g. which drawer or which mat;
    ``task_variants`` lists them in class order) and the stages completed so far (``stage_classes``). Their
    softmaxes, detached, form the decision vector ``z``; a small head maps (``h`` detached, ``z``) to an action
    residual, added through a zero-initialised gate: ``actions = head(h) + tanh(res_gate) * res_head(h, z)``. The
    action loss cannot push episode identity through ``z`` (it is detached); only the labels shape it.
    ``"belief"``: the same two memory heads, but their decision enters the whole trunk: ``b`` = the one-hot of
    (argmax task head, argmax stage head) is embedded and added to the trunk's input sum through the
    zero-initialised gate, ``x' = x + tanh(gate_scale * gate) * W_b b`` (``x' == x`` bit for bit while ``gate == 0``,
    and where no slot is valid; ``gate_scale`` > 1 opens the gate sooner). ``head_scene``: the heads also read
    the current scene vector and proprio (what the cameras show now), which tells a press in progress from one
    done; ``head_prev_action``: they read ``observation/prev_action`` too, which tells the gripper rising from a
    press just made from the gripper coming down to make it (the bank is not written in between). In training the
    trunk is fed the labels' one-hot (or, per sample, the heads' own decision),
    so the motor path learns to follow a belief that carries only the hidden variable and the stages done; the
    memory encoder and heads are trained by the label losses alone (no action gradient reaches them)."""

    prompts: tuple[str, ...] = ()
    state_dim: int = 8
    action_dim: int = 7
    chunk_len: int = 10
    dim: int = 128
    max_slots: int = 96
    entry_channels: int = 16
    heads: int = 4
    progress_bins: int = 10
    use_times: bool = True
    scene_keys: tuple[tuple[str, int], ...] = ()
    image_size: int = 32
    mem_pool: int = 4
    trunk_blocks: int = 3
    prev_action: bool = True
    inject: str = "trunk"
    task_classes: int = 0
    stage_classes: int = 0
    task_variants: tuple[str, ...] = ()
    head_scene: bool = False
    gate_scale: float = 1.0
    head_prev_action: bool = False
    entry_ndim: int = 3
    action_head: str = "regression"
    flow_steps: int = 10

    def __post_init__(self):
        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {self.flow_steps}")
        if self.action_head == "flow" and self.inject == "decision":
            raise ValueError("action_head='flow' trains the velocity on the trunk features alone, so inject='decision' "
                             "(an action residual added after the head) would never be trained; use inject='belief' "
                             "or 'trunk'")
        if self.entry_ndim not in (1, 3):
            raise ValueError(f"entry_ndim must be 3 (latents (C, h, w)) or 1 (vectors (D,), the slot memory's "
                             f"reads), got {self.entry_ndim}")
        if self.inject not in INJECTIONS:
            raise ValueError(f"inject must be one of {INJECTIONS}, got {self.inject!r}")
        if self.head_scene and (self.inject != "belief" or not self.scene_keys):
            raise ValueError("head_scene needs inject='belief' and a scene vector (scene_keys)")
        if self.head_prev_action and not (self.head_scene and self.prev_action):
            raise ValueError("head_prev_action needs head_scene and prev_action (the heads read the previous action "
                             "beside the scene vector and proprio)")
        if self.inject in ("decision", "belief") and (self.task_classes < 1 or self.stage_classes < 1):
            raise ValueError(f"inject={self.inject!r} needs task_classes >= 1 and stage_classes >= 1 (the labels its "
                             "decision vector is trained on)")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be a multiple of heads {self.heads}")
        if len(set(self.prompts)) != len(self.prompts):
            raise ValueError("prompts must be distinct")

    def to_json(self) -> str:
        d = asdict(self)
        d["prompts"] = list(self.prompts)
        d["scene_keys"] = [list(p) for p in self.scene_keys]
        d["task_variants"] = list(self.task_variants)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> MemVLAConfig:
        d = json.loads(text)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"memvla config: unknown key(s) {unknown}; known: {sorted(known)}")
        d["prompts"] = tuple(d.get("prompts", ()))
        d["scene_keys"] = tuple((str(k), int(n)) for k, n in d.get("scene_keys", ()))
        d["task_variants"] = tuple(d.get("task_variants", ()))
        return cls(**d)

    @property
    def scene_dim(self) -> int:
        from .scene import scene_dim

        return scene_dim(self.scene_keys)

    @property
    def entry_features(self) -> int:
        if self.entry_ndim == 1:
            return self.entry_channels
        return self.entry_channels * self.mem_pool * self.mem_pool


def _conv(cin: int, cout: int, k: int = 3, s: int = 2) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2), nn.GroupNorm(8, cout), nn.GELU())


class _Block(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.fc1, self.fc2 = nn.Linear(d, 4 * d), nn.Linear(4 * d, d)

    def forward(self, x):
        return x + self.fc2(F.gelu(self.fc1(self.norm(x))))


class _Attention(nn.Module):
    """Plain multi-head attention with a key mask (explicit ops: the same kernels in training and serving)."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.h = heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def forward(self, xq, xkv, key_mask):
        B, Lq, D = xq.shape
        Lk, hd = xkv.shape[1], D // self.h
        q = self.q(xq).view(B, Lq, self.h, hd).transpose(1, 2)
        k = self.k(xkv).view(B, Lk, self.h, hd).transpose(1, 2)
        v = self.v(xkv).view(B, Lk, self.h, hd).transpose(1, 2)
        s = (q @ k.transpose(-1, -2)) / math.sqrt(hd)
        s = s.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        y = torch.softmax(s, dim=-1) @ v
        return self.o(y.transpose(1, 2).reshape(B, Lq, D))


class MemVLANet(nn.Module):
    def __init__(self, cfg: MemVLAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.img = nn.Sequential(_conv(3, 32, 5), _conv(32, 64), _conv(64, 64), _conv(64, 64),
                                 nn.AdaptiveAvgPool2d(4), nn.Flatten(), nn.Linear(64 * 16, d))
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.scene_in = nn.Linear(cfg.scene_dim, d) if cfg.scene_dim else None
        self.prev_in = nn.Linear(cfg.action_dim, d) if cfg.prev_action else None
        self.prompt_emb = nn.Embedding(max(1, len(cfg.prompts)), d)
        self.trunk_norm = nn.LayerNorm(d)
        self.trunk = nn.Sequential(*(_Block(d) for _ in range(cfg.trunk_blocks)))
        # memory path: each latent is average-pooled (a fixed op) to mem_pool^2 cells, then an MLP
        self.mem_enc = nn.Sequential(nn.Linear(cfg.entry_features, d), nn.GELU(), nn.Linear(d, d))
        self.count_emb = nn.Embedding(cfg.max_slots + 1, d)
        self.slot_pos = nn.Parameter(torch.randn(cfg.max_slots, d) * 0.02)
        self.time_in = nn.Linear(16, d)
        self.mem_norm1, self.mem_norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.mem_self = _Attention(d, cfg.heads)
        self.mem_mlp = _Block(d)
        self.read_norm = nn.LayerNorm(d)
        self.read_attn = _Attention(d, cfg.heads)
        self.read_out = nn.Linear(d, d)
        self.gate = nn.Parameter(torch.zeros(d))
        # heads
        if cfg.action_head == "flow":
            self.head: nn.Module = _FlowHead(d, cfg.chunk_len * cfg.action_dim)
        else:
            self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * d), nn.GELU(),
                                      nn.Linear(2 * d, cfg.chunk_len * cfg.action_dim))
        self.progress_head = nn.Linear(d, cfg.progress_bins)
        self.past_head = nn.Linear(d, cfg.chunk_len * cfg.action_dim)
        if cfg.inject in ("decision", "belief"):    # the memory heads (created in this order: same init as before)
            self.dec_query = nn.Parameter(torch.randn(d) * 0.02)
            self.dec_attn = _Attention(d, cfg.heads)
            self.task_head = nn.Linear(d, cfg.task_classes)
            self.stage_head = nn.Linear(d, cfg.stage_classes)
        zdim = cfg.task_classes + cfg.stage_classes
        if cfg.inject == "belief":
            self.belief_in = nn.Linear(zdim, d, bias=False)
            if cfg.head_scene:     # the heads also see what the cameras show now (scene vector + proprio)
                now_in = cfg.scene_dim + cfg.state_dim + (cfg.action_dim if cfg.head_prev_action else 0)
                self.head_now = nn.Sequential(nn.Linear(now_in, d), nn.GELU(), nn.Linear(d, d))
        if cfg.inject == "decision":
            self.res_head = nn.Sequential(nn.LayerNorm(d + zdim), nn.Linear(d + zdim, 2 * d), nn.GELU(),
                                          nn.Linear(2 * d, cfg.chunk_len * cfg.action_dim))
            self.res_gate = nn.Parameter(torch.zeros(cfg.chunk_len * cfg.action_dim))
        # data statistics (set by training, saved with the weights)
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        self.register_buffer("entry_mean", torch.zeros(cfg.entry_features))
        self.register_buffer("entry_std", torch.ones(cfg.entry_features))
        if cfg.scene_dim:
            self.register_buffer("scene_mean", torch.zeros(cfg.scene_dim))
            self.register_buffer("scene_std", torch.ones(cfg.scene_dim))

    # ------------------------------------------------------------------ parts
    def prep_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, 3, h, w) float in [0, 1], average-pooled to ``cfg.image_size`` (a fixed op:
        training may run it once per frame, the served path runs it per request; the same op either way)."""
        x = image.permute(0, 3, 1, 2).float() / 255.0
        side = self.cfg.image_size
        if side and x.shape[-1] > side and x.shape[-1] % side == 0 and x.shape[-2] % side == 0:
            x = F.avg_pool2d(x, x.shape[-1] // side)
        return x.contiguous()      # one memory layout for the convs, whichever path made x

    def trunk_features(self, image: torch.Tensor | None, state: torch.Tensor, prompt: torch.Tensor,
                       scene: torch.Tensor | None = None, image_prepped: torch.Tensor | None = None,
                       prev_action: torch.Tensor | None = None,
                       extra=None) -> torch.Tensor:
        """image (B, H, W, 3) uint8 (or ``image_prepped`` from :meth:`prep_image`), state (B, Ds) float32,
        prompt (B,) int64, scene (B, Dc) -> h (B, D). ``extra``: a function applied to the input sum before the
        trunk's norm (``inject='belief'`` adds the gated belief there)."""
        x = self.prep_image(image) if image_prepped is None else image_prepped
        s = (state - self.state_mean) / self.state_std
        h = self.img(x) + self.state_in(s) + self.prompt_emb(prompt)
        if self.scene_in is not None:
            if scene is None:
                raise ValueError("this memvla model reads a scene vector; the batch has none")
            h = h + self.scene_in((scene - self.scene_mean) / self.scene_std)
        if self.prev_in is not None:
            if prev_action is None:
                raise ValueError("this memvla model reads observation/prev_action; the batch has none")
            h = h + self.prev_in((prev_action - self.action_mean) / self.action_std)
        if extra is not None:
            h = extra(h)
        return self.trunk(self.trunk_norm(h))

    def pool_entries(self, latents: torch.Tensor) -> torch.Tensor:
        """(..., C, h, w) latents -> (..., C * p * p) pooled features (fixed, no weights: training may pool each
        distinct bank entry once and gather, the served path pools what it gets; the same op either way).
        Vector entries (``entry_ndim`` 1: the slot memory's (D,) slots) are features already: returned as float."""
        if self.cfg.entry_ndim == 1:
            return latents.float()
        lead = latents.shape[:-3]
        x = latents.reshape(-1, *latents.shape[-3:]).float()
        p = F.adaptive_avg_pool2d(x, self.cfg.mem_pool)
        return p.reshape(*lead, -1)

    def memory_readout(self, h: torch.Tensor, latents: torch.Tensor | None, mask: torch.Tensor,
                       times: torch.Tensor | None = None,
                       pooled: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (readout r (B, D), any_valid (B,) bool). Rows without a valid slot give r computed over slot 0
        (finite, never used for actions: the caller selects h for them). ``pooled`` (B, S, F): the entries
        already through :meth:`pool_entries` (then ``latents`` may be None)."""
        m, safe, any_valid = self.memory_tokens(latents, mask, times, pooled)
        r = self.read_attn(self.read_norm(h)[:, None, :], self.mem_norm2(m), safe)[:, 0]
        r = r + self.count_emb(mask.sum(dim=1).clamp(max=self.cfg.max_slots))   # how many entries: counting tasks
        return r, any_valid

    def memory_tokens(self, latents: torch.Tensor | None, mask: torch.Tensor, times: torch.Tensor | None = None,
                      pooled: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (memory tokens M (B, S, D), the attendable-slot mask (B, S), any_valid (B,))."""
        B, S = mask.shape
        if S > self.cfg.max_slots:
            raise ValueError(f"the bank has {S} slots; this model reads at most {self.cfg.max_slots}")
        any_valid = mask.any(dim=1)
        safe = mask.clone()
        safe[:, 0] |= ~any_valid
        # only slots that can be attended to are encoded (masked ones never reach the output): the encoder's
        # cost follows the bank's fill, not its capacity
        if pooled is None:
            pooled = self.pool_entries(latents)
        flat = pooled.reshape(B * S, -1)
        live = torch.nonzero(safe.reshape(-1), as_tuple=True)[0]
        enc = self.mem_enc((flat[live] - self.entry_mean) / self.entry_std)
        m = torch.zeros(B * S, enc.shape[1], dtype=enc.dtype, device=enc.device).index_copy(0, live, enc)
        m = m.view(B, S, -1) + self.slot_pos[:S][None]
        if times is not None and self.cfg.use_times:
            m = m + self.time_in(_time_features(times))
        m = m + self.mem_self(self.mem_norm1(m), self.mem_norm1(m), safe)
        mf = m.reshape(B * S, -1)       # the MLP on live slots only (the others are never read)
        m = mf.index_copy(0, live, self.mem_mlp(mf[live])).view(B, S, -1)
        return m, safe, any_valid

    def decision(self, prompt: torch.Tensor, latents: torch.Tensor | None, mask: torch.Tensor,
                 times: torch.Tensor | None = None, pooled: torch.Tensor | None = None,
                 scene: torch.Tensor | None = None, state: torch.Tensor | None = None,
                 prev_action: torch.Tensor | None = None):
        """``inject='decision'``/``'belief'``: -> (task logits, stage logits, any_valid), from the memory tokens and
        the prompt (and, with ``head_scene``, the current scene vector and proprio, with ``head_prev_action`` the
        previous action; never the frame)."""
        m, safe, any_valid = self.memory_tokens(latents, mask, times, pooled)
        q = self.dec_query + self.prompt_emb(prompt).detach()
        now = None
        if self.cfg.head_scene:
            if scene is None or state is None:
                raise ValueError("this memvla model's memory heads read the scene vector and the state; give both")
            parts = [(scene - self.scene_mean) / self.scene_std, (state - self.state_mean) / self.state_std]
            if self.cfg.head_prev_action:
                if prev_action is None:
                    raise ValueError("this memvla model's memory heads read observation/prev_action; give it")
                parts.append((prev_action - self.action_mean) / self.action_std)
            now = self.head_now(torch.cat(parts, -1))
            q = q + now
        s = self.dec_attn(q[:, None, :], self.mem_norm2(m), safe)[:, 0]
        s = s + self.count_emb(mask.sum(dim=1).clamp(max=self.cfg.max_slots))
        if now is not None:
            s = s + now
        return self.task_head(s), self.stage_head(s), any_valid

    def belief(self, task_logits: torch.Tensor, stage_logits: torch.Tensor) -> torch.Tensor:
        """The heads' decision as the trunk reads it: one-hot(argmax task) ++ one-hot(argmax stage) (B, T + S)."""
        return torch.cat([F.one_hot(task_logits.argmax(-1), self.cfg.task_classes),
                          F.one_hot(stage_logits.argmax(-1), self.cfg.stage_classes)], -1).float()

    def forward(self, image, state, prompt, latents=None, mask=None, times=None, scene=None,
                pooled=None, image_prepped=None, prev_action=None,
                belief=None, belief_use=None, integrate: bool = True) -> dict[str, torch.Tensor]:
        """-> {"actions" (B, H, A) de-normalised, "actions_norm", and with memory "progress_logits", "past"}.

        ``latents=None`` and ``pooled=None``: the model with its memory path removed. ``inject='belief'`` only
        (training): ``belief`` (B, T + S) is fed to the trunk instead of the heads' decision in the rows where
        ``belief_use`` (B,) bool is True (all rows when ``belief_use`` is None). ``integrate=False`` (training, flow
        head only): leave out "actions" and "actions_norm", whose Euler integration only feeds a logged L1; the
        flow loss reads "features"."""
        cfg = self.cfg
        out: dict[str, torch.Tensor] = {}
        if cfg.inject == "belief":
            extra = None
            if latents is not None or pooled is not None:
                task_logits, stage_logits, any_valid = self.decision(prompt, latents, mask, times, pooled,
                                                                     scene, state, prev_action)
                b = self.belief(task_logits, stage_logits)
                if belief is not None:
                    b = belief if belief_use is None else torch.where(belief_use[:, None], belief, b)
                delta = torch.tanh(self.cfg.gate_scale * self.gate) * self.belief_in(b)

                def extra(x, delta=delta, any_valid=any_valid):
                    return torch.where(any_valid[:, None], x + delta, x)
                out["task_logits"], out["stage_logits"], out["memory_valid"] = task_logits, stage_logits, any_valid
            h = self.trunk_features(image, state, prompt, scene, image_prepped, prev_action, extra)
            out["features"] = h
            if integrate or cfg.action_head != "flow":
                a = self.actions_from(h)
                out["actions_norm"] = a
                out["actions"] = a * self.action_std + self.action_mean
            return out
        h = self.trunk_features(image, state, prompt, scene, image_prepped, prev_action)
        if cfg.inject == "decision":
            out["features"] = h
            a = self.actions_from(h)
            if latents is not None or pooled is not None:
                task_logits, stage_logits, any_valid = self.decision(prompt, latents, mask, times, pooled)
                z = torch.cat([torch.softmax(task_logits, -1), torch.softmax(stage_logits, -1)], -1).detach()
                res = self.res_head(torch.cat([h.detach(), z], -1))
                delta = (torch.tanh(self.res_gate) * res).view(-1, cfg.chunk_len, cfg.action_dim)
                a = torch.where(any_valid[:, None, None], a + delta, a)
                out["task_logits"], out["stage_logits"], out["memory_valid"] = task_logits, stage_logits, any_valid
            out["actions_norm"] = a
            out["actions"] = a * self.action_std + self.action_mean
            return out
        if latents is not None or pooled is not None:
            r, any_valid = self.memory_readout(h, latents, mask, times, pooled)
            delta = torch.tanh(self.gate) * self.read_out(r)
            h = torch.where(any_valid[:, None], h + delta, h)
            out["progress_logits"] = self.progress_head(r)
            out["past"] = self.past_head(r).view(-1, cfg.chunk_len, cfg.action_dim)
            out["memory_valid"] = any_valid
        out["features"] = h
        if integrate or cfg.action_head != "flow":
            a = self.actions_from(h)
            out["actions_norm"] = a
            out["actions"] = a * self.action_std + self.action_mean
        return out

    def actions_from(self, h: torch.Tensor) -> torch.Tensor:
        """The normalised action chunk (B, H, A) from the trunk features ``h`` (B, d): one pass of the regression
        head, or the flow head's Euler integration from zero (no gradient: the flow head trains through
        :meth:`flow_loss`)."""
        cfg = self.cfg
        if cfg.action_head == "regression":
            return self.head(h).view(-1, cfg.chunk_len, cfg.action_dim)
        with torch.no_grad():
            x = h.new_zeros(h.shape[0], cfg.chunk_len * cfg.action_dim)
            dt = 1.0 / cfg.flow_steps
            for k in range(cfg.flow_steps):
                x = x + dt * self.head(h, x, h.new_full((h.shape[0],), k * dt))
        return x.view(-1, cfg.chunk_len, cfg.action_dim)

    def flow_loss(self, h: torch.Tensor, target: torch.Tensor, gen: torch.Generator | None = None) -> torch.Tensor:
        """Flow matching's training loss for the normalised expert chunks ``target`` (B, H, A) given the features
        ``h`` (B, d): MSE between the velocity at ``x_t = (1 - t) e + t a`` and ``a - e``; ``e`` and ``t`` are drawn
        from ``gen`` (``t`` toward the noisy end, as pi0 does)."""
        if self.cfg.action_head != "flow":
            raise ValueError("flow_loss needs action_head='flow'")
        a = target.reshape(target.shape[0], -1)
        e = torch.randn(a.shape, generator=gen)
        u = torch.rand(a.shape[0], generator=gen) ** (1.0 / 1.5)    # Beta(1.5, 1) by its inverse CDF
        t = FLOW_T_MAX * (1.0 - u)
        x_t = (1.0 - t[:, None]) * e + t[:, None] * a
        return F.mse_loss(self.head(h, x_t, t), a - e)

    def reset_memory_gate(self) -> None:
        """Make the memory path inert again (the untrained state): gate = 0."""
        with torch.no_grad():
            self.gate.zero_()
            if self.cfg.inject == "decision":
                self.res_gate.zero_()

    def memory_gate(self) -> torch.Tensor:
        """The gate the memory enters through (``gate`` or, for ``inject='decision'``, ``res_gate``)."""
        return self.res_gate if self.cfg.inject == "decision" else self.gate


class _FlowHead(nn.Module):
    """The flow head's velocity ``v(x, t | h)``: the noisy chunk and the time (8 sine/cosine pairs) embedded and added
    to the trunk features, then the regression head's MLP with one more hidden layer."""

    def __init__(self, d: int, out: int):
        super().__init__()
        self.x_in = nn.Linear(out, d)
        self.t_in = nn.Linear(16, d)
        self.net = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, 2 * d),
                                 nn.GELU(), nn.Linear(2 * d, out))
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(8, dtype=torch.float32), persistent=False)

    def forward(self, h: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ang = t[:, None] * self.freqs
        return self.net(h + self.x_in(x) + self.t_in(torch.cat([ang.sin(), ang.cos()], -1)))


def _time_features(times: torch.Tensor) -> torch.Tensor:
    """(B, S) control steps -> (B, S, 16) sinusoids over periods 2..~2000 steps."""
    freqs = torch.exp(-torch.arange(8, dtype=torch.float32, device=times.device) * math.log(1000.0) / 7) * math.pi
    ang = times.float()[..., None] * freqs
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


@dataclass
class Batch:
    image: torch.Tensor
    state: torch.Tensor
    prompt: torch.Tensor
    latents: torch.Tensor | None = None
    mask: torch.Tensor | None = None
    times: torch.Tensor | None = None
    scene: torch.Tensor | None = None
    prev_action: torch.Tensor | None = None
    extra: dict = field(default_factory=dict)


def prepare_batch(obs: list[dict], cfg: MemVLAConfig, use_memory: bool = True) -> Batch:
    """Observation dicts (as served; as built for training) -> tensors. The one place both paths share.

    Raises ``ValueError`` with what to fix for a missing key, an unknown prompt or mismatched shapes."""
    vocab = {p: i for i, p in enumerate(cfg.prompts)}
    imgs, states, prompts = [], [], []
    for o in obs:
        for k in (IMAGE_KEY, STATE_KEY, PROMPT_KEY):
            if k not in o:
                raise ValueError(f"memvla needs observation key {k!r}; got {sorted(o)}")
        p = o[PROMPT_KEY]
        if p not in vocab:
            raise ValueError(f"memvla was trained on prompts {list(cfg.prompts)}; got {p!r}")
        img, st = o[IMAGE_KEY], np.asarray(o[STATE_KEY], np.float32)
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"{IMAGE_KEY!r} must be (H, W, 3) uint8")
        if st.shape != (cfg.state_dim,):
            raise ValueError(f"{STATE_KEY!r} must be ({cfg.state_dim},), got {st.shape}")
        imgs.append(img)
        states.append(st)
        prompts.append(vocab[p])
    if len({i.shape for i in imgs}) > 1:
        raise ValueError(f"images in one batch differ in size: {sorted({i.shape for i in imgs})}")
    b = Batch(torch.from_numpy(np.stack(imgs)), torch.from_numpy(np.stack(states)),
              torch.tensor(prompts, dtype=torch.int64))
    if cfg.prev_action:
        if not all(PREV_ACTION_KEY in o for o in obs):
            raise ValueError(f"memvla needs observation key {PREV_ACTION_KEY!r} (the previously executed action, "
                             "zeros at step 0)")
        prev = [np.asarray(o[PREV_ACTION_KEY], np.float32) for o in obs]
        if any(p.shape != (cfg.action_dim,) for p in prev):
            raise ValueError(f"{PREV_ACTION_KEY!r} must be ({cfg.action_dim},)")
        b.prev_action = torch.from_numpy(np.stack(prev))
    if cfg.scene_keys:
        from .scene import SCENE_OBS_KEY, scene_vector

        if all(SCENE_OBS_KEY in o for o in obs):
            vecs = [np.asarray(o[SCENE_OBS_KEY], np.float32) for o in obs]
            if any(v.shape != (cfg.scene_dim,) for v in vecs):
                raise ValueError(f"{SCENE_OBS_KEY!r} must be ({cfg.scene_dim},) float32")
            b.scene = torch.from_numpy(np.stack(vecs))
        elif not all(any(k in o for k, _ in cfg.scene_keys) for o in obs):
            raise ValueError("memvla reads the scene vector from the task's 'privileged/*' keys (what the cameras "
                             f"show now: {[k for k, _ in cfg.scene_keys]}); the observation has none of them")
        else:
            b.scene = torch.from_numpy(np.stack([scene_vector(o, cfg.scene_keys) for o in obs]))
    if not use_memory:
        return b
    if not all("memory/latents" in o and "memory/mask" in o for o in obs):
        raise ValueError("memvla reads memory: serve it with --memory (e.g. --memory dynamem); the observation "
                         "has no memory/latents and memory/mask")
    lat = [np.asarray(o["memory/latents"], np.float32) for o in obs]
    if len({a.shape for a in lat}) > 1:
        raise ValueError(f"memory/latents in one batch differ in shape: {sorted({a.shape for a in lat})}")
    if lat[0].ndim != 1 + cfg.entry_ndim or lat[0].shape[1] != cfg.entry_channels:
        want = ("(this model reads vector slots, as the slot memory writes them)" if cfg.entry_ndim == 1
                else "(this model reads latent maps, as the dynamem, multibank and tokenmerge banks write them)")
        layout = f"(S, {cfg.entry_channels})" if cfg.entry_ndim == 1 else f"(S, {cfg.entry_channels}, h, w)"
        raise ValueError(f"memory/latents must be {layout} {want}, got {lat[0].shape}")
    b.latents = torch.from_numpy(np.stack(lat))
    b.mask = torch.from_numpy(np.stack([np.asarray(o["memory/mask"], bool) for o in obs]))
    if b.mask.shape != b.latents.shape[:2]:
        raise ValueError(f"memory/mask {tuple(b.mask.shape[1:])} does not match memory/latents slots "
                         f"{tuple(b.latents.shape[1:2])}")
    if all("memory/times" in o for o in obs):
        b.times = torch.from_numpy(np.stack([np.asarray(o["memory/times"], np.float32) for o in obs]))
    return b
