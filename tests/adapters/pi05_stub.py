"""A real LeRobot ``PI05Policy`` / ``PI05Pytorch`` (lerobot 0.4.4) with two labelled stand-ins, for the pi05
adapter's tests. Import after ``pytest.importorskip("lerobot")``.

What is LeRobot's own code here: ``PI05Config``, ``PI05Policy`` (``_preprocess_images``, ``predict_action_chunk``),
``PI05Pytorch`` (``embed_prefix``, ``embed_suffix``, ``sample_actions``, ``denoise_step``, its ``action_in_proj`` /
``action_out_proj`` / ``time_mlp_*`` layers), ``make_att_2d_masks``, and the pre/post-processors of
``make_pi05_pre_post_processors`` (normaliser, π0.5's state discretisation into the prompt, tokenizer step,
un-normaliser).

What is stubbed, and why:

- ``TinyPaliGemmaWithExpert`` stands in for ``PaliGemmaWithExpertModel``. The real one is a 2B PaliGemma and a
  300M Gemma expert whose layers call LeRobot's patched ``transformers`` (adaRMS norms returning a gate,
  ``modeling_gemma._gated_residual``, ``adarms_cond``); that fork is not on PyPI, and ``PI05Pytorch.__init__``
  refuses to build without it (``transformers.models.siglip.check``). The stand-in has the same interface
  (``embed_image``, ``embed_language_tokens``, ``forward(attention_mask, position_ids, past_key_values,
  inputs_embeds, use_cache, adarms_cond)``) and the same semantics: a prefix pass that returns a per-layer KV
  cache, a suffix pass whose queries attend over [cache, suffix] under LeRobot's 4-D additive mask, rotary
  position embeddings from ``position_ids``, the time condition scaling the expert's norms. So masks, positions
  and the cache matter to its output as they do to the real model's.
- ``ByteTokenizer`` stands in for PaliGemma's tokenizer (``google/paligemma-3b-pt-224``, fetched from the hub at
  run time, which cannot be reached here). ``tokenizer_processor.AutoTokenizer`` is patched to return it, so that
  the real ``make_pi05_pre_post_processors`` builds the pipeline, and so is that module's
  ``_transformers_available`` flag: ``transformers`` is not installed for these tests (nothing else of it would
  run: the model parts that use it are the stand-in above).

``PI05Pytorch`` and ``PI05Policy`` are built with ``__new__`` + ``nn.Module.__init__`` /
``PreTrainedPolicy.__init__`` (skipping only the constructors' PaliGemma build and the transformers check), the
remaining attributes set as their ``__init__`` sets them.
"""

from __future__ import annotations

import math

import torch
from dynamem.server.adapters.pi05 import import_pi05
from torch import nn

modeling = import_pi05()

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.pi05 import processor_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import tokenizer_processor
from lerobot.utils.constants import ACTION, OBS_STATE

WIDTH, EXPERT_WIDTH, HEADS, HEAD_DIM, LAYERS, VOCAB = 32, 16, 2, 8, 2, 300
CAMERAS = ("observation.images.image", "observation.images.wrist_image")


def _rms(x):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6)


def _rope(x, position_ids):
    """x (B, H, T, d), position_ids (B, T) -> rotary-embedded x (Gemma's rotate-half form)."""
    d = x.shape[-1]
    inv = 1.0 / (10000 ** (torch.arange(0, d, 2, dtype=torch.float32) / d))
    ang = position_ids.float()[:, None, :, None] * inv  # (B, 1, T, d/2)
    cos, sin = torch.cat([ang.cos(), ang.cos()], -1), torch.cat([ang.sin(), ang.sin()], -1)
    x1, x2 = x[..., : d // 2], x[..., d // 2:]
    return x * cos + torch.cat([-x2, x1], -1) * sin


class _Attr:
    """``paligemma.language_model.config._attn_implementation`` etc.: attributes LeRobot sets on the real
    modules."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


class _Layer(nn.Module):
    def __init__(self, width: int, cond: bool):
        super().__init__()
        inner = HEADS * HEAD_DIM
        self.q, self.k, self.v, self.o = (nn.Linear(width, inner), nn.Linear(width, inner),
                                          nn.Linear(width, inner), nn.Linear(inner, width))
        self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(approximate="tanh"), nn.Linear(2 * width, width))
        self.cond = nn.Linear(width, 2 * width) if cond else None

    def norms(self, x, cond):
        if self.cond is None or cond is None:
            return _rms(x), _rms
        s1, s2 = self.cond(cond)[:, None].chunk(2, -1)
        return _rms(x) * (1 + s1), lambda h: _rms(h) * (1 + s2)

    def heads(self, x):
        b, t, _ = x.shape
        return [p(x).view(b, t, HEADS, HEAD_DIM).transpose(1, 2) for p in (self.q, self.k, self.v)]

    def finish(self, x, att, norm2):
        b, _, t, _ = att.shape
        x = x + self.o(att.transpose(1, 2).reshape(b, t, HEADS * HEAD_DIM))
        return x + self.mlp(norm2(x))


def _attend(q, k, v, mask4d):
    scores = q @ k.transpose(-1, -2) / math.sqrt(HEAD_DIM) + mask4d
    return torch.softmax(scores.float(), dim=-1).to(v.dtype) @ v


class TinyPaliGemmaWithExpert(nn.Module):
    """Stand-in for LeRobot's ``PaliGemmaWithExpertModel`` (see the module docstring)."""

    def __init__(self, patch: int = 8):
        super().__init__()
        self.vision = nn.Conv2d(3, WIDTH, patch, patch)
        self.embed = nn.Embedding(VOCAB, WIDTH)
        self.prefix_layers = nn.ModuleList(_Layer(WIDTH, cond=False) for _ in range(LAYERS))
        self.expert_layers = nn.ModuleList(_Layer(EXPERT_WIDTH, cond=True) for _ in range(LAYERS))
        self.paligemma = _Attr(language_model=_Attr(config=_Attr(_attn_implementation="sdpa")))
        self.gemma_expert = _Attr(model=_Attr(config=_Attr(_attn_implementation="sdpa")))
        self.calls: list[dict] = []  # what each forward saw: masks and positions, for the tests

    def embed_image(self, image):  # (B, 3, H, W) in [-1, 1] -> (B, patches, WIDTH)
        return self.vision(image).flatten(2).transpose(1, 2)

    def embed_language_tokens(self, tokens):
        return self.embed(tokens)

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None,
                use_cache=None, adarms_cond=None):
        prefix, suffix = inputs_embeds
        self.calls.append({"mask": attention_mask.clone(), "positions": position_ids.clone(),
                           "part": "prefix" if suffix is None else "suffix"})
        if suffix is None:  # the prefix pass: fill the cache
            x, cache = prefix, []
            for layer in self.prefix_layers:
                h, norm2 = layer.norms(x, None)
                q, k, v = layer.heads(h)
                q, k = _rope(q, position_ids), _rope(k, position_ids)
                cache.append((k, v))
                x = layer.finish(x, _attend(q, k, v, attention_mask), norm2)
            return [_rms(x), None], cache if use_cache else None
        if prefix is not None:
            raise NotImplementedError("the stand-in serves inference: prefix pass, then suffix passes on the cache")
        x, cond = suffix, (adarms_cond or [None, None])[1]
        for layer, (pk, pv) in zip(self.expert_layers, past_key_values, strict=True):
            h, norm2 = layer.norms(x, cond)
            q, k, v = layer.heads(h)
            q, k = _rope(q, position_ids), _rope(k, position_ids)
            x = layer.finish(x, _attend(q, torch.cat([pk, k], 2), torch.cat([pv, v], 2), attention_mask), norm2)
        return [None, _rms(x)], None


