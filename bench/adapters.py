"""Remote-adapter overhead: each adapter vs calling the same upstream directly, in the same run.

Prints ONE JSON object. For each remote adapter (openpi-remote, cosmos-http, dreamzero-ws, gr00t-zmq) one
upstream process is started on 127.0.0.1 (openpi's real ``WebsocketPolicyServer``, or the contract fake of the
others, ``tests/adapters/upstream_fakes.py``; they compute a chunk in microseconds, so every ratio here is the
worst case: against a real VLA's 50-500 ms of inference the same added milliseconds vanish). The observation is
two 224x224 RGB cameras, an 8-D state and a prompt.

- ``direct_ms``: median of what a caller of the upstream does without dynamem: put the observation in the
  upstream's layout itself (:func:`direct_body`; resizing with openpi-client's ``image_tools.resize_with_pad``
  where the upstream's resolution differs) and call the upstream's own client (openpi-client's
  ``WebsocketClientPolicy``; httpx + the json-numpy package; websockets + openpi's msgpack_numpy; a pyzmq REQ
  socket + msgpack_numpy); ``direct_prebuilt_ms``: the client call alone, the body built once beforehand;
- ``adapter_ms``: median of ``adapter.act(obs, ctx)`` on our observation: the map (resize, stacks, state
  layout), our codec, the per-episode connection, the reply check; ``ratio`` = adapter_ms / direct_ms
  (target <= 1.1); ``ratio_vs_prebuilt`` = adapter_ms / direct_prebuilt_ms;
- with ``--before REF`` (a git commit, e.g. ``HEAD~1``): the adapters as they were at REF (``server/adapters``
  extracted from git and imported as a package of their own) as a fourth path in the same rotation:
  ``adapter_before_ms`` and ``ratio_before`` (its median per-round ratio over the same direct baseline), so a
  change's before and after come from one run;
- with ``--served``: ``served_ms``, a ``PolicyClient`` act through a real ``dynamem serve <adapter>`` process
  (Zenoh hop + server), and ``served_added_ms`` = served_ms - direct_ms.

The three paths alternate call by call in a rotating order; each ratio is the median over rounds of the round's adapter median over
the round's baseline median (``ratio_per_round`` lists them), so drift on a shared machine hits all alike.

Usage: ``python bench/adapters.py [--calls 200] [--rounds 5] [--served] [--only openpi,cosmos] [--before REF]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "tests", "adapters"))
sys.path.insert(0, os.path.join(ROOT, "tests"))

from upstream_fakes import start_fake

ADAPTERS = {"openpi": ("openpi-remote", 10), "cosmos": ("cosmos-http", 10), "dreamzero": ("dreamzero-ws", 10),
            "gr00t": ("gr00t-zmq", 16)}


def make_obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32),
            "observation/joint_pos": rng.standard_normal(7).astype(np.float32),
            "prompt": "pick up the block"}


# ------------------------------------------------------------------ the upstreams' own clients
def direct_client(kind: str, url: str):
    """-> call(body) doing one request with the upstream's own client stack."""
    from openpi_client import msgpack_numpy

    if kind == "openpi":
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        pol = WebsocketClientPolicy(host=url)
        return pol.infer, lambda: pol._ws.close()
    if kind == "cosmos":
        import httpx
        import json_numpy

        client = httpx.Client(base_url=url, timeout=30)

        def call(body):
            return json_numpy.loads(client.post("/act", content=json_numpy.dumps(body)).content)

        return call, client.close
    if kind == "dreamzero":
        from websockets.sync.client import connect

        ws = connect(url, compression=None, max_size=None).__enter__()
        ws.recv()  # config frame

        def call(body):
            ws.send(msgpack_numpy.packb({**body, "endpoint": "infer", "session_id": "direct"}))
            return msgpack_numpy.unpackb(ws.recv())

        return call, ws.close
    if kind == "gr00t":
        import zmq

        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.connect(url)

        def call(body):
            sock.send(msgpack_numpy.packb({"endpoint": "get_action", "data": body}))
            return msgpack_numpy.unpackb(sock.recv())

        return call, lambda: sock.close(0)
    raise ValueError(kind)


