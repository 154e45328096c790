"""``cosmos-http``: a Cosmos Policy deploy server as our backbone (``dynamem serve cosmos-http --arg
url=http://gpu-box:8777``).

Cosmos Policy's wire: ``POST /act`` with a json_numpy body whose fields are ``task_description``,
``primary_image``, ``left_wrist_image``, ``right_wrist_image`` and ``proprio``; the reply is ``{"actions":
[chunk rows], "future_image_predictions": ..., "value_prediction": ...}``, and any failure is answered as the JSON
string ``"error"`` with HTTP 200 (so the status code alone never tells). ``--arg encoded=true`` speaks the
double-encoded form instead (Cosmos Policy's deploy server, like OpenVLA's, takes it for clients without
json_numpy): the body is ``{"encoded": <the json_numpy text of the plain body>}`` and the reply a JSON string
holding the json_numpy text of the plain reply (or ``"error"``). Its chunk runs at a lower rate than
our control loop (``upstream_hz``, 10 Hz by default): the adapter interpolates it to ``control_hz`` (linear per
dimension, the gripper dimension held, see ``obsmap.interpolate_chunk``). Each episode holds its own
keep-alive HTTP connection. The value prediction travels in our reply's ``info["upstream"]``. Needs the
``cosmos`` extra (httpx).
"""

from __future__ import annotations

import contextlib
import json
import logging
from typing import Any

from dynamem.protocol import EpisodeContext

from . import flag_arg, register_backbone
from .obsmap import ObsMap, StateField, default_images
from .upstream import RemotePolicy, UpstreamError, json_numpy_dumps, json_numpy_loads, split_urls

__all__ = ["COSMOS_MAP", "CosmosHttpPolicy", "make_cosmos_http"]

log = logging.getLogger("dynamem.server.adapters")

COSMOS_MAP = ObsMap(
    name="cosmos-http",
    images=default_images((224, 224), (("primary_image",), ("left_wrist_image",))),
    state=(StateField(("proprio",)),),
    state_dim=8,
    prompt_dst=("task_description",),
    chunk_len=20,
    action_dim=7,
    control_hz=20.0,
    upstream_hz=10.0,
    hold_dims=(6,),
)
"""Cosmos Policy's single-arm layout: agent view and wrist camera, 8-D proprio, 7-D actions."""

LISTING = {"cosmos-http": ("cosmos", "a Cosmos Policy server (POST /act, json_numpy; chunk interpolated)", COSMOS_MAP)}
"""What ``dynamem serve --list`` shows."""


class CosmosHttpPolicy(RemotePolicy):
    """Our backbone is a Cosmos Policy ``POST /act`` server (see the module docstring)."""

    name = "cosmos-http"

    def __init__(self, urls, obs_map: ObsMap = COSMOS_MAP, encoded: bool = False, **kw: Any):
        import httpx  # noqa: F401 - fail at start-up when the extra is missing

        self.encoded = bool(encoded)
        super().__init__(obs_map, urls, **kw)

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["body_form"] = "encoded" if self.encoded else "plain"
        return d

    def _connect(self, url: str, ctx: EpisodeContext | None) -> Any:
        import httpx

        timeout = httpx.Timeout(self.timeout_s, connect=self.connect_timeout_s)
        return httpx.Client(base_url=url, timeout=timeout, limits=httpx.Limits(max_connections=1),
                            headers={"content-type": "application/json"})

    def _infer(self, client: Any, body: dict[str, Any], ctx: EpisodeContext) -> tuple[Any, dict[str, Any]]:
        import httpx

        url = str(ctx.state[self.name]["url"])
        try:
            text = json_numpy_dumps(body)
            if self.encoded:
                text = json.dumps({"encoded": text})
            with client.stream("POST", "/act", content=text) as r:
                content = bytearray()
                for part in r.iter_bytes():
                    content += part
                    if len(content) > self.max_reply_bytes:
                        raise ValueError(f"a reply over the {self.max_reply_bytes}-byte limit (--arg max_reply_mb)")
                content = bytes(content)
        except httpx.TimeoutException:
            raise UpstreamError(f"the upstream Cosmos Policy server at {url} did not answer within "
                                f"{self.timeout_s:g} s", upstream=url, reason="timeout") from None
        except httpx.ConnectError as exc:
            raise UpstreamError(f"cannot reach the upstream Cosmos Policy server at {url} ({exc}); is it running?",
                                upstream=url, reason="unreachable") from None
        except httpx.HTTPError as exc:
            raise UpstreamError(f"the connection to the upstream Cosmos Policy server at {url} failed "
                                f"({type(exc).__name__})", upstream=url, reason="closed") from None
        try:
            out = json_numpy_loads(content, self.max_reply_bytes) if content else None
            if isinstance(out, str) and out != "error":  # the double-encoded reply: json_numpy text in a string
                out = json_numpy_loads(out, self.max_reply_bytes)
        except ValueError:  # not JSON: an error page
            out = None
        if r.status_code != 200 or out == "error" or not isinstance(out, dict):
            log.error("upstream Cosmos Policy server failed", extra={
                "event": "upstream_error", "upstream": url, "episode_id": ctx.episode_id,
                "status": r.status_code, "body": content[:2000].decode("utf-8", "replace")})
            raise UpstreamError(f"the upstream Cosmos Policy server at {url} failed on this observation (it "
                                f"answered {'error' if out == 'error' else r.status_code}; see this server's log)",
                                upstream=url, reason="upstream_error")
        if "actions" not in out:
            raise ValueError(f"a reply without 'actions' (keys: {sorted(out)})")
        info = {k: out[k] for k in ("value_prediction",) if k in out}
        return list(out["actions"]), info

    def _close(self, client: Any) -> None:
        with contextlib.suppress(Exception):
            client.close()


@register_backbone("cosmos-http")
def make_cosmos_http(url: str = "", timeout_s: float = 10.0, connect_timeout_s: float = 5.0,
                     max_reply_mb: float = 64.0, max_parallel: int = 16, image_size: Any = None,
                     chunk_len: Any = None, action_dim: Any = None, control_hz: Any = None,
                     upstream_hz: Any = None, state_dim: Any = None, encoded: Any = False) -> CosmosHttpPolicy:
    """``--arg url=http://host:port[,http://host2:port]`` (required); ``timeout_s`` per reply; ``encoded=true``:
    the ``{"encoded": ...}`` body form; map overrides:
    ``image_size``, ``chunk_len``, ``action_dim``, ``control_hz``, ``upstream_hz`` (0: no interpolation),
    ``state_dim``."""
    obs_map = COSMOS_MAP.with_overrides(image_size=image_size, chunk_len=chunk_len, action_dim=action_dim,
                                        control_hz=control_hz, upstream_hz=upstream_hz, state_dim=state_dim)
    return CosmosHttpPolicy(split_urls(url, "http", "https"), obs_map, encoded=flag_arg(encoded, "encoded"),
                            timeout_s=float(timeout_s),
                            connect_timeout_s=float(connect_timeout_s), max_reply_mb=float(max_reply_mb),
                            max_parallel=int(max_parallel))
