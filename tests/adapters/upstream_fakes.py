"""Upstream backbone servers for the remote-adapter tests and bench/adapters.py, run as subprocesses on
127.0.0.1: ``python tests/adapters/upstream_fakes.py KIND --port P``.

- ``openpi``: openpi's own ``WebsocketPolicyServer`` (the published ``openpi-server`` package) serving a small
  policy object; not a fake of the wire, the real server.
- ``cosmos``: CONTRACT FAKE of Cosmos Policy's ``POST /act`` (FastAPI + uvicorn, json_numpy bodies).
- ``dreamzero``: CONTRACT FAKE of DreamZero's websocket server (RoboArena-style config frame, ``endpoint``
  infer/reset, ``session_id``, bare (N, 8) array replies), on the ``websockets`` package.
- ``gr00t``: CONTRACT FAKE of GR00T's ZMQ REQ/REP policy service (``get_action``, ``reset``, ``ping``,
  ``get_modality_config``) on pyzmq.

Every fake computes the same deterministic chunk from what it received (:func:`reference_chunk`), so a test can
check that an action came from its own observation. Behaviour is steered by the prompt (the task text):

- ``"boom"``: the upstream policy raises (each fake answers the way its upstream answers errors);
- ``"die"``: the upstream process exits in the middle of the request;
- ``"wait:<path>"``: the upstream holds the request until the file ``<path>`` exists (bounded to 60 s).

A fake writes a line ``ready`` on stdout when it serves.
"""


import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

GATE_LIMIT_S = 60.0


def reference_chunk(image: np.ndarray | None, state: np.ndarray, prompt: str, horizon: int, dim: int,
                    calls: int = 0) -> np.ndarray:
    """The fakes' policy: row i, column j = state[j % len(state)] + 0.01 * i + mean(image) / 255 + calls."""
    state = np.asarray(state, np.float32).ravel()
    base = float(np.asarray(image, np.float64).mean() / 255.0) if image is not None else 0.0
    cols = state[np.arange(dim) % max(1, state.size)] if state.size else np.zeros(dim, np.float32)
    return (cols[None, :] + 0.01 * np.arange(horizon, dtype=np.float32)[:, None] + base + calls).astype(np.float32)


def steer(prompt: str) -> None:
    """Apply the prompt's behaviour (module docstring)."""
    if prompt == "boom":
        raise RuntimeError("fake upstream policy failed on purpose (prompt 'boom')")
    if prompt == "die":
        os._exit(3)
    if prompt.startswith("wait:"):
        gate = Path(prompt[5:])
        deadline = time.monotonic() + GATE_LIMIT_S
        while not gate.exists() and time.monotonic() < deadline:
            time.sleep(0.01)


def _ready() -> None:
    print("ready", flush=True)


# ------------------------------------------------------------------------------------------------ openpi
def run_openpi(port: int, horizon: int, dim: int) -> None:
    from openpi_client import base_policy
    from openpi_server import WebsocketPolicyServer

    class SmallPolicy(base_policy.BasePolicy):
        def infer(self, obs: dict) -> dict:
            prompt = str(obs.get("prompt", ""))
            steer(prompt)
            actions = reference_chunk(obs.get("observation/image"), obs["observation/state"], prompt, horizon, dim)
            return {"actions": actions, "policy_timing": {"infer_ms": 0.1}}

    server = WebsocketPolicyServer(SmallPolicy(), host="127.0.0.1", port=port,
                                   metadata={"fake": "small policy on openpi-server", "action_horizon": horizon})
    import threading

    def announce():
        import urllib.request

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                    if r.status == 200:
                        _ready()
                        return
            except OSError:
                time.sleep(0.02)

    threading.Thread(target=announce, daemon=True).start()
    server.serve_forever()


