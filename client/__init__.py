"""dynamem.client — thin clients: PolicyClient (remote BasePolicy over a transport, Zenoh by default),
ActionChunkBroker, and the transports (ZenohTransport, InProcessTransport).

Imports neither torch nor robosuite (tested)."""

from .broker import ActionChunkBroker
from .policy_client import ClientConfig, PolicyClient, discover_servers
from .transport import InProcessServer, InProcessTransport, Transport, ZenohTransport

__all__ = [
           "ActionChunkBroker",
           "ClientConfig",
           "InProcessServer",
           "InProcessTransport",
           "PolicyClient",
           "Transport",
           "ZenohTransport",
           "discover_servers",
]
