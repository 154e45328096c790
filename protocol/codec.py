"""msgpack codec for observations, action chunks and control messages.

Why msgpack and not pickle: a policy server takes bytes from the network, and unpickling runs arbitrary code
chosen by whoever sent them. msgpack decodes to plain maps, lists, strings, numbers and bytes, and nothing else.

Arrays use the map layout of openpi-client's ``msgpack_numpy`` so that openpi-shaped payloads decode unchanged
in both directions::

    {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": "<f4", b"shape": [H, W, 3]}
    {b"__npgeneric__": True, b"data": <python scalar>, b"dtype": "<f4"}            # numpy scalars

Decoding wraps the ``data`` bytes with ``np.frombuffer`` (no second copy; the arrays are read-only views of
the received bytes). Object, void and complex dtypes are refused both ways: object needs pickle, void carries
unstructured memory, and no policy in this field takes complex inputs.

Limits (:class:`Limits`) are enforced while decoding: total payload bytes, elements per array, total array
bytes and nesting depth. Violations raise :class:`~dynamem.protocol.errors.TooLarge`; malformed bytes and bad
array headers raise :class:`~dynamem.protocol.errors.BadRequest`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .errors import BadRequest, TooLarge

__all__ = ["DEFAULT_LIMITS", "Limits", "packb", "unpackb"]

_REFUSED_KINDS = frozenset("OVc")
_ND = b"__ndarray__"
_NG = b"__npgeneric__"


@dataclass(frozen=True)
class Limits:
    """Size limits on one decoded payload.

    Defaults fit two 256x256 RGB cameras with plenty of headroom (one such image is 196 KB) while refusing
    a payload that would make the server allocate gigabytes.
    """

    max_payload_bytes: int = 32 * 1024 * 1024
    max_array_elements: int = 16 * 1024 * 1024
    max_depth: int = 16
    max_container_len: int = 65536

    def check_payload(self, n: int) -> None:
        if n > self.max_payload_bytes:
            raise TooLarge(
                f"payload is {n} bytes, over the limit of {self.max_payload_bytes}; "
                "send smaller images or raise limits.max_payload_bytes on the server"
            )


DEFAULT_LIMITS = Limits()


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise TypeError(f"arrays of dtype {obj.dtype} cannot be sent; convert to a numeric dtype")
        if not obj.flags.c_contiguous:
            obj = np.ascontiguousarray(obj)
        # memoryview avoids a copy of the array bytes into an intermediate bytes object
        return {_ND: True, b"data": memoryview(obj).cast("B") if obj.size else b"", b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise TypeError(f"numpy scalars of dtype {obj.dtype} cannot be sent")
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, (tuple, set, frozenset)):
        return list(obj)
    raise TypeError(f"cannot encode object of type {type(obj).__name__}; send arrays, numbers, strings, maps, lists")


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (maps, lists, str, bytes, numbers, numpy arrays and scalars) to msgpack bytes."""
    out: bytes = msgpack.packb(obj, default=_default, use_bin_type=True)
    return out


