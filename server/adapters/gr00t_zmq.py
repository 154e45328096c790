"""``gr00t-zmq``: a GR00T policy service as our backbone (``dynamem serve gr00t-zmq --arg
url=tcp://gpu-box:5555``).

GR00T's service is ZMQ REQ/REP: each request is ``{"endpoint": name, "data": ...}`` with the endpoints
``get_action``, ``reset``, ``ping`` and ``get_modality_config``; failures come back as ``{"error": message}``.
``get_action`` takes nested dicts with batch and time axes: ``{"video": {camera: (1, T, H, W, 3) uint8},
"state": {part: (1, T, n) float32}, "language": {key: [[text]]}}`` and answers ``{"action": {part: (1, H, n)}}``;
the adapter concatenates the parts in the map's order into our (H, D) chunk. Each episode holds its own REQ
socket (a REQ socket that timed out cannot be reused: it is closed and the next act opens a new one); a new
socket is checked with ``ping`` (ZMQ connects lazily, so that is how an unreachable service shows) and a new
episode sends ``reset``. At start-up the map is checked against the service's ``get_modality_config``.

Arrays travel in openpi's msgpack_numpy encoding (no pickle). Needs the ``gr00t`` extra (pyzmq).
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

import numpy as np
from dynamem.protocol import EpisodeContext
from dynamem.protocol.observation import IMAGE_KEY, WRIST_IMAGE_KEY

from . import flag_arg, register_backbone
from .obsmap import ImageField, ObsMap, StateField
from .upstream import RemotePolicy, UpstreamError, msgpack_numpy_packed, msgpack_numpy_unpackb, split_urls

__all__ = ["ACTION_PARTS", "GR00T_MAP", "Gr00tZmqPolicy", "make_gr00t_zmq"]

log = logging.getLogger("dynamem.server.adapters")

GR00T_MAP = ObsMap(
    name="gr00t-zmq",
    images=(ImageField(IMAGE_KEY, ("video", "ego_view"), (224, 224), batch_dims=2),
            ImageField(WRIST_IMAGE_KEY, ("video", "wrist_view"), (224, 224), batch_dims=2, required=False)),
    state=(StateField(("state", "eef"), 0, 6, batch_dims=2), StateField(("state", "gripper"), 6, 8, batch_dims=2)),
    state_dim=8,
    prompt_dst=("language", "task"),
    prompt_nest=True,
    chunk_len=16,
    action_dim=7,
    control_hz=20.0,
)
"""A single-arm embodiment: ego and wrist views, eef pose 6 + gripper 2, actions arm 6 + gripper 1."""

LISTING = {"gr00t-zmq": ("gr00t", "a GR00T ZMQ policy service (tcp://; get_action/reset/ping)", GR00T_MAP)}
"""What ``dynamem serve --list`` shows."""

ACTION_PARTS = ("arm", "gripper")
"""``action`` parts of the reply, concatenated in this order."""


class Gr00tZmqPolicy(RemotePolicy):
    """Our backbone is a GR00T ZMQ policy service (see the module docstring)."""

    name = "gr00t-zmq"

    def __init__(self, urls, obs_map: ObsMap = GR00T_MAP, probe: bool = True,
                 action_parts: tuple[str, ...] = ACTION_PARTS, **kw: Any):
        import zmq

        self._zmq = zmq
        self._context = zmq.Context.instance()
        self.action_parts = tuple(action_parts)
        super().__init__(obs_map, urls, **kw)
        if probe:
            for url in self.urls:
                sock = self._connect(url, None)
                try:
                    config = self._call(sock, "get_modality_config", {}, url)
                finally:
                    self._close(sock)
                self._check_config(config, url)
                self.upstream_metadata = config

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["action_parts"] = list(self.action_parts)
        return d

    def _check_config(self, config: Any, url: str) -> None:
        """The map's cameras, state parts and action parts must be modalities the service declares."""
        if not isinstance(config, dict):
            raise UpstreamError(f"the GR00T service at {url} sent a modality config that is not a map",
                                upstream=url, reason="bad_reply")
        wanted = {"video": [f.dst[1] for f in self.obs_map.images], "state": [s.dst[1] for s in self.obs_map.state],
                  "action": list(self.action_parts)}
        for group, names in wanted.items():
            have = set((config.get(group) or {}).get("modality_keys", []))
            missing = [n for n in names if n not in have]
            if missing:
                raise ValueError(f"gr00t-zmq: the service at {url} has no {group} modality {missing} (it declares "
                                 f"{sorted(have)}); change the observation map to its embodiment")

    def _call(self, conn: _Conn, endpoint: str, data: Any, url: str, timeout_s: float | None = None) -> Any:
        zmq = self._zmq
        timeout_ms = int(1000 * (timeout_s or self.timeout_s))
        try:
            with msgpack_numpy_packed({"endpoint": endpoint, "data": data}) as frame:
                # copied into the message (a zero-copy send, copy=False, measured ~0.03 ms slower here)
                conn.sock.send(frame, flags=zmq.NOBLOCK)
            events = dict(conn.poller.poll(timeout_ms))
            if conn.sock in events:
                raw = conn.sock.recv(flags=zmq.NOBLOCK)
            elif conn.monitor in events:
                raise UpstreamError(f"the GR00T service at {url} dropped the connection during {endpoint}",
                                    upstream=url, reason="closed")
            else:
                raise UpstreamError(f"the GR00T service at {url} did not answer {endpoint} within "
                                    f"{timeout_ms / 1000:g} s", upstream=url, reason="timeout")
        except zmq.ZMQError as exc:
            raise UpstreamError(f"the connection to the GR00T service at {url} failed ({exc})", upstream=url,
                                reason="closed") from None
        out = msgpack_numpy_unpackb(raw, self.max_reply_bytes)
        if isinstance(out, dict) and "error" in out:
            log.error("upstream GR00T service failed", extra={"event": "upstream_error", "upstream": url,
                                                              "endpoint": endpoint,
                                                              "upstream_message": str(out["error"])[:4000]})
            raise UpstreamError(f"the GR00T service at {url} failed on {endpoint} (see this server's log)",
                                upstream=url, reason="upstream_error")
        return out

    def _connect(self, url: str, ctx: EpisodeContext | None) -> Any:
        zmq = self._zmq
        sock = self._context.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_reply_bytes)
        monitor = sock.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        poller.register(monitor, zmq.POLLIN)
        sock.connect(url)
        conn = _Conn(sock, monitor, poller)
        try:
            self._call(conn, "ping", {}, url, timeout_s=self.connect_timeout_s)
        except UpstreamError as exc:
            self._close(conn)
            if exc.reason == "timeout":
                raise UpstreamError(f"cannot reach the GR00T service at {url} (no answer to ping within "
                                    f"{self.connect_timeout_s:g} s); is it running?", upstream=url,
                                    reason="unreachable") from None
            raise
        return conn

    def _on_new_episode(self, sock: _Conn, ctx: EpisodeContext) -> None:
        self._call(sock, "reset", {}, str(ctx.state[self.name]["url"]))

    def _infer(self, sock: _Conn, body: dict[str, Any], ctx: EpisodeContext) -> tuple[Any, dict[str, Any]]:
        out = self._call(sock, "get_action", body, str(ctx.state[self.name]["url"]))
        action = out.get("action") if isinstance(out, dict) else None
        if not isinstance(action, dict) or any(p not in action for p in self.action_parts):
            raise ValueError(f"a reply without action parts {list(self.action_parts)}")
        # one concatenation (a part's shape that does not fit raises ValueError: a bad reply); the map's
        # actions_from drops the batch axis and checks the chunk
        return np.concatenate([action[p] for p in self.action_parts], axis=-1), {}

    def _close(self, conn: _Conn) -> None:
        with contextlib.suppress(Exception):
            conn.sock.disable_monitor()
        for sock in (conn.monitor, conn.sock):
            with contextlib.suppress(Exception):
                sock.close(0)


