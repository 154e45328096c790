"""dynamem.protocol — the floor every other package builds on: wire schema, msgpack codec, key expressions,
the error tree, limits, the protocol version, and the ``BasePolicy`` contract."""

from .codec import DEFAULT_LIMITS, Limits, packb, unpackb
from .errors import *
from .errors import __all__ as _errors_all
from .keys import ROOT, ServerKeys, check_name, policy_selector
from .messages import (
    PROTOCOL_VERSION,
    ActReply,
    ActRequest,
    ErrorReply,
    Health,
    Meta,
    ResetReply,
    ResetRequest,
    decode_message,
)
from .policy import ActionChunk, ArraySpec, BasePolicy, EpisodeContext, Observation, PolicySpec

__all__ = [  # noqa: PLE0604 - the error tree's names come from protocol/errors.py
    *_errors_all,
    "DEFAULT_LIMITS", "Limits", "packb", "unpackb",
    "ROOT", "ServerKeys", "check_name", "policy_selector",
    "PROTOCOL_VERSION", "ActReply", "ActRequest", "ErrorReply", "Health", "Meta", "ResetReply", "ResetRequest",
    "decode_message",
    "ActionChunk", "ArraySpec", "BasePolicy", "EpisodeContext", "Observation", "PolicySpec",
]
