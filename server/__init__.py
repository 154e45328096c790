"""dynamem.server — the policy server daemon, episode sessions, batching, backbone adapters."""

from .daemon import BatchingConfig, PolicyServer, ServerConfig

__all__ = ["BatchingConfig", "PolicyServer", "ServerConfig"]
