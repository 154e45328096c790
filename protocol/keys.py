"""Key expressions (docs/design.md).

Per server::

    <root>/<ns>/<policy>/<server_id>/meta | act | reset | health     queryables
    <root>/<ns>/<policy>/<server_id>                                   liveliness token: takes new episodes
    <root>/<ns>/<policy>/<server_id>/live                              liveliness token: serving (kept while a
                                                                       draining server finishes its episodes)

``root`` is ``dynamem``; ``ns`` separates deployments sharing one Zenoh network (default ``default``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["ROOT", "ServerKeys", "check_name", "policy_selector"]

ROOT = "dynamem"
ENDPOINTS = ("meta", "act", "reset", "health")
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_name(kind: str, value: str) -> str:
    """Names become key-expression chunks: no '/', '*', '$', '?', '#' or spaces."""
    if not _NAME.match(value or ""):
        raise ValueError(f"{kind} {value!r} must match [A-Za-z0-9_.-]+ (it becomes a Zenoh key chunk)")
    return value


@dataclass(frozen=True)
class ServerKeys:
    ns: str
    policy: str
    server_id: str

    def __post_init__(self) -> None:
        check_name("namespace", self.ns)
        check_name("policy name", self.policy)
        check_name("server id", self.server_id)

    @property
    def token(self) -> str:
        return f"{ROOT}/{self.ns}/{self.policy}/{self.server_id}"

    @property
    def live_token(self) -> str:
        """Declared from start to the end of shutdown; the token above is withdrawn first when the server drains
        (no new episodes, its live ones finish). Discovery (``policy_selector``) sees only the token above."""
        return f"{self.token}/live"

    def endpoint(self, name: str) -> str:
        if name not in ENDPOINTS:
            raise ValueError(f"unknown endpoint {name!r}; one of {ENDPOINTS}")
        return f"{self.token}/{name}"

    @classmethod
    def from_token(cls, key: str) -> ServerKeys:
        parts = str(key).split("/")
        if len(parts) != 4 or parts[0] != ROOT:
            raise ValueError(f"not a dynamem liveliness token: {key!r}")
        return cls(parts[1], parts[2], parts[3])


def policy_selector(ns: str, policy: str | None = None) -> str:
    """Liveliness selector for every server of ``policy`` (or of every policy) in ``ns``."""
    check_name("namespace", ns)
    if policy is None:
        return f"{ROOT}/{ns}/*/*"
    return f"{ROOT}/{ns}/{check_name('policy name', policy)}/*"
