"""Pytest plugin (registered by tests/conftest.py): real `dynamem serve` processes and in-process servers.

Fixtures:

- ``server_factory(backbone, *extra, wait=True, **kw)``: a started :class:`~dynamem.client.launch.ServerProcess`
  (ready: token visible and meta answering), stopped at teardown;
- ``builtin_server``: one shared builtin server per module (sleep allowed, 4 workers);
- ``client_factory(sp, **kw)``: a :class:`~dynamem.client.PolicyClient` for a server process, closed at
  teardown;
- ``inproc_factory(policy=None, **server_config)``: a :class:`~dynamem.server.daemon.PolicyServer` started
  without Zenoh and an :class:`~dynamem.client.InProcessTransport` onto it, shut down at teardown.

``start_server`` / ``make_client`` / ``free_port`` are the same as plain functions for the few callers that
cannot take fixtures (module-level launches in other packages' tests).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from dynamem.client.launch import ServerProcess, free_port

__all__ = ["ServerProcess", "free_port", "make_client", "start_server"]


def start_server(backbone: str = "builtin", *extra: str, wait: bool = True, **kw: Any) -> ServerProcess:
    """A started `dynamem serve` process (see ServerProcess for the keywords)."""
    return ServerProcess(backbone, *extra, **kw).start(wait=wait)


def make_client(sp: ServerProcess, **kw: Any) -> Any:
    """A PolicyClient onto ``sp`` over a fresh Zenoh client session (the caller closes it)."""
    from dynamem.client import PolicyClient
    from dynamem.protocol.transport import ZenohOptions

    kw.setdefault("timeout_s", 10.0)
    kw.setdefault("discover_timeout_s", 10.0)
    return PolicyClient(sp.name, namespace=sp.namespace,
                        zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)), **kw)


@pytest.fixture
def server_factory() -> Iterator[Callable[..., ServerProcess]]:
    started: list[ServerProcess] = []

    def factory(backbone: str = "builtin", *extra: str, wait: bool = True, **kw: Any) -> ServerProcess:
        sp = ServerProcess(backbone, *extra, **kw)
        started.append(sp)
        return sp.start(wait=wait)

    yield factory
    for sp in started:
        sp.stop()


@pytest.fixture(scope="module")
def builtin_server() -> Iterator[ServerProcess]:
    with ServerProcess("builtin", "--arg", "allow_sleep=true", "--ttl", "600", "--workers", "4") as sp:
        yield sp


@pytest.fixture
def client_factory() -> Iterator[Callable[..., Any]]:
    made: list[Any] = []

    def factory(sp: ServerProcess, **kw: Any) -> Any:
        c = make_client(sp, **kw)
        made.append(c)
        return c

    yield factory
    for c in made:
        c.close()


@pytest.fixture
def inproc_factory() -> Iterator[Callable[..., Any]]:
    """``make(policy=None, *, batching=None, **server_config) -> (server, transport)``; the default policy is
    the builtin backbone with ``allow_sleep`` (requests may carry ``debug/sleep_ms``)."""
    from dynamem.client import InProcessTransport
    from dynamem.server.daemon import BatchingConfig, PolicyServer, ServerConfig

    servers: list[Any] = []

    def make(policy: Any = None, *, batching: dict[str, Any] | None = None, **cfg: Any) -> tuple[Any, Any]:
        if policy is None:
            from dynamem.server.adapters.builtin import BuiltinPolicy

            policy = BuiltinPolicy(allow_sleep=True)
        cfg.setdefault("namespace", "inproc")
        cfg.setdefault("policy_name", "builtin")
        server = PolicyServer(policy, ServerConfig(batching=BatchingConfig(**(batching or {})), **cfg))
        servers.append(server)
        server.start(zenoh=False)
        return server, InProcessTransport(server)

    yield make
    for s in servers:
        s.shutdown()
