"""Small backbones for the memory tests: a torch prefix-append 'tokens' backbone (memory tokens appended to a
softmax-attention prefix), and recording backbones for 'latents' and memory-unaware specs."""

from __future__ import annotations

import numpy as np
import torch
from dynamem.protocol import ActionChunk, BasePolicy, PolicySpec


class TorchTokensBackbone(BasePolicy):
    """A prefix-append ``tokens`` backbone: prefix = image patch tokens + a state token; the memory tokens are
    appended to it, and ``layers`` pre-RMSNorm softmax self-attention + MLP blocks run over the whole sequence;
    the action readout pools the prefix positions.

    ``honour_mask`` (default): only slots whose ``memory/mask`` is True are appended (masked slots are absent, the
    memory contract). ``honour_mask=False`` appends every slot, as a backbone that ignores the mask would."""

    def __init__(self, dim: int = 32, chunk_len: int = 4, seed: int = 0, layers: int = 2, honour_mask: bool = True):
        g = torch.Generator().manual_seed(seed)
        r = lambda *s: torch.randn(*s, generator=g) / s[0] ** 0.5
        self.dim, self.chunk_len, self.honour_mask = dim, chunk_len, honour_mask
        self.w_img, self.w_state = r(48, dim), r(8, dim)
        self.blocks = [(r(dim, dim), r(dim, dim), r(dim, dim), r(dim, dim), r(dim, 2 * dim), r(2 * dim, dim))
                       for _ in range(layers)]
        self.w_out = r(dim, chunk_len * 7)
        self._spec = PolicySpec(chunk_len=chunk_len, memory="tokens", memory_token_dim=dim)
        self.seen: list[dict] = []

    @property
    def spec(self):
        return self._spec

    @staticmethod
    def _rms(h):
        return h * torch.rsqrt((h * h).mean(-1, keepdim=True) + 1e-6)

    @torch.inference_mode()
    def act(self, obs, ctx=None):
        self.seen.append(obs)
        img = torch.from_numpy(np.ascontiguousarray(obs["observation/image"])).float() / 255.0
        h_, w_ = img.shape[:2]
        patches = img.reshape(h_ // 4, 4, w_ // 4, 4, 3).permute(0, 2, 1, 3, 4).reshape(-1, 48)[:64]
        h = torch.cat([patches @ self.w_img, torch.from_numpy(obs["observation/state"]).float()[None] @ self.w_state])
        n_prefix = h.shape[0]
        if "memory/tokens" in obs:
            m = torch.tensor(obs["memory/tokens"])
            if self.honour_mask:
                m = m[torch.tensor(obs["memory/mask"])]
            h = torch.cat([h, m])
        for wq, wk, wv, wo, w1, w2 in self.blocks:
            x = self._rms(h)
            att = torch.softmax((x @ wq) @ (x @ wk).T / self.dim ** 0.5, dim=-1)
            h = h + (att @ (x @ wv)) @ wo
            h = h + torch.nn.functional.gelu(self._rms(h) @ w1) @ w2
        a = torch.tanh(h[:n_prefix].mean(0) @ self.w_out).reshape(self.chunk_len, 7)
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
