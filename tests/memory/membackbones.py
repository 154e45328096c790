"""Small backbones for the memory tests: a torch 'tokens' backbone that reads memory through a residual
cross-attention, and recording backbones for 'latents' and memory-unaware specs."""

from __future__ import annotations

import numpy as np
import torch
from dynamem.protocol import ActionChunk, BasePolicy, PolicySpec


class TorchTokensBackbone(BasePolicy):
    """Prefix = image patch tokens + a state token; memory tokens enter as h + softmax(q k^T) v (masked)."""

    def __init__(self, dim: int = 32, chunk_len: int = 4, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        r = lambda *s: torch.randn(*s, generator=g) / s[0] ** 0.5
        self.dim, self.chunk_len = dim, chunk_len
        self.w_img, self.w_state = r(48, dim), r(8, dim)
        self.wq, self.wk, self.wv = r(dim, dim), r(dim, dim), r(dim, dim)
        self.w_out = r(dim, chunk_len * 7)
        self._spec = PolicySpec(chunk_len=chunk_len, memory="tokens", memory_token_dim=dim)
        self.seen: list[dict] = []

    @property
    def spec(self):
        return self._spec

    @torch.inference_mode()
    def act(self, obs, ctx=None):
        self.seen.append(obs)
        img = torch.from_numpy(np.ascontiguousarray(obs["observation/image"])).float() / 255.0
        h_, w_ = img.shape[:2]
        patches = img.reshape(h_ // 4, 4, w_ // 4, 4, 3)[:, :, :, :, :].permute(0, 2, 1, 3, 4)
        patches = patches.reshape(-1, 48)[:64]
        h = torch.cat([patches @ self.w_img, torch.from_numpy(obs["observation/state"]).float()[None] @ self.w_state])
        if "memory/tokens" in obs:
            m = torch.tensor(obs["memory/tokens"])
            mask = torch.tensor(obs["memory/mask"])
            if bool(mask.any()):
                logits = (h @ self.wq) @ (m @ self.wk).T / self.dim ** 0.5
                logits = logits.masked_fill(~mask[None, :], float("-inf"))
                h = h + torch.softmax(logits, dim=-1) @ (m @ self.wv)
        a = torch.tanh(h.mean(0) @ self.w_out).reshape(self.chunk_len, 7)
        return ActionChunk(a.numpy().copy())


class RecordingBackbone(BasePolicy):
    def __init__(self, memory=None):
        self._spec = PolicySpec(chunk_len=2, memory=memory, memory_token_dim=0)
        self.seen: list[dict] = []
        self.resets, self.releases = [], []

    @property
    def spec(self):
        return self._spec

    def act(self, obs, ctx=None):
        self.seen.append(dict(obs))
        return ActionChunk(np.zeros((2, 7), np.float32), {"inner": "kept"})

    def setup_episode(self, ctx=None):
        self.resets.append(ctx.episode_id if ctx else None)

    def release(self, ctx):
        self.releases.append(ctx.episode_id)
