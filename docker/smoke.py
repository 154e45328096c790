"""The image's smoke check, run by a RUN step of docker/Dockerfile's ``smoke`` stage (inside the build).

Starts ``dynamem serve builtin`` on a free loopback port, waits until it answers its meta, then one episode
through the thin client (begin, 6 steps through ActionChunkBroker(replan=5): 2 queries, end) and stops the
server. Where the image has the sim extra, also a two-episode ``dynamem eval`` (an embedded scripted server,
real robosuite at 32 px, 10 steps), and where it has the ray extra the same plan with ``--ray local``: the two
runs' outcomes must agree. Exit code 0 only when every check passed.
"""

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from dynamem.client import ActionChunkBroker, PolicyClient
from dynamem.client.launch import ServerProcess
from dynamem.protocol.transport import ZenohOptions


def main() -> int:
    t0 = time.perf_counter()
    with ServerProcess("builtin") as sp:
        client = PolicyClient(sp.name, namespace=sp.namespace, timeout_s=20.0, discover_timeout_s=20.0,
                              zenoh=ZenohOptions(mode="client", connect=(sp.endpoint,)))
        try:
            broker = ActionChunkBroker(client, replan=5)
            broker.begin(task="smoke", seed=0)
            obs = {"observation/state": np.ones(8, np.float32)}
            for _ in range(6):
                action = broker.step(obs)
                assert action.shape == (7,), action.shape
            assert broker.queries == 2, broker.queries
            ended = broker.end()
            assert ended["steps"] == 2, ended
            policy = client.get_server_metadata()["policy"]
        finally:
            client.close()
    print(f"smoke: dynamem serve builtin on {sp.endpoint} answered policy {policy!r}, 2 act round trips, "
          f"{time.perf_counter() - t0:.1f} s")
    if importlib.util.find_spec("robosuite") is None:
        print("smoke: no sim extra in this image: dynamem eval not run")
        return 0
    plan = ["--serve", "scripted", "--policy", "scripted", "--tasks", "PickPlace", "--seeds", "0-1", "--horizon",
            "10", "--image-size", "32", "--cameras", "agentview", "--video", "none", "--progress", "none"]
    with tempfile.TemporaryDirectory() as d:
        local = _eval(plan, Path(d) / "local", "--shards", "1")
        if importlib.util.find_spec("ray") is None:
            print("smoke: no ray extra in this image: dynamem eval --ray not run")
            return 0
        ray = _eval(plan, Path(d) / "ray", "--ray", "local", "--ray-cpus", "1")
        assert local == ray, (local, ray)
    return 0


def _eval(plan: list[str], out: Path, *mode: str) -> list:
    """Run one ``dynamem eval`` and return its records' outcomes, sorted."""
    t0 = time.perf_counter()
    env = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "eval", *plan, *mode, "-o", str(out)],
                         capture_output=True, text=True, env=env, timeout=600, check=False)
    if res.returncode != 0:
        print(res.stdout[-3000:], res.stderr[-3000:], file=sys.stderr)
        raise SystemExit(f"smoke: dynamem eval {' '.join(mode)} exited with {res.returncode}")
    recs = []
    for p in sorted((out / "results").glob("*.jsonl")):
        recs += [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    got = sorted((r["task"], r["seed"], r["steps"], r["stages_completed"], r["completion_steps"]) for r in recs)
    assert len(got) == 2, got
    print(f"smoke: dynamem eval {' '.join(mode)}: {len(got)} episodes of PickPlace, {time.perf_counter() - t0:.1f} s")
    return got


if __name__ == "__main__":
    sys.exit(main())
