"""``dynamem serve`` and ``dynamem router``.

Flags get long, so everything can also come from a TOML file (``--config server.toml``; a commented example
ships as ``configs/server_example.toml``). A flag given on the command line wins over the file, the file over
the defaults; a key the file does not know is refused with a did-you-mean. Tables: ``[server]`` (the flags
with ``_``; ``ttl_s`` for ``--ttl``), ``[batching]``, ``[backbone]`` (``name`` and the factory's keyword
arguments, like ``--arg``), ``[memory]`` (``memory``, ``encoder``, ``zero_memory``, any MemoryConfig field).
The defaults live in one place each: :class:`ServeConfig` (taken from the daemon's ``ServerConfig``), the
daemon's ``BatchingConfig`` and the memory package's ``MemoryFlags``.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynamem.protocol import Limits, TransportUnavailable
from dynamem.protocol.transport import DEFAULT_ENDPOINT, ZenohOptions

from dynamem.config import ConfigError, check_keys, field_defaults, given, load_toml, merge_into

from .daemon import BatchingConfig, ServerConfig

log = logging.getLogger("dynamem.server")

__all__ = ["ServeConfig", "build_server", "register", "serve_config"]

_SERVER_DEFAULTS = ServerConfig()
_BATCH = field_defaults(BatchingConfig)


@dataclass(frozen=True)
class ServeConfig:
    """Everything ``dynamem serve`` needs, validated. ``[server]`` keys are these field names."""

    name: str | None = None                  # the policy name clients discover (None: the backbone name)
    namespace: str = _SERVER_DEFAULTS.namespace
    server_id: str = _SERVER_DEFAULTS.server_id
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None
    multicast: bool = False
    allow_remote: bool = False               # needed for an all-interfaces listen such as tcp/0.0.0.0:7447
    zenoh_shm: bool = False                  # Zenoh shared memory for same-host clients (docs/operations.md)
    openpi_port: int | None = None           # also serve openpi's websocket protocol on this port
    openpi_host: str = "127.0.0.1"           # a wildcard host needs allow_remote
    ttl_s: float = _SERVER_DEFAULTS.session_ttl_s
    drain_timeout_s: float = _SERVER_DEFAULTS.episode_drain_s  # SIGTERM: live episodes may go on this long
    max_sessions: int = _SERVER_DEFAULTS.max_sessions
    max_payload_mb: float = _SERVER_DEFAULTS.limits.max_payload_bytes / (1024 * 1024)
    log_format: str = "text"
    backbone: str = "builtin"
    backbone_args: Mapping[str, Any] = field(default_factory=dict)
    batching: BatchingConfig = field(default_factory=BatchingConfig)
    memory: Any = None                       # dynamem.memory.cli.MemoryFlags, or None without the package

    def __post_init__(self):
        for name in ("listen", "connect"):
            v = getattr(self, name)
            object.__setattr__(self, name, (v,) if isinstance(v, str) else tuple(v))
        if not self.listen:
            raise ValueError("listen needs at least one endpoint")
        if self.log_format not in ("text", "json"):
            raise ValueError(f"log_format must be text or json, got {self.log_format!r}")
        if not self.ttl_s > 0 or self.max_sessions < 1 or not self.max_payload_mb > 0:
            raise ValueError("ttl_s and max_payload_mb must be > 0 and max_sessions >= 1")
        if not float(self.drain_timeout_s) >= 0:
            raise ValueError(f"drain_timeout_s must be >= 0 s, got {self.drain_timeout_s}")
        if self.openpi_port is not None and not 0 <= int(self.openpi_port) < 65536:
            raise ValueError(f"openpi_port must be a TCP port (0-65535), got {self.openpi_port}")

    @property
    def policy_name(self) -> str:
        return self.name or self.backbone

    def server_config(self) -> ServerConfig:
        zopts = ZenohOptions(mode="peer", listen=self.listen, connect=self.connect,
                             config_file=self.zenoh_config, multicast_scouting=self.multicast,
                             shared_memory=self.zenoh_shm)
        return ServerConfig(policy_name=self.policy_name, namespace=self.namespace, server_id=self.server_id,
                            zenoh=zopts, batching=self.batching, session_ttl_s=float(self.ttl_s),
                            episode_drain_s=float(self.drain_timeout_s),
                            max_sessions=int(self.max_sessions),
                            limits=Limits(max_payload_bytes=int(float(self.max_payload_mb) * 1024 * 1024)))


# [server] key -> argparse dest; [batching] keys are the dests themselves.
_SERVER_KEYS = {"name": "name", "namespace": "namespace", "server_id": "server_id", "listen": "listen",
                "connect": "connect", "zenoh_config": "zenoh_config", "multicast": "multicast", "ttl_s": "ttl",
                "max_sessions": "max_sessions", "max_payload_mb": "max_payload_mb", "log_format": "log_format",
                "zenoh_shm": "zenoh_shm", "allow_remote": "allow_remote", "openpi_port": "openpi_port",
                "openpi_host": "openpi_host", "drain_timeout_s": "drain_timeout"}
_BATCH_KEYS = {k: k for k in _BATCH}
_TABLES = ("server", "batching", "backbone", "memory")


_SERVE_HELP = """Run a policy server: the backbone (DynaMem in front with --memory) over Zenoh request/response.