class _Decoder:
    """``object_hook`` for msgpack's C unpacker: turns array/scalar maps into numpy, normalises keys."""

    def __init__(self, limits: Limits):
        self.limits = limits
        self.containers = 0  # maps and lists decoded: fewer than max_depth cannot nest deeper than it

    def hook(self, m: dict[Any, Any]) -> Any:
        self.containers += 1
        if _ND in m:  # our and openpi's encoders write bytes keys: no re-keying
            return self.array(m if (b"data" in m and b"dtype" in m and b"shape" in m) else _bytes_keys(m))
        if "__ndarray__" in m:
            return self.array(_bytes_keys(m))
        if _NG in m or "__npgeneric__" in m:
            return self.generic(_bytes_keys(m))
        for k in m:
            if type(k) is not str:
                return _str_keys(m)
        return m

    def list_hook(self, v: list[Any]) -> list[Any]:
        self.containers += 1
        return v

    def array(self, m: dict[Any, Any]) -> np.ndarray[Any, np.dtype[Any]]:
        try:
            dtype = np.dtype(m[b"dtype"])
            shape, data = m[b"shape"], m[b"data"]
        except (KeyError, TypeError, ValueError) as exc:
            raise BadRequest(f"malformed array header ({exc}); expected keys __ndarray__, data, dtype, shape") from None
        if dtype.kind in _REFUSED_KINDS:
            raise BadRequest(f"array dtype {dtype} is refused (object/void/complex); send a numeric dtype")
        if not isinstance(data, bytes) or not isinstance(shape, list):
            raise BadRequest("array 'data' must be bytes and 'shape' a list of ints")
        if dtype.itemsize == 0:  # zero-size items fit any shape in 0 bytes: no limit on elements would hold
            raise BadRequest(f"array dtype {dtype} has zero-size items; send a numeric dtype")
        try:  # a view over the received bytes; numpy checks the buffer is large enough
            arr: np.ndarray[Any, np.dtype[Any]] = np.ndarray(shape, dtype, buffer=data)
        except (TypeError, ValueError) as exc:
            raise BadRequest(f"array shape {shape} / dtype {dtype} do not fit its {len(data)} data bytes "
                             f"({exc})") from None
        if arr.nbytes != len(data):
            raise BadRequest(f"array data is {len(data)} bytes but shape {tuple(shape)} and dtype {dtype} need "
                             f"{arr.nbytes}")
        n = math.prod(arr.shape)  # in Python ints: numpy's own count (arr.size) can wrap around past 2**63
        if n > self.limits.max_array_elements:
            raise TooLarge(f"array of shape {arr.shape} has {n} elements, over the limit of "
                           f"{self.limits.max_array_elements}")
        return arr

    def generic(self, m: dict[Any, Any]) -> np.generic:
        try:
            dtype = np.dtype(m[b"dtype"] if not isinstance(m[b"dtype"], bytes) else m[b"dtype"].decode())
        except (KeyError, TypeError, ValueError) as exc:
            raise BadRequest(f"malformed numpy scalar header ({exc})") from None
        if dtype.kind in _REFUSED_KINDS:
            raise BadRequest(f"numpy scalar dtype {dtype} is refused (object/void/complex)")
        try:
            value: np.generic = dtype.type(m[b"data"])
            return value
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise BadRequest(f"malformed numpy scalar ({exc})") from None


def _bytes_keys(m: dict[Any, Any]) -> dict[Any, Any]:
    return {(k.encode() if isinstance(k, str) else k): v for k, v in m.items()}


def _str_keys(m: dict[Any, Any]) -> dict[str, Any]:
    out = {}
    for k, v in m.items():
        if isinstance(k, bytes):
            k = k.decode("utf-8", "replace")
        elif not isinstance(k, (str, int)) or isinstance(k, bool):
            raise BadRequest(f"map keys must be strings, got {type(k).__name__}")
        out[k] = v
    return out


def _depth(obj: Any, limit: int, depth: int = 0) -> None:
    if depth > limit:
        raise TooLarge(f"payload nesting is deeper than {limit} levels")
    if type(obj) is dict:
        for v in obj.values():
            if type(v) in (dict, list):
                _depth(v, limit, depth + 1)
    elif type(obj) is list:
        for v in obj:
            if type(v) in (dict, list):
                _depth(v, limit, depth + 1)


def unpackb(data: bytes | bytearray | memoryview, limits: Limits = DEFAULT_LIMITS) -> Any:
    """Decode msgpack bytes under ``limits``. Map keys sent as bytes (openpi style) come back as str."""
    limits.check_payload(len(data))
    dec = _Decoder(limits)
    try:
        obj = msgpack.unpackb(
            data,
            object_hook=dec.hook,
            list_hook=dec.list_hook,
            raw=False,
            strict_map_key=False,
            max_bin_len=limits.max_payload_bytes,
            max_str_len=limits.max_payload_bytes,
            max_array_len=limits.max_container_len,
            max_map_len=limits.max_container_len,
            max_ext_len=0,
        )
    except msgpack.ExtraData:
        raise BadRequest("payload has trailing bytes after one msgpack object") from None
    except msgpack.StackError:
        raise TooLarge("payload nesting is too deep") from None
    except (ValueError, msgpack.UnpackException, TypeError) as exc:
        if "exceeds max" in str(exc) or "recursion" in str(exc).lower() or "depth" in str(exc).lower():
            raise TooLarge(f"payload over a decoding limit: {exc}") from None
        raise BadRequest(f"payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
    except RecursionError:
        raise TooLarge("payload nesting is too deep") from None
    if dec.containers > limits.max_depth:  # else no chain of containers can be deeper than the limit
        _depth(obj, limits.max_depth)
    return obj