# ------------------------------------------------------------------------------------------------ cosmos
def run_cosmos(port: int, horizon: int, dim: int) -> None:
    """CONTRACT FAKE of Cosmos Policy's deploy server: ``POST /act`` with a json_numpy body, reply ``{"actions":
    [chunk rows], "future_image_predictions": ..., "value_prediction": float}``; or the double-encoded form (for
    clients without json_numpy): the body ``{"encoded": <json_numpy text>}`` (its only key), answered with a JSON
    *string* holding the json_numpy text of the reply. Any failure is answered as the JSON string "error" with
    HTTP 200. ``GET /healthz`` counts the requests of each form (``{"ok", "plain", "encoded"}``)."""
    import json_numpy
    import uvicorn
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse, Response

    app = FastAPI()
    stats = {"calls": 0, "plain": 0, "encoded": 0}

    @app.post("/act")
    async def act(request: Request):
        try:
            payload = json_numpy.loads(await request.body())
            double_encode = isinstance(payload, dict) and "encoded" in payload
            if double_encode:
                assert len(payload) == 1, "the encoded form has only the key 'encoded'"
                payload = json_numpy.loads(payload["encoded"])
            stats["encoded" if double_encode else "plain"] += 1
            prompt = str(payload.get("task_description", ""))
            import asyncio

            if prompt.startswith("wait:"):
                await asyncio.to_thread(steer, prompt)
            else:
                steer(prompt)
            stats["calls"] += 1
            actions = reference_chunk(payload["primary_image"], payload["proprio"], prompt, horizon, dim)
            body = {"actions": [row for row in actions], "future_image_predictions": {},
                    "value_prediction": np.float32(0.5)}
            if double_encode:
                return JSONResponse(json_numpy.dumps(body))
            return Response(json_numpy.dumps(body), media_type="application/json")
        except Exception:  # noqa: BLE001 - Cosmos Policy answers every failure this way
            return JSONResponse("error")

    @app.get("/healthz")
    async def health():
        return {"ok": True, "plain": stats["plain"], "encoded": stats["encoded"]}

    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    import threading

    def announce():
        deadline = time.monotonic() + 30
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        _ready()

    threading.Thread(target=announce, daemon=True).start()
    server.run()


# ------------------------------------------------------------------------------------------------ dreamzero
def run_dreamzero(port: int, horizon: int, dim: int) -> None:
    """CONTRACT FAKE of DreamZero's websocket server: on connect a config frame (msgpack_numpy)
    ``{"needs_session_id": True, "action_space": ..., "image_resolution": ...}``; each message carries
    ``endpoint`` ("infer" | "reset") and ``session_id``; a new session_id resets that session's state (here a
    call counter added to the chunk, so a test sees resets); ``infer`` replies with a bare (N, 8) array,
    ``reset`` with ``{"reset": True}``; a failure is answered as a text frame and the connection closed."""
    import asyncio

    from openpi_client import msgpack_numpy
    from websockets.asyncio.server import serve

    sessions: dict[str, int] = {}

    async def handler(ws):
        packer = msgpack_numpy.Packer()
        await ws.send(packer.pack({"needs_session_id": True, "action_space": "joint_position",
                                   "image_resolution": [180, 320], "n_external_cameras": 2,
                                   "needs_wrist_camera": True, "fake": "dreamzero contract fake",
                                   "live_sessions": sorted(sessions)}))
        async for frame in ws:
            try:
                msg = msgpack_numpy.unpackb(frame)
                sid = str(msg["session_id"])
                if msg.get("endpoint") == "reset":
                    sessions.pop(sid, None)
                    await ws.send(packer.pack({"reset": True}))
                    continue
                prompt = str(msg.get("prompt", ""))
                if prompt.startswith("wait:"):
                    await asyncio.to_thread(steer, prompt)
                else:
                    steer(prompt)
                calls = sessions.get(sid, 0)
                sessions[sid] = calls + 1
                stack = msg["observation/exterior_image_0_left"]  # (T, H, W, 3)
                actions = reference_chunk(stack[-1], np.concatenate([msg["observation/joint_position"],
                                                                     msg["observation/gripper_position"]]),
                                          prompt, horizon, 8, calls=0)
                await ws.send(packer.pack(actions))
            except Exception as exc:  # noqa: BLE001
                await ws.send(f"dreamzero fake error: {exc!r}")
                await ws.close(code=1011, reason="internal error")
                return

    async def main():
        async with serve(handler, "127.0.0.1", port, compression=None, max_size=None):
            _ready()
            await asyncio.get_running_loop().create_future()

    asyncio.run(main())