def direct_body(kind: str, obs: dict) -> dict:
    """What a caller of the upstream writes itself to put our observation in the upstream's layout, with the
    upstream ecosystem's own tool (openpi-client's ``image_tools.resize_with_pad``) where sizes differ."""
    from openpi_client import image_tools

    img, wrist, state = obs["observation/image"], obs["observation/wrist_image"], obs["observation/state"]
    if kind == "openpi":
        return {"observation/image": img, "observation/wrist_image": wrist, "observation/state": state,
                "prompt": obs["prompt"]}
    if kind == "cosmos":
        return {"primary_image": img, "left_wrist_image": wrist, "proprio": state,
                "task_description": obs["prompt"]}
    if kind == "dreamzero":
        ext = image_tools.resize_with_pad(img, 180, 320)
        stack = np.stack([ext, ext])
        return {"observation/exterior_image_0_left": stack, "observation/exterior_image_1_left": stack,
                "observation/wrist_image_left": image_tools.resize_with_pad(wrist, 180, 320),
                "observation/joint_position": obs["observation/joint_pos"][:7],
                "observation/gripper_position": state[6:7], "prompt": obs["prompt"]}
    if kind == "gr00t":
        return {"video": {"ego_view": img[None, None], "wrist_view": wrist[None, None]},
                "state": {"eef": state[None, None, :6], "gripper": state[None, None, 6:8]},
                "language": {"task": [[obs["prompt"]]]}}
    raise ValueError(kind)