class ByteTokenizer:
    """Stand-in for PaliGemma's tokenizer (see the module docstring): UTF-8 bytes + 1 (0 is padding), BOS 257,
    right-padded or cut to ``max_length``; the call signature and return keys of a Hugging Face tokenizer."""

    pad_token_id = 0

    @classmethod
    def from_pretrained(cls, name, *a, **kw):
        return cls()

    def __call__(self, text, max_length=128, truncation=True, padding="max_length", padding_side="right",
                 return_tensors="pt", **kw):
        texts = [text] if isinstance(text, str) else list(text)
        ids = torch.zeros(len(texts), max_length, dtype=torch.long)
        mask = torch.zeros(len(texts), max_length, dtype=torch.long)
        for i, t in enumerate(texts):
            row = [257] + [b + 1 for b in t.encode()][: max_length - 1]
            ids[i, : len(row)] = torch.tensor(row)
            mask[i, : len(row)] = 1
        return {"input_ids": ids, "attention_mask": mask}


def make_config(state_dim: int = 8, action_dim: int = 7, chunk: int = 6, steps: int = 3, res: int = 32,
                max_len: int = 128) -> PI05Config:
    return PI05Config(
        chunk_size=chunk, n_action_steps=chunk, max_state_dim=16, max_action_dim=8, num_inference_steps=steps,
        image_resolution=(res, res), tokenizer_max_length=max_len, device="cpu",
        input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, res, res)) for c in CAMERAS},
                        OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))})


def make_policy(config: PI05Config | None = None, seed: int = 0):
    """A real ``PI05Policy`` around a real ``PI05Pytorch`` whose PaliGemma-with-expert is the stand-in; weights
    drawn from ``seed`` (two calls with the same seed give the same weights)."""
    cfg = config or make_config()
    torch.manual_seed(seed)
    model = modeling.PI05Pytorch.__new__(modeling.PI05Pytorch)
    nn.Module.__init__(model)
    model.config, model.rtc_processor = cfg, None
    model.paligemma_with_expert = TinyPaliGemmaWithExpert()
    model.action_in_proj = nn.Linear(cfg.max_action_dim, EXPERT_WIDTH)
    model.action_out_proj = nn.Linear(EXPERT_WIDTH, cfg.max_action_dim)
    model.time_mlp_in = nn.Linear(EXPERT_WIDTH, EXPERT_WIDTH)
    model.time_mlp_out = nn.Linear(EXPERT_WIDTH, EXPERT_WIDTH)
    model.gradient_checkpointing_enabled = False
    policy = modeling.PI05Policy.__new__(modeling.PI05Policy)
    PreTrainedPolicy.__init__(policy, cfg)
    cfg.validate_features()
    policy.config = cfg
    policy.init_rtc_processor()
    policy.model = model
    policy.reset()
    return policy.eval()


def dataset_stats(config: PI05Config) -> dict:
    """Quantile statistics (π0.5 normalises state and action by q01/q99) for the state and action features."""
    s, a = config.input_features[OBS_STATE].shape[0], config.output_features[ACTION].shape[0]
    return {OBS_STATE: {"q01": -torch.ones(s), "q99": torch.ones(s)},
            ACTION: {"q01": -2 * torch.ones(a), "q99": 2 * torch.ones(a)}}


def make_processors(config: PI05Config, monkeypatch):
    """LeRobot's own ``make_pi05_pre_post_processors`` with the tokenizer stand-in."""
    monkeypatch.setattr(tokenizer_processor, "AutoTokenizer", ByteTokenizer)
    monkeypatch.setattr(tokenizer_processor, "_transformers_available", True)
    return processor_pi05.make_pi05_pre_post_processors(config, dataset_stats(config))
