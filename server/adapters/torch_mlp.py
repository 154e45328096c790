"""``mlp``: a torch MLP backbone (CPU or GPU), the compute-bound reference for batching benchmarks.

Same observation contract and features as ``builtin`` (proprio state + mean camera colours, see builtin.py),
through ``depth`` Linear+Tanh layers of ``width`` with fixed seeded weights, then a Linear head to the (H, D)
chunk. At batch 1 a forward pass streams every weight once for one observation; ``act_batch`` runs one forward
pass for the whole batch, which is what dynamic batching amortises (the same reason GPU VLA servers batch).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from dynamem.protocol import ActionChunk, BasePolicy, EpisodeContext, PolicySpec

from . import register_backbone
from .builtin import BuiltinPolicy


class TorchMLPPolicy(BasePolicy):
    """``to(device)`` / ``eval()`` / ``train()`` move the network and set its mode (torch adapters own device and
    train-mode handling; the BasePolicy contract does not)."""

    def __init__(self, chunk_len: int = 10, action_dim: int = 7, width: int = 2048, depth: int = 4, seed: int = 0,
                 device: str = "cpu", threads: int = 0):
        import torch
        from dynamem.memory.encoders import pin_torch_threads

        self.threads = int(threads)
        self._pin = pin_torch_threads
        pin_torch_threads(self.threads)
        self._torch = torch
        self._spec = BuiltinPolicy(chunk_len, action_dim, width=0, depth=0).spec
        g = torch.Generator().manual_seed(seed)
        layers: list = []
        n_in = 15
        for _ in range(depth):
            lin = torch.nn.Linear(n_in, width)
            with torch.no_grad():
                lin.weight.copy_(torch.randn(width, n_in, generator=g) / n_in ** 0.5)
                lin.bias.zero_()
            layers += [lin, torch.nn.Tanh()]
            n_in = width
        head = torch.nn.Linear(n_in, chunk_len * action_dim)
        with torch.no_grad():
            head.weight.copy_(torch.randn(chunk_len * action_dim, n_in, generator=g) / n_in ** 0.5)
            head.bias.zero_()
        self.net = torch.nn.Sequential(*layers, head, torch.nn.Tanh()).eval()
        self.device = "cpu"
        self.to(device)
        self.width, self.depth, self.seed = width, depth, seed

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def to(self, device: str) -> TorchMLPPolicy:
        self.net.to(device)
        self.device = device
        return self

    def eval(self):
        self.net.eval()
        return self

    def train(self):
        self.net.train()
        return self

    def describe(self) -> dict:
        n = sum(p.numel() for p in self.net.parameters())
        return {"backbone": "mlp", "width": self.width, "depth": self.depth, "params": n, "device": self.device}

    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        return self.act_batch([obs], [ctx])[0]

    def act_batch(self, obs: Sequence[dict], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        torch = self._torch
        self._pin(self.threads)  # in the calling thread: the server's act threads are not the one that built us
        x = torch.from_numpy(np.stack([BuiltinPolicy.features(o) for o in obs])).to(self.device)
        with torch.inference_mode():
            y = self.net(x).float().cpu().numpy()
        h, d = self._spec.chunk_len, self._spec.action_dim
        return [ActionChunk(a.reshape(h, d)) for a in y]


@register_backbone("mlp")
def make_mlp(chunk_len=10, action_dim=7, width=2048, depth=4, seed=0, device="cpu", threads=0):
    return TorchMLPPolicy(int(chunk_len), int(action_dim), int(width), int(depth), int(seed), str(device),
                          int(threads))