# ------------------------------------------------------------------------------------------------ gr00t
def run_gr00t(port: int, horizon: int, dim: int) -> None:
    """CONTRACT FAKE of GR00T's policy service (``gr00t.eval.service``): a ZMQ REP socket; requests
    ``{"endpoint": name, "data": {...}}`` msgpack_numpy-encoded; ``get_action`` takes nested
    ``{"video": {cam: (1, T, H, W, 3)}, "state": {part: (1, T, n)}, "language": {key: [[text]]}}`` and answers
    ``{"action": {part: (1, H, n)}}`` (here ``arm`` 6 + ``gripper`` 1); ``reset`` / ``ping`` /
    ``get_modality_config``; failures are answered ``{"error": message}``. One request at a time (REP)."""
    import zmq
    from openpi_client import msgpack_numpy

    config = {"video": {"delta_indices": [0], "modality_keys": ["ego_view", "wrist_view"]},
              "state": {"delta_indices": [0], "modality_keys": ["eef", "gripper"]},
              "action": {"delta_indices": list(range(horizon)), "modality_keys": ["arm", "gripper"]},
              "language": {"delta_indices": [0], "modality_keys": ["task"]}}
    ctx = zmq.Context()
    sock = ctx.socket(zmq.REP)
    sock.bind(f"tcp://127.0.0.1:{port}")
    _ready()
    while True:
        raw = sock.recv()
        try:
            req = msgpack_numpy.unpackb(raw)
            ep = req.get("endpoint")
            if ep == "ping":
                out = {"status": "ok"}
            elif ep == "reset":
                out = {"reset": True}
            elif ep == "get_modality_config":
                out = config
            elif ep == "get_action":
                data = req["data"]
                prompt = str(data["language"]["task"][0][0])
                steer(prompt)
                state = np.concatenate([data["state"]["eef"][0, -1], data["state"]["gripper"][0, -1]])
                a = reference_chunk(data["video"]["ego_view"][0, -1], state, prompt, horizon, 7)
                out = {"action": {"arm": a[None, :, :6], "gripper": a[None, :, 6:]}}
            else:
                out = {"error": f"unknown endpoint {ep!r}"}
        except Exception as exc:  # noqa: BLE001 - GR00T's service answers errors as {"error": ...}
            out = {"error": f"{type(exc).__name__}: {exc}"}
        sock.send(msgpack_numpy.packb(out))


class FakeProc:
    """A running fake: ``url`` to point an adapter at, ``stop()`` / ``kill()``."""

    def __init__(self, kind: str, port: int, proc):
        self.kind, self.port, self.proc = kind, port, proc
        scheme = {"openpi": "ws", "dreamzero": "ws", "cosmos": "http", "gr00t": "tcp"}[kind]
        self.url = f"{scheme}://127.0.0.1:{port}"

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except Exception:  # noqa: BLE001
                self.proc.kill()
                self.proc.wait(5)


def start_fake(kind: str, port: "int | None" = None, horizon: int = 10, dim: int = 7,
               timeout_s: float = 60.0) -> FakeProc:
    """Start a fake in a subprocess on 127.0.0.1 and wait (bounded) for its ``ready`` line."""
    import selectors
    import socket
    import subprocess

    if port is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, __file__, kind, "--port", str(port), "--horizon", str(horizon),
                             "--dim", str(dim)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    lines = []
    try:
        while time.monotonic() < deadline:
            if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                break
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.strip() == "ready":
                return FakeProc(kind, port, proc)
    finally:
        sel.close()
    proc.kill()
    proc.wait(5)
    raise RuntimeError(f"fake {kind} upstream did not start:\n{''.join(lines)}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("kind", choices=("openpi", "cosmos", "dreamzero", "gr00t"))
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--dim", type=int, default=7)
    a = p.parse_args(argv)
    {"openpi": run_openpi, "cosmos": run_cosmos, "dreamzero": run_dreamzero, "gr00t": run_gr00t}[a.kind](
        a.port, a.horizon, a.dim)


if __name__ == "__main__":
    sys.exit(main())
