"""memvla checkpoints: one ``.safetensors`` file (no pickle), the network config as JSON in its metadata.

    metadata: format = "memvla/1", config = MemVLAConfig JSON, plus free-form string entries (training run info)
    tensors:  the network's state dict (weights and the data-normalisation buffers): float32 as trained, or the
              parameters rounded to float16 by ``dynamem export --dtype float16`` (buffers stay float32; the
              loader casts every tensor to the float32 network)

:func:`load_checkpoint` builds the network from the config and refuses a file whose tensors do not match it,
naming the tensor and both shapes (or the missing and unexpected names). Writes are atomic (temp file + rename).
"""

from __future__ import annotations

from pathlib import Path

import torch

from dynamem.atomic import atomic_path

from .model import MemVLAConfig, MemVLANet

__all__ = ["CHECKPOINT_FORMAT", "CheckpointError", "load_checkpoint", "save_checkpoint"]

CHECKPOINT_FORMAT = "memvla/1"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded; the message says which tensor or entry is wrong."""


def _need_safetensors():
    try:
        import safetensors.torch as st
    except ImportError as exc:
        raise ImportError("memvla checkpoints need safetensors: pip install 'dynamem[torch]'") from exc
    return st


SAVE_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def save_checkpoint(path: str | Path, net: MemVLANet, meta: dict[str, str] | None = None,
                    dtype: str = "float32") -> None:
    """Write ``net`` to ``path`` atomically. ``dtype="float16"`` rounds the parameters (not the buffers: the
    normalisation statistics keep float32) to halve the file; the actions then differ from the float32 network's
    by the rounding (measure it before shipping: ``dynamem export`` prints the weights' largest change)."""
    st = _need_safetensors()
    if dtype not in SAVE_DTYPES:
        raise ValueError(f"checkpoint dtype must be one of {sorted(SAVE_DTYPES)}, got {dtype!r}")
    path = Path(path)
    params = {k for k, _ in net.named_parameters()}
    tensors = {k: v.detach().to("cpu", SAVE_DTYPES[dtype] if k in params else torch.float32).contiguous()
               for k, v in net.state_dict().items()}
    md = {str(k): str(v) for k, v in (meta or {}).items()}
    md.update({"format": CHECKPOINT_FORMAT, "config": net.cfg.to_json(), "dtype": dtype})
    with atomic_path(path) as tmp:
        st.save_file(tensors, str(tmp), metadata=md)


def checkpoint_paths(spec: str) -> list[str]:
    """``"a.safetensors, b.safetensors"`` -> ``["a.safetensors", "b.safetensors"]``: the comma-separated checkpoint
    list that one ``memvla`` server serves (each prompt by the first file that knows it), blanks dropped."""
    return [p.strip() for p in str(spec).split(",") if p.strip()]


def read_config(path: str | Path) -> MemVLAConfig:
    """The network config stored in a memvla checkpoint's metadata (no weights read). Raises
    :class:`CheckpointError` for a file that is not a memvla checkpoint or whose config does not parse."""
    md = read_metadata(path)
    if md.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a memvla checkpoint (metadata format {md.get('format')!r}, "
                              f"expected {CHECKPOINT_FORMAT!r})")
    try:
        return MemVLAConfig.from_json(md["config"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad or missing network config in the metadata ({exc})") from None


# what the wire carries: checkpoints served by one memvla server must agree on these
WIRE_FIELDS = ("state_dim", "action_dim", "chunk_len", "prev_action")


def check_same_wire(named: list[tuple[str, MemVLAConfig]]) -> None:
    """Refuse checkpoints that one server cannot serve together: they must agree on :data:`WIRE_FIELDS`."""
    first, cfg = named[0]
    for path, other in named[1:]:
        for field in WIRE_FIELDS:
            if getattr(other, field) != getattr(cfg, field):
                raise ValueError(f"memvla checkpoints {first} and {path} disagree on {field} "
                                 f"({getattr(cfg, field)!r} vs {getattr(other, field)!r}); one server "
                                 f"can only serve checkpoints with the same observation and action layout")


def read_metadata(path: str | Path) -> dict[str, str]:
    from safetensors import safe_open

    _need_safetensors()
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 - the library raises its own error types for a bad header
        raise CheckpointError(f"{path} is not a safetensors file ({exc})") from None


def load_checkpoint(path: str | Path, device: str = "cpu") -> MemVLANet:
    """-> the network in eval mode. Raises :class:`CheckpointError` for a file that does not fit its config."""
    st = _need_safetensors()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"memvla checkpoint {path} does not exist (train one with `dynamem train`)")
    net = MemVLANet(read_config(path))
    tensors = st.load_file(str(path))
    want = net.state_dict()
    missing = sorted(set(want) - set(tensors))
    unexpected = sorted(set(tensors) - set(want))
    if missing or unexpected:
        raise CheckpointError(f"{path} does not match its memvla config: missing tensors {missing[:5]}"
                              f"{' ...' if len(missing) > 5 else ''}, unexpected tensors {unexpected[:5]}"
                              f"{' ...' if len(unexpected) > 5 else ''}")
    for k, v in want.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise CheckpointError(f"{path}: tensor {k!r} has shape {tuple(tensors[k].shape)}, the config "
                                  f"needs {tuple(v.shape)}")
        if tensors[k].dtype not in (torch.float32, torch.float16):
            raise CheckpointError(f"{path}: tensor {k!r} is {tensors[k].dtype}, expected float32 or float16")
    net.load_state_dict({k: v.to(torch.float32) for k, v in tensors.items()}, strict=True)
    return net.to(device).eval()
