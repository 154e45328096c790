"""``dreamzero-ws``: a DreamZero websocket server as our backbone (``dynamem serve dreamzero-ws --arg
url=ws://gpu-box:8000``).

DreamZero's wire (RoboArena style, msgpack_numpy frames): on connect the server sends a config frame
(``needs_session_id``, ``image_resolution``, ``action_space``, ...); every message we send carries ``endpoint``
(``"infer"`` or ``"reset"``) and ``session_id``: a new session id resets the upstream's per-episode state
(DreamZero keeps a video context), so the session id is our episode id and each episode starts clean; at
episode end the adapter sends ``reset`` for it, so the upstream frees that context. The
observation is DROID's layout: two exterior cameras as multi-frame stacks (T, H, W, 3) at the server's
resolution, the wrist camera, 7 joint positions and the gripper position; the reply is a bare (N, 8) array
(7 joint actions + gripper). A failure is a text frame (logged here, never forwarded) and a closed connection.
Needs the ``dreamzero`` extra (websockets).
"""

from __future__ import annotations

import logging
from typing import Any

from dynamem.protocol import EpisodeContext
from dynamem.protocol.observation import IMAGE_KEY, JOINT_POS_KEY, WRIST_IMAGE_KEY

from . import flag_arg, register_backbone
from .obsmap import ImageField, ObsMap, StateField
from .openpi_remote import OpenpiRemotePolicy
from .upstream import (
    UpstreamError,
    msgpack_numpy_packb,
    msgpack_numpy_packed,
    msgpack_numpy_unpackb,
    split_urls,
)

__all__ = ["DREAMZERO_MAP", "DreamZeroPolicy", "make_dreamzero_ws"]

log = logging.getLogger("dynamem.server.adapters")

_RES = (180, 320)
DREAMZERO_MAP = ObsMap(
    name="dreamzero-ws",
    images=(ImageField(IMAGE_KEY, ("observation/exterior_image_0_left",), _RES, frames=2),
            ImageField(IMAGE_KEY, ("observation/exterior_image_1_left",), _RES, frames=2),
            ImageField(WRIST_IMAGE_KEY, ("observation/wrist_image_left",), _RES, required=False)),
    state=(StateField(("observation/joint_position",), 0, 7, src=JOINT_POS_KEY),
           StateField(("observation/gripper_position",), 6, 7)),
    state_dim=8,
    prompt_dst=("prompt",),
    chunk_len=10,
    action_dim=8,
    control_hz=15.0,
)
"""DROID's layout: our agent view feeds both exterior cameras (a two-camera rig maps its second camera there),
our gripper qpos[0] is the gripper position."""

LISTING = {"dreamzero-ws": ("dreamzero", "a DreamZero websocket server (session_id = episode id)", DREAMZERO_MAP)}
"""What ``dynamem serve --list`` shows."""


class DreamZeroPolicy(OpenpiRemotePolicy):
    """Our backbone is a DreamZero websocket server (see the module docstring)."""

    name = "dreamzero-ws"

    def _infer(self, ws: Any, body: dict[str, Any], ctx: EpisodeContext) -> tuple[Any, dict[str, Any]]:
        import websockets

        url = str(ctx.state[self.name]["url"])
        msg = {**body, "endpoint": "infer", "session_id": ctx.episode_id}
        try:
            with msgpack_numpy_packed(msg) as frame:
                ws.send(frame)
            reply = ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise UpstreamError(f"the upstream DreamZero server at {url} did not answer within {self.timeout_s:g} s",
                                upstream=url, reason="timeout") from None
        except (websockets.exceptions.ConnectionClosed, OSError):
            raise UpstreamError(f"the upstream DreamZero server at {url} closed the connection; the next act "
                                "connects again", upstream=url, reason="closed") from None
        if isinstance(reply, str):
            log.error("upstream DreamZero server failed", extra={
                "event": "upstream_error", "upstream": url, "episode_id": ctx.episode_id,
                "upstream_message": reply[-4000:]})
            raise UpstreamError(f"the upstream DreamZero server at {url} failed on this observation (see this "
                                "server's log)", upstream=url, reason="upstream_error")
        out = msgpack_numpy_unpackb(reply, self.max_reply_bytes)
        if isinstance(out, dict):
            if "actions" not in out:
                raise ValueError(f"a reply map without 'actions' (keys: {sorted(map(str, out))})")
            return out["actions"], {}
        return out, {"session_id": ctx.episode_id}


    def _on_episode_end(self, ws: Any, url: str, episode_id: str) -> None:
        """``reset`` for the episode's session id: the upstream frees its video context."""
        ws.send(msgpack_numpy_packb({"endpoint": "reset", "session_id": episode_id}))
        ws.recv(timeout=min(self.timeout_s, 5.0))


@register_backbone("dreamzero-ws")
def make_dreamzero_ws(url: str = "", timeout_s: float = 30.0, connect_timeout_s: float = 5.0,
                      max_reply_mb: float = 64.0, max_parallel: int = 16, probe: bool = True,
                      image_size: Any = None, frames: Any = None, chunk_len: Any = None,
                      action_dim: Any = None, control_hz: Any = None) -> DreamZeroPolicy:
    """``--arg url=ws://host:port`` (required); ``timeout_s`` per reply (a video model is slow); map overrides:
    ``image_size`` (default 180x320), ``frames`` (stack depth, default 2), ``chunk_len``, ``action_dim``,
    ``control_hz``."""
    obs_map = DREAMZERO_MAP.with_overrides(image_size=image_size, frames=frames, chunk_len=chunk_len,
                                           action_dim=action_dim, control_hz=control_hz)
    if obs_map.images[2].frames != 1:  # the wrist camera is a single frame
        imgs = obs_map.images
        from dataclasses import replace

        obs_map = replace(obs_map, images=(imgs[0], imgs[1], replace(imgs[2], frames=1)))
    try:
        return DreamZeroPolicy(split_urls(url, "ws", "wss"), obs_map, probe=flag_arg(probe, "probe"),
                               timeout_s=float(timeout_s), connect_timeout_s=float(connect_timeout_s),
                               max_reply_mb=float(max_reply_mb), max_parallel=int(max_parallel))
    except UpstreamError as exc:
        raise ValueError(f"{exc.message} (start it first, or skip this check with --arg probe=false)") from None
