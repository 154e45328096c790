"""``memvla``: the trained memory policy (:mod:`dynamem.memvla`) as a backbone.

    dynamem serve memvla --arg checkpoint=PATH --memory dynamem

``spec.memory = "latents"``: the DynaMem middleware attaches ``memory/latents`` + ``memory/mask`` + ``memory/times``
(control steps) and the network encodes them itself. ``act_batch`` runs one forward pass for the batch.
Deterministic: chunked regression has no sampling, weights are fixed, and ``threads`` pins torch's CPU threads
(reductions split by thread count, so a server and an in-process model agree bit for bit at equal threads and
equal batch composition). Without ``--memory`` the server refuses acts with a message that says to add it.
Arguments: ``checkpoint`` (required), ``device`` (cpu), ``threads`` (1; 0 = torch's default),
``memory`` (1; 0 serves the network with its memory path removed).
"""

from __future__ import annotations

from collections.abc import Sequence

from dynamem.protocol import ActionChunk, ArraySpec, BadRequest, BasePolicy, EpisodeContext, PolicySpec

from . import flag_arg, register_backbone


class MemVLAPolicy(BasePolicy):
    def __init__(self, checkpoint: str, device: str = "cpu", threads: int = 1, memory: bool = True):
        import torch
        from dynamem.memory.encoders import pin_torch_threads
        from dynamem.memvla.checkpoint import load_checkpoint

        self.threads = int(threads)
        self._pin = pin_torch_threads
        pin_torch_threads(self.threads)
        self._torch = torch
        self.checkpoint = str(checkpoint)
        self.net = load_checkpoint(self.checkpoint, device)
        self.device = device
        self.use_memory = bool(memory)
        cfg = self.net.cfg
        observation = {"observation/image": ArraySpec((None, None, 3), "uint8"),
                       "observation/state": ArraySpec((cfg.state_dim,), "float32"),
                       "prompt": ArraySpec((), "str")}
        if cfg.prev_action:
            observation["observation/prev_action"] = ArraySpec((cfg.action_dim,), "float32")
        if cfg.scene_keys:
            # the scene vector (dynamem.memvla.scene): rollout clients send privileged/* keys to this server
            from dynamem.memvla.scene import SCENE_PREFIX

            observation[SCENE_PREFIX] = ArraySpec((None,), "float32", required=False)
        self._spec = PolicySpec(
            observation=observation,
            action_dim=cfg.action_dim, chunk_len=cfg.chunk_len, memory="latents" if self.use_memory else None)

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    def to(self, device: str) -> MemVLAPolicy:
        self.net.to(device)
        self.device = device
        return self

    def eval(self) -> MemVLAPolicy:
        self.net.eval()
        return self

    def train(self) -> MemVLAPolicy:
        self.net.train()
        return self

    def describe(self) -> dict:
        n = sum(p.numel() for p in self.net.parameters())
        return {"backbone": "memvla", "checkpoint": self.checkpoint, "params": n, "device": self.device,
                "memory": self.use_memory, "prompts": list(self.net.cfg.prompts)}

    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        return self.act_batch([obs], [ctx])[0]

    def act_batch(self, obs: Sequence[dict], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        from dynamem.memvla.model import prepare_batch

        torch = self._torch
        self._pin(self.threads)  # in the calling thread: the server's act threads are not the one that built us
        try:
            b = prepare_batch(list(obs), self.net.cfg, use_memory=self.use_memory)
        except ValueError as exc:
            raise BadRequest(str(exc)) from None
        d = self.device
        scene = None if b.scene is None else b.scene.to(d)
        prev = None if b.prev_action is None else b.prev_action.to(d)
        with torch.inference_mode():
            if self.use_memory:
                out = self.net(b.image.to(d), b.state.to(d), b.prompt.to(d), b.latents.to(d), b.mask.to(d),
                               None if b.times is None else b.times.to(d), scene, prev_action=prev)
            else:
                out = self.net(b.image.to(d), b.state.to(d), b.prompt.to(d), scene=scene, prev_action=prev)
            acts = out["actions"].float().cpu().numpy()
        return [ActionChunk(a.copy()) for a in acts]




@register_backbone("memvla")
def make_memvla(checkpoint: str = "", device: str = "cpu", threads: int = 1, memory=True):
    if not checkpoint:
        raise ValueError("backbone 'memvla' needs --arg checkpoint=PATH (a .safetensors file from `dynamem train`)")
    try:
        return MemVLAPolicy(str(checkpoint), str(device), int(threads), flag_arg(memory, "memory"))
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
