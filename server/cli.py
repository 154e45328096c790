"""``dynamem serve`` and ``dynamem router``.

Flags get long, so everything can also come from a TOML file (``--config server.toml``); a flag given on the
command line wins over the file, the file over the defaults::

    [server]
    name = "builtin"                 # the policy name clients discover
    namespace = "default"
    listen = ["tcp/127.0.0.1:7447"]
    connect = []
    allow_remote = false             # needed for an all-interfaces listen such as tcp/0.0.0.0:7447
    zenoh_shm = false                # Zenoh shared memory for same-host clients (docs/operations.md)
    zenoh_config = "zenoh-tls.json5" # TLS / user-password, passed to Zenoh as is
    ttl_s = 300
    [batching]
    max_batch = 16
    max_wait_ms = 2.0
    workers = 4
    [backbone]                       # keyword arguments of the backbone factory
    width = 64
    [memory]                         # see `dynamem serve --help` (memory flags)
"""

from __future__ import annotations

import argparse
import logging
import tomllib
from pathlib import Path

from dynamem.protocol import Limits
from dynamem.protocol.transport import DEFAULT_ENDPOINT, ZenohOptions

log = logging.getLogger("dynamem.server")

_SERVER_KEYS = {"name": "name", "namespace": "namespace", "server_id": "server_id", "listen": "listen",
                "connect": "connect", "zenoh_config": "zenoh_config", "multicast": "multicast", "ttl_s": "ttl",
                "max_sessions": "max_sessions", "max_payload_mb": "max_payload_mb", "log_format": "log_format",
                "zenoh_shm": "zenoh_shm", "allow_remote": "allow_remote"}
_BATCH_KEYS = {"max_batch": "max_batch", "max_wait_ms": "max_wait_ms", "workers": "workers",
               "queue_capacity": "queue_capacity"}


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
    return memory_cli if hasattr(memory_cli, "add_serve_args") else None


def add_serve_parser(sub) -> None:
    p = sub.add_parser("serve", help="run the policy server daemon", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("backbone", nargs="?", default=None, help="backbone name (see --list)")
    p.add_argument("--list", action="store_true", help="list the available backbones and exit")
    p.add_argument("--config", type=Path, help="TOML file with [server] [batching] [backbone] [memory] tables")
    p.add_argument("--name", help="policy name clients discover (default: the backbone name)")
    p.add_argument("--namespace", help="key namespace (default: default)")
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
    p.add_argument("--arg", action="append", type=_kv, default=None, metavar="KEY=VALUE",
                   help="backbone factory argument (repeatable)")
    p.add_argument("--max-batch", type=int, help="most requests per backbone call (default 16; 1: no batching)")
    p.add_argument("--max-wait-ms", type=float, help="batch window (default 2 ms)")
    p.add_argument("--workers", type=int, help="concurrent backbone calls (default 4)")
    p.add_argument("--queue-capacity", type=int, help="queued acts before 'overloaded' (default 256)")
    p.add_argument("--ttl", type=float, help="evict episodes idle this many seconds (default 300)")
    p.add_argument("--max-sessions", type=int, help="most live episodes (default 1024)")
    p.add_argument("--max-payload-mb", type=float, help="largest request payload (default 32 MiB)")
    p.add_argument("--log-format", choices=("text", "json"), help="structured logs: json lines or text")
    mem = _memory_cli()
    if mem is not None:
        mem.add_serve_args(p)
    p.set_defaults(func=run_serve)


def _merge(args, table: dict, keymap: dict) -> None:
    for k, v in table.items():
        if k not in keymap:
            raise SystemExit(f"config: unknown key {k!r}; known: {sorted(keymap)}")
        if getattr(args, keymap[k], None) is None:
            setattr(args, keymap[k], v)


def build_server(args):
    """argparse namespace (+ config file) -> PolicyServer (not started)."""
    from .adapters import make_backbone
    from .daemon import BatchingConfig, PolicyServer, ServerConfig, check_listen_endpoints

    conf = tomllib.loads(args.config.read_text()) if getattr(args, "config", None) else {}
    _merge(args, conf.get("server", {}), _SERVER_KEYS)
    _merge(args, conf.get("batching", {}), _BATCH_KEYS)
    bb_table = dict(conf.get("backbone", {}))
    backbone = args.backbone or bb_table.pop("name", None) or "builtin"
    bb_table.pop("name", None)
    bb_kwargs = {**bb_table, **dict(args.arg or [])}
    policy = make_backbone(backbone, **bb_kwargs)
    mem = _memory_cli()
    if mem is not None:
        if conf.get("memory") and hasattr(mem, "merge_config"):
            mem.merge_config(args, conf["memory"])
        policy = mem.wrap_from_args(policy, args)
    limits = Limits(max_payload_bytes=int(float(args.max_payload_mb) * 1024 * 1024)) if args.max_payload_mb \
        else Limits()
    listen = tuple(args.listen or [DEFAULT_ENDPOINT])
    check_listen_endpoints(listen, bool(args.allow_remote))
    zopts = ZenohOptions(mode="peer", listen=listen,
                         connect=tuple(args.connect or ()), config_file=args.zenoh_config,
                         multicast_scouting=bool(args.multicast), shared_memory=bool(args.zenoh_shm))
    b = BatchingConfig(**{k: getattr(args, v) for k, v in _BATCH_KEYS.items() if getattr(args, v) is not None})
    cfg = ServerConfig(policy_name=args.name or backbone, namespace=args.namespace or "default",
                       server_id=args.server_id or "", zenoh=zopts, batching=b,
                       session_ttl_s=float(args.ttl) if args.ttl is not None else 300.0,
                       max_sessions=int(args.max_sessions or 1024), limits=limits)
    return PolicyServer(policy, cfg)


def run_serve(args) -> int:
    from .adapters import available_backbones
    from .logs import setup_logging

    if args.list:
        print("\n".join(available_backbones()))
        return 0
    setup_logging(args.log_format or "text")
    try:
        server = build_server(args)
    except ValueError as exc:
        raise SystemExit(f"dynamem serve: {exc}") from None
    server.start()
    print(f"serving {server.meta.backbone!r} as policy {server.config.policy_name!r} on "
          f"{', '.join(server.config.zenoh.listen)} (key {server.keys.token})", flush=True)
    server.serve_forever()
    return 0


def add_router_parser(sub) -> None:
    p = sub.add_parser("router", help="run a Zenoh router (a Python session in router mode; no zenohd needed)")
    p.add_argument("--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", help="other routers to connect to")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config file (TLS, user/password)")
    p.set_defaults(func=run_router)


def run_router(args) -> int:
    import signal
    import threading

    from dynamem.protocol.transport import open_session

    from .logs import setup_logging

    setup_logging("text")
    opts = ZenohOptions(mode="router", listen=tuple(args.listen or [DEFAULT_ENDPOINT]),
                        connect=tuple(args.connect or ()), config_file=args.zenoh_config)
    session = open_session(opts)
    print(f"zenoh router on {', '.join(opts.listen)} (id {session.info.zid()})", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


def register(sub) -> None:
    add_serve_parser(sub)
    add_router_parser(sub)