def load_adapters_at(ref: str) -> tuple[str, str]:
    """``server/adapters`` as of git ``ref``, importable as its own package; -> (package name, temp dir)."""
    import importlib.util
    import io
    import re
    import subprocess
    import tarfile
    import tempfile

    tmp = tempfile.mkdtemp(prefix="dynamem-adapters-at-")
    data = subprocess.run(["git", "-C", ROOT, "archive", ref, "server/adapters"], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(tmp, filter="data")
    pkg = "dynamem_adapters_at_" + re.sub(r"\W", "_", ref)
    where = os.path.join(tmp, "server", "adapters")
    spec = importlib.util.spec_from_file_location(pkg, os.path.join(where, "__init__.py"),
                                                  submodule_search_locations=[where])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[pkg] = mod
    spec.loader.exec_module(mod)
    return pkg, tmp


def make_backbone_at(pkg: str, backbone: str, **kw):
    """The factory of ``backbone`` from the package :func:`load_adapters_at` made (its own registry)."""
    import importlib

    importlib.import_module(f"{pkg}.{backbone.replace('-', '_')}")
    return sys.modules[pkg]._FACTORIES[backbone](**kw)


def timed(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def bench_one(kind: str, calls: int, rounds: int, served: bool, before: str | None = None) -> dict:
    from dynamem.protocol import EpisodeContext
    from dynamem.server.adapters import make_backbone

    backbone, horizon = ADAPTERS[kind]
    fake = start_fake(kind, horizon=horizon)
    try:
        policy = make_backbone(backbone, url=fake.url, timeout_s=30)
        ctx = EpisodeContext(f"bench-{kind}")
        policy.setup_episode(ctx)
        obs = make_obs()
        prebuilt = direct_body(kind, obs)
        call, close = direct_client(kind, fake.url)
        paths = {"direct": lambda: call(direct_body(kind, obs)), "adapter": lambda: policy.act(obs, ctx),
                 "bare": lambda: call(prebuilt)}
        old = None
        if before is not None:
            old = make_backbone_at(before, backbone, url=fake.url, timeout_s=30)
            old_ctx = EpisodeContext(f"bench-{kind}-before")
            old.setup_episode(old_ctx)
            paths["before"] = lambda: old.act(obs, old_ctx)
        for _ in range(10):  # warm every path
            for fn in paths.values():
                fn()
        names = list(paths)
        times: dict[str, list[float]] = {k: [] for k in paths}
        ratios: dict[str, list[float]] = {k: [] for k in ("direct", "bare", "before_direct")}
        for _ in range(rounds):
            per = {k: [] for k in paths}
            for i in range(calls):  # the paths alternate call by call, in a rotating order: drift and the
                j = i % len(names)  # position in the cycle hit all alike
                for k in names[j:] + names[:j]:
                    per[k] += timed(paths[k], 1)
            med = {k: statistics.median(v) for k, v in per.items()}
            ratios["direct"].append(med["adapter"] / med["direct"])
            ratios["bare"].append(med["adapter"] / med["bare"])
            if "before" in med:
                ratios["before_direct"].append(med["before"] / med["direct"])
            for k, v in per.items():
                times[k] += v
        close()
        policy.release(ctx)
        d, a, b = (statistics.median(times[k]) for k in ("direct", "adapter", "bare"))
        res = {"direct_ms": round(d, 3), "adapter_ms": round(a, 3),
               "ratio": round(statistics.median(ratios["direct"]), 3), "added_ms": round(a - d, 3),
               "direct_prebuilt_ms": round(b, 3),
               "ratio_vs_prebuilt": round(statistics.median(ratios["bare"]), 3), "calls": calls * rounds,
               "ratio_per_round": [round(r, 3) for r in ratios["direct"]]}
        if old is not None:
            old.release(old_ctx)
            old.close()
            ob = statistics.median(times["before"])
            res.update({"adapter_before_ms": round(ob, 3), "added_before_ms": round(ob - d, 3),
                        "ratio_before": round(statistics.median(ratios["before_direct"]), 3),
                        "ratio_before_per_round": [round(r, 3) for r in ratios["before_direct"]]})
        if served:
            res.update(bench_served(backbone, fake.url, obs, calls, d))
        return res
    finally:
        fake.kill()


def bench_served(backbone: str, url: str, obs: dict, calls: int, direct_ms: float) -> dict:
    from serverprocs import make_client, start_server

    sp = start_server(backbone, "--arg", f"url={url}", "--max-batch", "1")
    try:
        with make_client(sp, timeout_s=30) as c:
            c.begin()
            for _ in range(10):
                c.act(obs)
            served = statistics.median(timed(lambda: c.act(obs), calls))
        return {"served_ms": round(served, 3), "served_added_ms": round(served - direct_ms, 3)}
    finally:
        sp.stop()


def subprocess_out(cmd: list[str]) -> str:
    import subprocess

    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=200, help="calls per round and path")
    p.add_argument("--rounds", type=int, default=5, help="alternating rounds")
    p.add_argument("--served", action="store_true", help="also time a PolicyClient through dynamem serve")
    p.add_argument("--only", default=",".join(ADAPTERS), help="comma-separated subset of " + ",".join(ADAPTERS))
    p.add_argument("--before", metavar="REF", help="also time the adapters as of this git commit, same run")
    a = p.parse_args(argv)
    out = {"obs": "2 x 224x224x3 uint8 + 8-D state + prompt", "target_ratio": 1.1, "adapters": {}}
    pkg, tmp = load_adapters_at(a.before) if a.before else (None, None)
    if a.before:
        out["before"] = subprocess_out(["git", "-C", ROOT, "rev-parse", "--short", a.before])
    try:
        for kind in [k.strip() for k in a.only.split(",") if k.strip()]:
            out["adapters"][ADAPTERS[kind][0]] = bench_one(kind, a.calls, a.rounds, a.served, pkg)
    finally:
        if tmp is not None:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    out["max_ratio"] = max(v["ratio"] for v in out["adapters"].values())
    out["max_ratio_vs_prebuilt"] = max(v["ratio_vs_prebuilt"] for v in out["adapters"].values())
    out["meets_target"] = out["max_ratio"] <= out["target_ratio"]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
