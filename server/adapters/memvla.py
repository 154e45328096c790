"""``memvla``: the trained memory policy (:mod:`dynamem.memvla`) as a backbone.

    dynamem serve memvla --arg checkpoint=PATH --memory dynamem

``spec.memory = "latents"``: the DynaMem middleware attaches ``memory/latents`` + ``memory/mask`` + ``memory/times``
(control steps) and the network encodes them itself. ``act_batch`` runs one forward pass for the batch.
Deterministic: neither action head samples (chunked regression is one pass; the flow head integrates from zero,
not from fresh noise), weights are fixed, and ``threads`` pins torch's CPU threads
(reductions split by thread count, so a server and an in-process model agree bit for bit at equal threads and
equal batch composition). Without ``--memory`` the server refuses acts with a message that says to add it.
Arguments: ``checkpoint`` (required), ``device`` (cpu), ``threads`` (1; 0 = torch's default),
``memory`` (1; 0 serves the network with its memory path removed).

Several checkpoints, comma-separated (``--arg checkpoint=a.safetensors,b.safetensors``), make one server of
per-task models: each request goes to the first checkpoint whose prompt vocabulary holds its ``prompt`` (so list a
multi-task model last, as the fallback for the prompts that no earlier one knows). They must agree on what the
wire carries (state and action sizes, chunk length, whether ``observation/prev_action`` is read). A batch is split
by model and each part runs as one forward pass.
"""

from __future__ import annotations

from collections.abc import Sequence

from dynamem.protocol import ActionChunk, ArraySpec, BadRequest, BasePolicy, EpisodeContext, PolicySpec

from . import flag_arg, register_backbone


class MemVLAPolicy(BasePolicy):
    def __init__(self, checkpoint: str, device: str = "cpu", threads: int = 1, memory: bool = True):
        import torch
        from dynamem.memory.encoders import pin_torch_threads
        from dynamem.memvla.checkpoint import check_same_wire, checkpoint_paths, load_checkpoint

        self.threads = int(threads)
        self._pin = pin_torch_threads
        pin_torch_threads(self.threads)
        self._torch = torch
        self.checkpoint = str(checkpoint)
        paths = checkpoint_paths(self.checkpoint)
        if not paths:
            raise ValueError("backbone 'memvla' needs --arg checkpoint=PATH[,PATH...]")
        self.nets = [load_checkpoint(c, device) for c in paths]
        self.paths = paths
        self.net = self.nets[0]
        self.device = device
        self.use_memory = bool(memory)
        cfg = self.net.cfg
        check_same_wire([(p, n.cfg) for p, n in zip(paths, self.nets)])
        # prompt -> index of the first checkpoint that knows it
        self._route: dict[str, int] = {}
        for i, net in enumerate(self.nets):
            for prompt in net.cfg.prompts:
                self._route.setdefault(prompt, i)
        observation = {"observation/image": ArraySpec((None, None, 3), "uint8"),
                       "observation/state": ArraySpec((cfg.state_dim,), "float32"),
                       "prompt": ArraySpec((), "str")}
        if cfg.prev_action:
            observation["observation/prev_action"] = ArraySpec((cfg.action_dim,), "float32")
        if any(n.cfg.scene_keys for n in self.nets):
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
        for net in self.nets:
            net.to(device)
        self.device = device
        return self

    def eval(self) -> MemVLAPolicy:
        for net in self.nets:
            net.eval()
        return self

    def train(self) -> MemVLAPolicy:
        for net in self.nets:
            net.train()
        return self

    def describe(self) -> dict:
        n = sum(p.numel() for net in self.nets for p in net.parameters())
        d = {"backbone": "memvla", "checkpoint": self.checkpoint, "params": n, "device": self.device,
             "memory": self.use_memory, "prompts": sorted(self._route)}
        if len(self.nets) > 1:
            d["routes"] = {p: self.paths[i] for p, i in sorted(self._route.items())}
        return d

    def act(self, obs: dict, ctx: EpisodeContext | None = None) -> ActionChunk:
        return self.act_batch([obs], [ctx])[0]

    def act_batch(self, obs: Sequence[dict], ctxs: Sequence[EpisodeContext | None]) -> list[ActionChunk]:
        self._pin(self.threads)  # in the calling thread: the server's act threads are not the one that built us
        obs = list(obs)
        if len(self.nets) == 1:
            return self._act_net(self.net, obs)
        groups: dict[int, list[int]] = {}
        for j, o in enumerate(obs):
            prompt = o.get("prompt") if isinstance(o, dict) else None
            if not isinstance(prompt, str) or prompt not in self._route:
                raise BadRequest(f"memvla serves the prompts {sorted(self._route)}; got {prompt!r}")
            groups.setdefault(self._route[prompt], []).append(j)
        out: list[ActionChunk | None] = [None] * len(obs)
        for i, idx in groups.items():
            for j, chunk in zip(idx, self._act_net(self.nets[i], [obs[j] for j in idx])):
                out[j] = chunk
        return [c for c in out if c is not None]

    def _act_net(self, net, obs: list[dict]) -> list[ActionChunk]:
        from dynamem.memvla.model import prepare_batch

        torch = self._torch
        try:
            b = prepare_batch(obs, net.cfg, use_memory=self.use_memory)
        except ValueError as exc:
            raise BadRequest(str(exc)) from None
        d = self.device
        scene = None if b.scene is None else b.scene.to(d)
        prev = None if b.prev_action is None else b.prev_action.to(d)
        with torch.inference_mode():
            if self.use_memory:
                out = net(b.image.to(d), b.state.to(d), b.prompt.to(d), b.latents.to(d), b.mask.to(d),
                          None if b.times is None else b.times.to(d), scene, prev_action=prev)
            else:
                out = net(b.image.to(d), b.state.to(d), b.prompt.to(d), scene=scene, prev_action=prev)
            acts = out["actions"].float().cpu().numpy()
        return [ActionChunk(a.copy()) for a in acts]




@register_backbone("memvla")
def make_memvla(checkpoint: str = "", device: str = "cpu", threads: int = 1, memory=True):
    if not checkpoint:
        raise ValueError("backbone 'memvla' needs --arg checkpoint=PATH (a .safetensors file from `dynamem train`; "
                         "several, comma-separated, route by prompt)")
    try:
        return MemVLAPolicy(str(checkpoint), str(device), int(threads), flag_arg(memory, "memory"))
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
