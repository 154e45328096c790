"""Zenoh session set-up shared by the server, the clients and the router.

Defaults are the safe ones (docs/design.md, security defaults): explicit endpoints, multicast
scouting off (nothing is announced on the LAN), the server listening on loopback only, requesters in client
mode (peer-mode requesters mesh with each other through gossip, which is pointless traffic for a thin client).
A Zenoh JSON5 config file, if given, is loaded first (TLS certificates, user/password, ...); the explicit
options are written on top of it, so ``--listen`` and ``--connect`` always mean what they say.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ZenohOptions", "open_session", "DEFAULT_ENDPOINT"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """How to open a Zenoh session.

    - ``mode``: ``peer`` (server default), ``client`` (requester default) or ``router``.
    - ``listen``: endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)``.
    - ``connect``: endpoints to connect to (a router, or a peer server).
    - ``config_file``: a Zenoh JSON5 config (TLS, authentication); loaded first.
    - ``multicast_scouting``: off by default; turn on only on a trusted LAN.
    - ``shared_memory``: Zenoh's same-host shared-memory transport. ``None`` (default): on in client mode,
      off in peer and router mode, so a server decides (a link uses shared memory only when both ends enable
      it) and ``dynamem serve --zenoh-shm`` alone turns it on. On, a same-host message over 3 KB travels
      through a shared segment instead of the socket (faster for large observations), but a long-lived
      server keeps every connecting process's 16 MiB segment mapped and locked until it exits
      (docs/operations.md has the measured trade-off).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False
    shared_memory: bool | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"zenoh mode must be one of {_MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"zenoh config file {self.config_file!r} does not exist")

    def to_config(self):
        import zenoh

        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        # Zenoh 1.10 enables shared memory by default: a same-host peer puts every message over 3 KB into its
        # own 16 MiB pool, and the receiving process attaches that segment and keeps it mlocked until it exits,
        # with no setting that detaches it (eclipse-zenoh/zenoh#1700, #2787). For a server that sees a new
        # client process per shard, retry or worker, that is ~17 MB of locked RSS per client process ever seen.
        # So a server (peer/router) leaves it off unless asked; a client keeps it on, which costs it at most one
        # segment per SHM-enabled server it talks to. Always written: the option, not a config file, decides.
        shm = self.mode == "client" if self.shared_memory is None else bool(self.shared_memory)
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
        for key, value in self.extra.items():
            conf.insert_json5(key, json.dumps(value))
        return conf


def open_session(opts: ZenohOptions):
    """Open a Zenoh session; errors name the endpoint that failed."""
    import zenoh

    try:
        return zenoh.open(opts.to_config())
    except Exception as exc:  # zenoh raises a bare ZError
        where = ", ".join(opts.listen or opts.connect) or "default endpoints"
        raise RuntimeError(f"could not open a Zenoh {opts.mode} session on {where}: {exc}") from exc