class _Conn:
    """One episode's REQ socket, its disconnect monitor and a poller over both."""

    def __init__(self, sock: Any, monitor: Any, poller: Any):
        self.sock, self.monitor, self.poller = sock, monitor, poller


@register_backbone("gr00t-zmq")
def make_gr00t_zmq(url: str = "", timeout_s: float = 10.0, connect_timeout_s: float = 3.0,
                   max_reply_mb: float = 64.0, max_parallel: int = 16, probe: bool = True,
                   image_size: Any = None, chunk_len: Any = None, action_dim: Any = None,
                   control_hz: Any = None) -> Gr00tZmqPolicy:
    """``--arg url=tcp://host:5555`` (required); ``timeout_s`` per reply; ``probe=false`` skips the start-up
    ``get_modality_config`` check; map overrides: ``image_size``, ``chunk_len``, ``action_dim``, ``control_hz``."""
    obs_map = GR00T_MAP.with_overrides(image_size=image_size, chunk_len=chunk_len, action_dim=action_dim,
                                       control_hz=control_hz)
    try:
        return Gr00tZmqPolicy(split_urls(url, "tcp"), obs_map, probe=flag_arg(probe, "probe"), timeout_s=float(timeout_s),
                              connect_timeout_s=float(connect_timeout_s), max_reply_mb=float(max_reply_mb),
                              max_parallel=int(max_parallel))
    except UpstreamError as exc:
        raise ValueError(f"{exc.message} (start it first, or skip this check with --arg probe=false)") from None