Every flag can also come from a TOML file, --config FILE (tables [server] [batching] [backbone] [memory]; the
keys are the flag names with '_', ttl_s for --ttl); a flag on the command line wins over the file. Every key,
commented, with its default: configs/server_example.toml.
"""


def _kv(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--arg wants key=value, got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v.strip()


def _memory_cli():
    try:
        from dynamem.memory import cli as memory_cli
    except ImportError:
        return None
    return memory_cli if hasattr(memory_cli, "MemoryFlags") else None


def add_serve_parser(sub) -> None:
    d = ServeConfig()
    p = sub.add_parser("serve", help="run the policy server daemon", description=_SERVE_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("backbone", nargs="?", default=None, help="backbone name (see --list)")
    p.add_argument("--list", action="store_true", help="list the available backbones and exit")
    p.add_argument("--config", type=Path, help="TOML file with [server] [batching] [backbone] [memory] tables; "
                   "see configs/server_example.toml")
    p.add_argument("--name", help="policy name clients discover (default: the backbone name)")
    p.add_argument("--namespace", help=f"key namespace (default: {d.namespace})")
    p.add_argument("--server-id", help="server id in the key expressions (default: host-pid-random)")
    p.add_argument("--listen", action="append", help=f"Zenoh endpoint to listen on (default {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (e.g. a router)")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, user/password), loaded first")
    p.add_argument("--multicast", action="store_true", default=None, help="enable multicast scouting (off)")
    p.add_argument("--allow-remote", action="store_true", default=None,
                   help="allow an all-interfaces --listen such as tcp/0.0.0.0:7447 (refused without it)")
    p.add_argument("--zenoh-shm", action="store_true", default=None,
                   help="enable Zenoh shared memory for same-host clients: faster for large observations, but "
                        "~17 MB locked per client process ever connected (off; see docs/operations.md)")
    p.add_argument("--openpi-port", type=int, help="also speak openpi's websocket protocol on this port "
                   "(openpi_client.WebsocketClientPolicy; one connection = one episode; GET /healthz)")
    p.add_argument("--openpi-host", help=f"host the openpi port binds (default {d.openpi_host}; a wildcard such "
                   "as 0.0.0.0 needs --allow-remote)")
    p.add_argument("--arg", action="append", type=_kv, default=None, metavar="KEY=VALUE",
                   help="backbone factory argument (repeatable)")
    p.add_argument("--max-batch", type=int, help=f"most requests per backbone call (default {_BATCH['max_batch']}; "
                   "1: no batching)")
    p.add_argument("--max-wait-ms", type=float, help=f"batch window (default {_BATCH['max_wait_ms']:g} ms)")
    p.add_argument("--workers", type=int, help=f"concurrent backbone calls (default {_BATCH['workers']})")
    p.add_argument("--queue-capacity", type=int,
                   help=f"queued acts before 'overloaded' (default {_BATCH['queue_capacity']})")
    p.add_argument("--ttl", type=float, help=f"evict episodes idle this many seconds (default {d.ttl_s:g})")
    p.add_argument("--max-sessions", type=int, help=f"most live episodes (default {d.max_sessions})")
    p.add_argument("--drain-timeout", type=float, metavar="S",
                   help="on SIGTERM, withdraw from discovery and keep serving the live episodes until they end, "
                   f"at most S seconds (default {d.drain_timeout_s:g}; 0: stop at once); SIGINT stops at once")
    p.add_argument("--max-payload-mb", type=float,
                   help=f"largest request payload (default {d.max_payload_mb:g} MiB)")
    p.add_argument("--log-format", choices=("text", "json"), help="structured logs: json lines or text")
    mem = _memory_cli()
    if mem is not None:
        mem.add_serve_args(p)
    p.set_defaults(func=run_serve)


def serve_config(args: argparse.Namespace) -> ServeConfig:
    """The typed config of one ``dynamem serve``: flags over ``--config`` file over defaults."""
    where = str(args.config) if getattr(args, "config", None) else "serve"
    conf = load_toml(getattr(args, "config", None), _TABLES)
    batching = merge_into(BatchingConfig, f"{where} [batching]", conf.get("batching", {}),
                          given(args, _BATCH_KEYS))
    bb_table = dict(conf.get("backbone", {}))
    backbone = args.backbone or bb_table.pop("name", None) or "builtin"
    bb_table.pop("name", None)
    mem_cli = _memory_cli()
    memory = None
    if mem_cli is not None:
        try:
            memory = mem_cli.MemoryFlags.from_args(args, conf.get("memory", {}))
        except ValueError as exc:
            raise ConfigError(f"{where} {exc}") from None
    elif conf.get("memory"):
        raise ConfigError(f"{where}: a [memory] table needs the memory package (dynamem.memory)")
    server_table = dict(conf.get("server", {}))
    check_keys(f"{where} [server]", server_table, _SERVER_KEYS)
    flags = given(args, _SERVER_KEYS)
    for key in ("listen", "connect"):  # repeated flags replace the file's list
        if key in flags:
            flags[key] = tuple(flags[key])
    return merge_into(ServeConfig, f"{where} [server]", server_table, flags,
                      {"backbone": backbone, "backbone_args": {**bb_table, **dict(args.arg or [])},
                       "batching": batching, "memory": memory})


def build_server(args):
    """argparse namespace (+ config file) -> PolicyServer (not started)."""
    from .adapters import make_backbone
    from .daemon import PolicyServer, check_listen_endpoints

    cfg = args if isinstance(args, ServeConfig) else serve_config(args)
    check_listen_endpoints(cfg.listen, cfg.allow_remote)
    if cfg.openpi_port is not None:
        from .openpi_door import check_openpi_host

        check_openpi_host(cfg.openpi_host, cfg.openpi_port, cfg.allow_remote)
    policy = make_backbone(cfg.backbone, **dict(cfg.backbone_args))
    if cfg.memory is not None:
        policy = cfg.memory.wrap(policy)
    server = PolicyServer(policy, cfg.server_config())
    if cfg.openpi_port is not None:
        from .openpi_door import OpenpiDoor

        server.add_door(OpenpiDoor(server, cfg.openpi_host, cfg.openpi_port))
    return server


def run_serve(args) -> int:
    from .logs import setup_logging

    if args.list:
        from .adapters.obsmap import list_backbones

        print(list_backbones())
        return 0
    try:
        cfg = serve_config(args)
        setup_logging(cfg.log_format)
        server = build_server(cfg)
    except ValueError as exc:
        raise SystemExit(f"dynamem serve: {exc}") from None
    server.install_signal_handlers()  # before start: a signal during start-up is acted on, not lost
    try:
        server.start()
    except TransportUnavailable as exc:  # e.g. the port is taken, or the config file is refused by Zenoh
        raise SystemExit(f"dynamem serve: {exc}") from None
    except OSError as exc:  # the openpi port is taken or its host is not ours
        server.shutdown()
        raise SystemExit(f"dynamem serve: cannot open --openpi-port {cfg.openpi_port} on {cfg.openpi_host}: "
                         f"{exc}") from None
    openpi = f" and openpi ws://{cfg.openpi_host}:{cfg.openpi_port}" if cfg.openpi_port is not None else ""
    print(f"serving {server.meta.backbone!r} as policy {server.config.policy_name!r} on "
          f"{', '.join(server.config.zenoh.listen)}{openpi} (key {server.keys.token})", flush=True)
    server.serve_forever()
    return 0


_ROUTER_HELP = """Run a Zenoh router: a Python Zenoh session in router mode (there is no zenohd binary to install).

