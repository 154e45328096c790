"""Episode sessions keyed by episode id: created on ``begin``, dropped on ``end``, evicted after an idle TTL.

A session holds the :class:`~dynamem.protocol.EpisodeContext` in which every layer (DynaMem's bank, detector
and frame buffer, a scripted backbone's state) keeps its per-episode state, plus a lock that serialises the
episode's own requests (an episode's steps are causal: two acts of one episode never run at once).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from dynamem.protocol import BasePolicy, EpisodeContext, Overloaded, UnknownEpisode

__all__ = ["EpisodeSession", "SessionStore"]


@dataclass
class EpisodeSession:
    ctx: EpisodeContext
    created: float = field(default_factory=time.monotonic)
    last_used: float = field(default_factory=time.monotonic)
    steps: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def summary(self) -> dict:
        return {"steps": self.steps, "age_s": round(time.monotonic() - self.created, 3)}


class SessionStore:
    """Thread-safe map episode id -> :class:`EpisodeSession`, with the policy's setup_episode/release hooks."""

    def __init__(self, policy: BasePolicy, ttl_s: float = 300.0, max_sessions: int = 1024):
        self.policy = policy
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)
        self._sessions: dict[str, EpisodeSession] = {}
        self._lock = threading.Lock()
        self.evicted = 0
        # ids of episodes that ended or were evicted recently, so errors can say which it was
        self._gone: dict[str, str] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def begin(self, episode_id: str, task=None, seed=None, options=None) -> tuple[EpisodeSession, bool]:
        """Create (or replace) the session; returns (session, replaced)."""
        ctx = EpisodeContext(episode_id, task=task, seed=seed, options=dict(options or {}))
        with self._lock:
            old = self._sessions.get(episode_id)
            if old is None and len(self._sessions) >= self.max_sessions:
                raise Overloaded(f"server holds {self.max_sessions} live episodes (max_sessions); end finished "
                                 "episodes or raise max_sessions")
        if old is not None:
            self._release(old)
        self.policy.setup_episode(ctx)
        sess = EpisodeSession(ctx)
        with self._lock:
            self._sessions[episode_id] = sess
            self._gone.pop(episode_id, None)
        return sess, old is not None

    def get(self, episode_id: str) -> EpisodeSession:
        sess = self._sessions.get(episode_id)
        if sess is None:
            why = self._gone.get(episode_id)
            if why:
                raise UnknownEpisode(f"episode {episode_id!r} {why}; send reset(begin) to start a new episode")
            raise UnknownEpisode(f"episode {episode_id!r} was never begun on this server; send "
                                 "reset(event='begin') before act")
        return sess

    def end(self, episode_id: str) -> EpisodeSession:
        with self._lock:
            sess = self._sessions.pop(episode_id, None)
        if sess is None:
            self.get(episode_id)  # raises the right UnknownEpisode
        self._release(sess)
        self._remember(episode_id, "already ended")
        return sess

    def _release(self, sess: EpisodeSession) -> None:
        with sess.lock:  # waits for an in-flight act of this episode
            self.policy.release(sess.ctx)

    def _remember(self, episode_id: str, why: str) -> None:
        with self._lock:
            self._gone[episode_id] = why
            while len(self._gone) > 4096:
                self._gone.pop(next(iter(self._gone)))

    def evict_idle(self, now: float | None = None) -> list[str]:
        now = time.monotonic() if now is None else now
        with self._lock:
            stale = [eid for eid, s in self._sessions.items()
                     if now - s.last_used > self.ttl_s and not s.lock.locked()]
            victims = [self._sessions.pop(eid) for eid in stale]
        for eid, sess in zip(stale, victims):
            self._release(sess)
            self._remember(eid, f"was evicted after {self.ttl_s:g} s idle (session TTL)")
        self.evicted += len(stale)
        return stale

    def clear(self) -> None:
        with self._lock:
            victims = list(self._sessions.values())
            self._sessions.clear()
        for sess in victims:
            self._release(sess)
