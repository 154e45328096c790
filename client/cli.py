"""``dynamem info``: the meta of every server discovered on the Zenoh network."""

from __future__ import annotations

import argparse
import json
from typing import Any

from dynamem.protocol.transport import DEFAULT_ENDPOINT, ZenohOptions


def register(sub: Any) -> None:
    p = sub.add_parser("info", help="print the meta of every discovered server")
    p.add_argument("--namespace", default="default")
    p.add_argument("--policy", default=None, help="only servers of this policy name")
    p.add_argument("--connect", action="append", help=f"endpoint to connect to (default {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config file")
    p.add_argument("--timeout", type=float, default=2.0)
    p.add_argument("--json", action="store_true", help="one JSON object per server")
    p.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    import sys

    from dynamem.protocol import (
        DEFAULT_LIMITS,
        DynamemError,
        Health,
        Meta,
        TransportUnavailable,
        decode_message,
    )

    from .transport import ZenohTransport

    opts = ZenohOptions(mode="client", connect=tuple(args.connect or [DEFAULT_ENDPOINT]),
                        config_file=args.zenoh_config)
    try:
        transport = ZenohTransport.open(opts, limits=DEFAULT_LIMITS)
    except TransportUnavailable as exc:
        print(f"dynamem info: {exc}; is `dynamem serve` (or a router) running there?", file=sys.stderr)
        return 1
    try:
        servers = transport.discover(args.namespace, args.policy, args.timeout)
        if not servers:
            print(f"no servers found in namespace {args.namespace!r} via {list(opts.connect)}")
            return 1
        for keys in servers:
            try:
                meta: Meta = decode_message(transport.request(keys, "meta", b"", args.timeout), Meta,
                                            DEFAULT_LIMITS)
            except DynamemError as exc:
                print(f"{keys.token}: no meta reply ({exc})")
                continue
            if args.json:
                print(json.dumps(meta.to_wire(), default=str))
            else:
                spec = meta.spec
                print(f"{keys.token}\n  backbone {meta.backbone}  fingerprint {meta.fingerprint}\n"
                      f"  chunk ({spec.chunk_len}, {spec.action_dim}) @ {spec.control_hz:g} Hz  memory "
                      f"{spec.memory or '-'} {json.dumps(dict(meta.memory)) if meta.memory else ''}\n"
                      f"  observation {', '.join(spec.observation) or '(anything)'}\n"
                      f"  batching {json.dumps(dict(meta.batching))}")
                try:  # replicas: what a client's pick compares
                    h = decode_message(transport.request(keys, "health", b"", args.timeout), Health,
                                       DEFAULT_LIMITS)
                    print(f"  health {h.status}  episodes {h.episodes}  queue {h.queue_depth}  "
                          f"served {h.served}  up {h.uptime_s:.0f} s")
                except DynamemError as exc:
                    print(f"  health: no reply ({exc})")
    finally:
        transport.close()
    return 0
