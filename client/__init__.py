"""dynamem.client — thin clients: PolicyClient (remote BasePolicy over Zenoh) and ActionChunkBroker.

Imports neither torch nor robosuite (tested)."""

from .broker import ActionChunkBroker
from .policy_client import ClientConfig, PolicyClient, discover_servers

__all__ = ["ActionChunkBroker", "ClientConfig", "PolicyClient", "discover_servers"]
