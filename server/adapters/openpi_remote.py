"""``openpi-remote``: any openpi websocket policy server as our backbone (``dynamem serve openpi-remote --arg
url=ws://gpu-box:8000``).

openpi's wire (``openpi_client.WebsocketClientPolicy`` <-> ``WebsocketPolicyServer``): on connect the server
sends one msgpack_numpy frame of metadata; then each binary frame we send is an observation dict and each
binary frame back is ``{"actions": (H, D), "server_timing": {"infer_ms", "prev_total_ms"}, ...}``. When the
upstream policy raises, the server sends its traceback as a *text* frame and closes with 1011: that becomes our
``internal`` error (the traceback goes to this server's log only). openpi has no reset message: one connection
is one episode, so each of our episodes holds its own connection and a new episode connects afresh.

The observation map (``dynamem serve --list``) follows openpi's LIBERO example: ``observation/image``,
``observation/wrist_image`` (224x224, resize with padding), ``observation/state`` (our 8-D proprio state),
``prompt``; the upstream chunk is cut to ``chunk_len`` rows. Needs the ``openpi-remote`` extra (websockets).
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

from dynamem.protocol import EpisodeContext
from dynamem.protocol.observation import STATE_KEY

from . import flag_arg, register_backbone
from .obsmap import ObsMap, StateField, default_images
from .upstream import (
    RemotePolicy,
    UpstreamError,
    msgpack_numpy_packed,
    msgpack_numpy_unpackb,
    split_urls,
)

__all__ = ["OPENPI_MAP", "OpenpiRemotePolicy", "make_openpi_remote"]

log = logging.getLogger("dynamem.server.adapters")

OPENPI_MAP = ObsMap(
    name="openpi-remote",
    images=default_images((224, 224), (("observation/image",), ("observation/wrist_image",))),
    state=(StateField((STATE_KEY,)),),
    state_dim=8,
    prompt_dst=("prompt",),
    chunk_len=10,
    action_dim=7,
    control_hz=20.0,
)
"""openpi's LIBERO observation layout (examples/libero/main.py in openpi)."""

LISTING = {"openpi-remote": ("openpi-remote", "any openpi websocket policy server (ws://; metadata frame, msgpack_numpy)", OPENPI_MAP)}
"""What ``dynamem serve --list`` shows."""

_TRACEBACK_LOG_CHARS = 4000


class OpenpiRemotePolicy(RemotePolicy):
    """Our backbone is an openpi ``WebsocketPolicyServer`` (see the module docstring)."""

    name = "openpi-remote"

    def __init__(self, urls, obs_map: ObsMap = OPENPI_MAP, probe: bool = True, **kw: Any):
        import websockets.sync.client  # noqa: F401 - fail at start-up when the extra is missing

        super().__init__(obs_map, urls, **kw)
        if probe:
            for url in self.urls:
                conn = self._connect(url, None)
                self._close(conn)

    def _connect(self, url: str, ctx: EpisodeContext | None) -> Any:
        import websockets
        from websockets.sync.client import connect

        try:
            # entered by hand: the connection outlives this call (held per episode, closed on release)
            ws = connect(url, open_timeout=self.connect_timeout_s, close_timeout=1.0, compression=None,
                         max_size=self.max_reply_bytes).__enter__()
        except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as exc:
            raise UpstreamError(f"cannot reach the upstream openpi server at {url} ({type(exc).__name__}: "
                                f"{exc}); is it running?", upstream=url, reason="unreachable") from None
        try:
            frame = ws.recv(timeout=self.timeout_s)
            if isinstance(frame, str):
                raise TypeError("its first frame is text, not the msgpack metadata frame")
            metadata = msgpack_numpy_unpackb(frame, self.max_reply_bytes)
            if not isinstance(metadata, dict):
                raise TypeError(f"its metadata frame is a {type(metadata).__name__}, not a map")
        except Exception as exc:  # noqa: BLE001 - every failure here means: not an openpi server we can use
            ws.close()
            reason = "timeout" if isinstance(exc, TimeoutError) else "bad_reply"
            raise UpstreamError(f"the upstream at {url} did not send openpi's metadata frame ({exc})",
                                upstream=url, reason=reason) from None
        if not self.upstream_metadata:
            self.upstream_metadata = metadata
        return ws

    def _infer(self, ws: Any, body: dict[str, Any], ctx: EpisodeContext) -> tuple[Any, dict[str, Any]]:
        import websockets

        url = str(ctx.state[self.name]["url"])
        try:
            with msgpack_numpy_packed(body) as frame:
                ws.send(frame)
            reply = ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise UpstreamError(f"the upstream openpi server at {url} did not answer within {self.timeout_s:g} s",
                                upstream=url, reason="timeout") from None
        except websockets.exceptions.ConnectionClosed as exc:
            code = exc.rcvd.code if exc.rcvd is not None else None
            raise UpstreamError(f"the upstream openpi server at {url} closed the connection (code {code}); the "
                                "next act connects again", upstream=url, reason="closed") from None
        except OSError as exc:
            raise UpstreamError(f"the connection to the upstream openpi server at {url} failed ({exc})",
                                upstream=url, reason="closed") from None
        if isinstance(reply, str):
            log.error("upstream openpi server failed", extra={
                "event": "upstream_error", "upstream": url, "episode_id": ctx.episode_id,
                "upstream_traceback": reply[-_TRACEBACK_LOG_CHARS:]})
            raise UpstreamError(f"the upstream openpi server at {url} failed on this observation (it closed with "
                                "1011; its traceback is in this server's log)", upstream=url,
                                reason="upstream_error")
        out = msgpack_numpy_unpackb(reply, self.max_reply_bytes)
        if not isinstance(out, dict) or "actions" not in out:
            raise ValueError(f"a reply without 'actions' (keys: {sorted(map(str, out)) if isinstance(out, dict) else type(out).__name__})")
        info = {k: out[k] for k in ("server_timing", "policy_timing") if k in out}
        return out["actions"], info

    def _close(self, ws: Any) -> None:
        with contextlib.suppress(Exception):
            ws.close()




@register_backbone("openpi-remote")
def make_openpi_remote(url: str = "", timeout_s: float = 10.0, connect_timeout_s: float = 5.0,
                       max_reply_mb: float = 64.0, max_parallel: int = 16, probe: bool = True,
                       image_size: Any = None, chunk_len: Any = None, action_dim: Any = None,
                       control_hz: Any = None, frames: Any = None, state_dim: Any = None) -> OpenpiRemotePolicy:
    """``--arg url=ws://host:8000[,ws://host2:8000]`` (required); ``timeout_s`` per upstream reply;
    ``probe=false`` skips the start-up connection check; map overrides: ``image_size``, ``chunk_len``,
    ``action_dim``, ``control_hz``, ``frames``, ``state_dim``."""
    obs_map = OPENPI_MAP.with_overrides(image_size=image_size, chunk_len=chunk_len, action_dim=action_dim,
                                        control_hz=control_hz, frames=frames, state_dim=state_dim)
    try:
        return OpenpiRemotePolicy(split_urls(url, "ws", "wss"), obs_map, probe=flag_arg(probe, "probe"),
                                  timeout_s=float(timeout_s), connect_timeout_s=float(connect_timeout_s),
                                  max_reply_mb=float(max_reply_mb), max_parallel=int(max_parallel))
    except UpstreamError as exc:
        raise ValueError(f"{exc.message} (start it first, or skip this check with --arg probe=false)") from None
