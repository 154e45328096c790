"""Transport benchmark: one act round trip through the in-process transport vs over Zenoh, same server logic.

Prints ONE JSON object; both figures are measured in this run on this machine against the builtin backbone
(10x7 chunks, a 16x16 image and an 8-float state):

- ``inproc_rtt_ms``: median ``PolicyClient.act`` through :class:`InProcessTransport` onto a ``PolicyServer``
  started with ``start(zenoh=False)`` in this process (decode, sessions, queue, a worker, encode; no network);
- ``zenoh_rtt_ms``: the same client call over Zenoh onto a real ``dynamem serve`` process on 127.0.0.1;
- ``zenoh_over_inproc``: their ratio.

Usage: ``python bench/transport.py [--calls 300]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from dynamem.client import InProcessTransport, PolicyClient
from dynamem.client.launch import ServerProcess
from dynamem.protocol.transport import ZenohOptions
from dynamem.server.adapters.builtin import BuiltinPolicy
from dynamem.server.daemon import PolicyServer, ServerConfig


def _obs(i: int) -> dict:
    rng = np.random.default_rng(i)
    return {"observation/state": rng.standard_normal(8).astype(np.float32),
            "observation/image": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)}


def _median_ms(client: PolicyClient, calls: int) -> float:
    client.begin()
    for i in range(20):  # warm-up
        client.act(_obs(i))
    times = []
    for i in range(calls):
        t0 = time.perf_counter()
        client.act(_obs(i))
        times.append((time.perf_counter() - t0) * 1e3)
    client.end()
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()

    server = PolicyServer(BuiltinPolicy(), ServerConfig(namespace="bench", policy_name="builtin"))
    server.start(zenoh=False)
    try:
        with PolicyClient("builtin", namespace="bench", transport=InProcessTransport(server)) as c:
            inproc = _median_ms(c, args.calls)
    finally:
        server.shutdown()
    with ServerProcess("builtin") as sp, PolicyClient(sp.name, namespace=sp.namespace,
                      zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,))) as c:
        zen = _median_ms(c, args.calls)
    print(json.dumps({"calls": args.calls, "inproc_rtt_ms": round(inproc, 4), "zenoh_rtt_ms": round(zen, 4),
                      "zenoh_over_inproc": round(zen / inproc, 2)}))


if __name__ == "__main__":
    main()
