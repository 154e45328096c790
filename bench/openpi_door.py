"""The openpi front door's cost: act latency through ``dynamem serve --openpi-port`` vs the same backbone through
our Zenoh client vs served by openpi's own server, in the same run.

Prints ONE JSON object. The backbone is our ``builtin`` policy (a deterministic numpy MLP, ~0.1 ms), served
three ways on 127.0.0.1, each driven by one client in this process, one episode each:

- ``openpi_direct``: openpi's published ``WebsocketPolicyServer`` (``openpi-server``) serving the same builtin
  policy object (``infer(obs) -> {"actions": policy.act(obs).actions}``) in its own process, called with
  openpi's ``WebsocketClientPolicy``: what the backbone costs with no dynamem at all;
- ``door``: ``dynamem serve builtin --openpi-port N``, called with the same unmodified ``WebsocketClientPolicy``;
- ``zenoh``: the same server process, called with our ``PolicyClient`` over Zenoh.

The observation is openpi's LIBERO layout: two 224x224 RGB cameras, an 8-D state and a prompt. The three paths
alternate call by call in a rotating order; each ratio is the median over rounds of the round's median over
the round's ``openpi_direct`` median (``door_vs_direct``, ``zenoh_vs_direct``), plus ``door_vs_zenoh``. The
backbone is microseconds, so the ratios are the serving stacks' overhead in the worst case; a real VLA's
50-500 ms of inference hides them.

Usage: ``python bench/openpi_door.py [--calls 200] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CHUNK = 10


def make_obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32),
            "prompt": "put the bowl on the plate"}


def serve_direct(port: int) -> None:
    """openpi's own server in front of our builtin policy (this file run with ``--serve-direct PORT``)."""
    from dynamem.server.adapters import make_backbone
    from openpi_client import base_policy
    from openpi_server import WebsocketPolicyServer

    policy = make_backbone("builtin", chunk_len=CHUNK)

    class Builtin(base_policy.BasePolicy):
        def infer(self, obs: dict) -> dict:
            return {"actions": policy.act(obs).actions}

    print("ready", flush=True)
    WebsocketPolicyServer(Builtin(), host="127.0.0.1", port=port, metadata={"bench": "builtin"}).serve_forever()


def _wait_healthz(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    import urllib.request

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the openpi server exited with {proc.returncode}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError("the openpi server did not answer /healthz")


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def run(calls: int, rounds: int) -> dict:
    from dynamem.client import PolicyClient
    from dynamem.client.launch import ServerProcess, free_port
    from dynamem.protocol.transport import ZenohOptions
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    direct_port, door_port = free_port(), free_port()
    direct = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--serve-direct", str(direct_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    sp = ServerProcess("builtin", "--arg", f"chunk_len={CHUNK}", "--openpi-port", str(door_port), "--max-batch", "1")
    clients: list = []
    try:
        sp.start(timeout_s=90)
        _wait_healthz(direct_port, direct)
        obs = make_obs()
        to_direct = WebsocketClientPolicy("127.0.0.1", direct_port)
        to_door = WebsocketClientPolicy("127.0.0.1", door_port)
        zc = PolicyClient("builtin", namespace=sp.namespace, discover_timeout_s=10.0, timeout_s=30.0,
                          zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)))
        clients = [to_direct, to_door, zc]
        zc.begin(task=obs["prompt"])
        paths = {"openpi_direct": lambda: to_direct.infer(obs), "door": lambda: to_door.infer(obs),
                 "zenoh": lambda: zc.act(obs)}
        # the same backbone answers all three: the same chunk for the same observation
        a, b, c = to_direct.infer(obs)["actions"], to_door.infer(obs)["actions"], zc.act(obs).actions
        same = bool(np.array_equal(a, b) and np.array_equal(a, c))
        for _ in range(20):
            for fn in paths.values():
                fn()
        names = list(paths)
        times: dict[str, list[float]] = {k: [] for k in names}
        ratios: dict[str, list[float]] = {"door_vs_direct": [], "zenoh_vs_direct": [], "door_vs_zenoh": []}
        for _ in range(rounds):
            per: dict[str, list[float]] = {k: [] for k in names}
            for i in range(calls):
                j = i % len(names)
                for k in names[j:] + names[:j]:
                    per[k].append(timed(paths[k]))
            med = {k: statistics.median(v) for k, v in per.items()}
            ratios["door_vs_direct"].append(med["door"] / med["openpi_direct"])
            ratios["zenoh_vs_direct"].append(med["zenoh"] / med["openpi_direct"])
            ratios["door_vs_zenoh"].append(med["door"] / med["zenoh"])
            for k, v in per.items():
                times[k] += v
        zc.end()
        out: dict = {"obs": "2 x 224x224x3 uint8 + 8-D state + prompt", "backbone": "builtin", "calls": calls * rounds,
                     "same_actions": same}
        for k in names:
            out[f"{k}_ms"] = round(statistics.median(times[k]), 3)
        for k, v in ratios.items():
            out[k] = round(statistics.median(v), 3)
            out[f"{k}_per_round"] = [round(r, 3) for r in v]
        out["door_added_ms"] = round(out["door_ms"] - out["openpi_direct_ms"], 3)
        return out
    finally:
        for c in clients:
            with contextlib.suppress(Exception):  # best effort at exit; openpi's client has no close()
                c.close() if hasattr(c, "close") else c._ws.close()
        sp.stop()
        direct.kill()
        direct.wait(10)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=200, help="calls per round and path")
    p.add_argument("--rounds", type=int, default=5, help="alternating rounds")
    p.add_argument("--serve-direct", type=int, metavar="PORT", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.serve_direct:
        serve_direct(a.serve_direct)
        return 0
    print(json.dumps(run(a.calls, a.rounds), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