Servers (`dynamem serve ... --connect tcp/HOST:7447`) and clients (`PolicyClient(..., zenoh=ZenohOptions(
mode="client", connect=("tcp/HOST:7447",)))`, `dynamem eval --connect tcp/HOST:7447`) that know only the router
reach each other through it; several `dynamem serve` replicas of one policy behind one router share its key
prefix, and each client picks one per episode (docs/operations.md, "Replicas and failover"). Same safety rules
as `dynamem serve`: loopback by default, an all-interfaces --listen needs --allow-remote, every non-loopback
endpoint is logged, multicast scouting is off.
"""


def add_router_parser(sub) -> None:
    p = sub.add_parser("router", help="run a Zenoh router (a Python session in router mode; no zenohd needed)",
                       description=_ROUTER_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", help="other routers to connect to")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, user/password)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow an all-interfaces --listen such as tcp/0.0.0.0:7447 (refused without it)")
    p.add_argument("--multicast", action="store_true", help="enable multicast scouting (off)")
    p.set_defaults(func=run_router)


def run_router(args) -> int:
    import signal
    import threading

    from dynamem.protocol.transport import open_session

    from dynamem.lifetime import SignalRelay

    from .daemon import check_listen_endpoints
    from .logs import setup_logging

    setup_logging("text")
    stop = threading.Event()
    SignalRelay((signal.SIGTERM, signal.SIGINT), lambda _: stop.set())  # no lock in a signal handler
    try:
        listen = tuple(args.listen or [DEFAULT_ENDPOINT])
        check_listen_endpoints(listen, bool(getattr(args, "allow_remote", False)))
        opts = ZenohOptions(mode="router", listen=listen, connect=tuple(args.connect or ()),
                            config_file=args.zenoh_config, multicast_scouting=bool(getattr(args, "multicast", False)))
    except ValueError as exc:
        raise SystemExit(f"dynamem router: {exc}") from None
    try:
        session = open_session(opts)
    except TransportUnavailable as exc:
        raise SystemExit(f"dynamem router: {exc}") from None
    print(f"zenoh router on {', '.join(opts.listen)} (id {session.info.zid()})", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


def register(sub) -> None:
    add_serve_parser(sub)
    add_router_parser(sub)
