"""``MemoryConfig``: everything the DynaMem middleware and the offline cache need, one frozen dataclass (JSON-able).

The offline cache stores ``MemoryConfig.to_dict()`` in its file; a replay compares against a server only when
both were built from equal configs (and equal encoder fingerprints).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from dynamem.protocol.observation import IMAGE_KEY, PREV_ACTION_KEY, STATE_KEY

from .anchors import AnchorConfig
from .banks import BANK_CONFIGS, AppendOnlyConfig, BankConfig

__all__ = ["IMAGE_KEY", "PREV_ACTION_KEY", "STATE_KEY", "EncoderConfig", "MemoryConfig"]


@dataclass(frozen=True)
class EncoderConfig:
    """The frozen video encoder. ``path`` empty = the built-in encoder; a path = a local Cosmos ``encoder.jit``.

    - ``dtype``: ``float32`` or ``bfloat16`` (Cosmos default in the thesis: bfloat16);
    - ``threads``: torch threads pinned for every write — CPU kernels split reductions by thread count, so the
      server and the offline cache must use the same number to agree bit for bit;
    - ``width``/``seed``: the built-in encoder's size and weight seed.
    """

    path: str = ""
    dtype: str = "float32"
    device: str = "cpu"
    threads: int = 1
    width: int = 48
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> EncoderConfig:
        """The CLI spelling: ``builtin`` | ``cosmos:PATH``."""
        if text == "builtin":
            return cls()
        if text.startswith("cosmos:") and len(text) > len("cosmos:"):
            return cls(path=text[len("cosmos:"):], dtype="bfloat16")
        raise ValueError(f"--encoder {text!r}: use 'builtin' or 'cosmos:/path/to/encoder.jit'")

    def build(self):
        """-> a :class:`~dynamem.memory.encoders.VideoEncoder` (imports torch)."""
        from .encoders import BuiltinCausalEncoder, CosmosTokenizerEncoder

        if self.path:
            return CosmosTokenizerEncoder(self.path, dtype=self.dtype, device=self.device)
        return BuiltinCausalEncoder(width=self.width, seed=self.seed, dtype=self.dtype)


@dataclass(frozen=True)
class MemoryConfig:
    """DynaMem middleware configuration.

    - ``bank``: one of the bank config types (:mod:`dynamem.memory.banks`); default the append-only K=32 bank;
    - ``encoder``, ``anchors``: see :class:`EncoderConfig` and :class:`~dynamem.memory.anchors.AnchorConfig`;
    - ``window``: frames per encoding window (17 = 1 + 4*4);
    - ``zero_memory``: the server-wide zeroing switch (mask all memory, everything else unchanged); a request
      turns it on for itself with ``options={"zero_memory": True}``;
    - ``projector_path``: ``.npz`` weights of the memory projector (``weight`` (D, in), ``bias`` (D,), optional
      ``bank_embed`` (n_banks, D), optional ``gate``); empty = untrained, its gate closed: every slot is masked,
      so memory is exactly a no-op for a backbone that honours the mask;
    - ``rope``: rotate ``tokens`` backbones' memory tokens by their control step (off: the DynaMem thesis uses no
      RoPE, and it has not been measured to help);
    - ``strict_steps``: refuse an act whose ``step`` is not the next one of the episode (replaying the same step
      returns the same memory without advancing it).
    """

    bank: BankConfig = field(default_factory=AppendOnlyConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    window: int = 17
    zero_memory: bool = False
    projector_path: str = ""
    rope: bool = False
    strict_steps: bool = True
    image_key: str = IMAGE_KEY
    state_key: str = STATE_KEY
    prev_action_key: str = PREV_ACTION_KEY

    def __post_init__(self):
        if (self.window - 1) % 4 or self.window < 1:
            raise ValueError(f"window must be a legal clip length 1 + 4k (e.g. 17), got {self.window}")
        if not isinstance(self.bank, tuple(BANK_CONFIGS.values())):
            raise ValueError(  # noqa: TRY004 - callers report every config error as a ValueError
                f"bank must be one of {sorted(BANK_CONFIGS)} configs, got {type(self.bank).__name__}")

    @property
    def bank_name(self) -> str:
        return self.bank.name

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["bank"] = self.bank.to_dict()
        d["encoder"] = asdict(self.encoder)
        d["anchors"] = asdict(self.anchors)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MemoryConfig:
        d = dict(d)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"memory config: unknown key(s) {unknown}; known: {sorted(known)}")
        kw: dict[str, Any] = {}
        if "bank" in d:
            b = d.pop("bank")
            if isinstance(b, str):
                b = {"type": b}
            b = dict(b)
            kind = b.pop("type", "dynamem")
            if kind not in BANK_CONFIGS:
                raise ValueError(f"memory config: bank type {kind!r} is not known; one of {sorted(BANK_CONFIGS)}")
            kw["bank"] = BANK_CONFIGS[kind](**b)
        if "encoder" in d:
            e = d.pop("encoder")
            kw["encoder"] = EncoderConfig.parse(e) if isinstance(e, str) else EncoderConfig(**e)
        if "anchors" in d:
            kw["anchors"] = AnchorConfig(**d.pop("anchors"))
        kw.update(d)
        return cls(**kw)

    @classmethod
    def from_json(cls, text: str) -> MemoryConfig:
        return cls.from_dict(json.loads(text))

    def with_(self, **kw) -> MemoryConfig:
        return replace(self, **kw)
