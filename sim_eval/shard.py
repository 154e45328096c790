"""One shard worker: the thin-client loop over this shard's unrecorded work items.

Each arm gets a PolicyClient (arms reaching the same endpoints share one Zenoh session); each episode runs
through :class:`~dynamem.sim_eval.rollout.EpisodeRunner` and is appended to the shard's results file as soon
as it ends. Progress goes to a tqdm bar (interactive) or JSON lines on stdout (under a ``dynamem eval --shards``
parent, which reads them), one object per event: ``start`` (items, done, todo), ``begin`` (an episode starts),
``episode`` (it was recorded), ``retry`` (an infrastructure failure: the episode starts over on another
replica), ``error`` (it raised; left unrecorded for ``--resume``), ``fatal`` (a server cannot be reached: the
one-line reason and fix), ``end``.

Infrastructure failures are not policy failures. An episode whose server goes away or stops answering
(``ServerGone``, ``RequestTimeout``, ``EpisodeLost``, ``NoServerFound``) or refuses it (``overloaded``: draining
or full) is run again from its start (the env reset to the same seed, a fresh episode id) on another replica
when there is one, at most ``plan.max_retries`` times; each failure is noted in ``logs/errors-<i>-of-<N>.jsonl``
(``kind: "infrastructure"``), and the record that finally lands carries ``retries`` (how many attempts
failed) and ``infra_failures`` (their server ids and errors). An episode that exhausts its retries is an
``error``: left unrecorded, so ``--resume`` runs it.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from dynamem.protocol.errors import EpisodeLost, NoServerFound, Overloaded, RequestTimeout, ServerGone

from .plan import EvalPlan, shard_file, shard_items, work_items
from .results import ResultsWriter, episode_key, read_run
from .rollout import ArmSpec, EpisodeRunner, paired_seeds, video_dir, write_video

__all__ = ["INFRA_ERRORS", "ChunksTooShort", "ServerUnreachable", "ShardFatal", "is_infra_failure", "run_shard"]

log = logging.getLogger("dynamem.sim_eval")


class _Progress:
    """Progress for one shard: a tqdm bar (interactive) or JSON lines on stdout (under a parent)."""

    def __init__(self, mode: str, total: int, desc: str):
        self.mode, self.bar = mode, None
        if mode == "bar":
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True)
            except ImportError:  # pragma: no cover
                self.mode = "none"

    def event(self, **ev) -> None:
        if self.mode == "jsonl":
            sys.stdout.write(json.dumps(ev) + "\n")
            sys.stdout.flush()
        elif self.bar is not None and ev.get("event") == "episode":
            self.bar.update(1)
            self.bar.set_postfix_str(f"{ev['task']} s{ev['seed']} {ev['arm']}: "
                                     f"{'ok' if ev['success'] else 'fail'} {ev['steps']} st")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class ShardFatal(RuntimeError):
    """Nothing of this shard can run, for one reason whose fix applies to every episode (a ``fatal`` progress
    event, exit code 3). ``str()`` and :meth:`line` are one line with the fix."""

    def line(self, embedded: bool = True) -> str:
        return str(self)


class ChunksTooShort(ShardFatal):
    """``--lead`` (async broker) needs chunks of at least replan + lead actions; this arm's server sends fewer."""

    def __init__(self, policy: str, chunk_len: int, replan: int, lead: int):
        self.policy, self.chunk_len, self.replan, self.lead = policy, chunk_len, replan, lead
        super().__init__(
            f"--lead {lead} (async) needs chunks of >= replan + lead = {replan + lead} actions, but policy "
            f"{policy!r} sends chunks of {chunk_len}; use --lead 0 (sync), or a smaller --replan / --lead "
            f"(replan + lead <= {chunk_len})")


class ServerUnreachable(ShardFatal):
    """A shard cannot reach the server of one of its arms. ``str()`` is one line with both fixes (start a
    server, or let ``dynamem eval`` start one); :meth:`line` leaves the second out where it cannot apply."""

    def __init__(self, policy: str, endpoints: tuple[str, ...], cause: str):
        self.policy, self.endpoints, self.cause = policy, endpoints, cause
        super().__init__(self.line())

    def line(self, embedded: bool = True) -> str:
        from .plan import DEFAULT_ENDPOINT

        listen = "" if self.endpoints[0] == DEFAULT_ENDPOINT else f" --listen {self.endpoints[0]}"
        fix = f"start one first (`dynamem serve {self.policy}{listen}`)"
        if embedded:
            fix += f" or let the run start it (`--serve {self.policy}`)"
        return f"no server for policy {self.policy!r} at {', '.join(self.endpoints)} ({self.cause}); {fix}"


def _unreachable(arm: ArmSpec, endpoints: tuple[str, ...], exc: Exception) -> ServerUnreachable:
    cause = " ".join(str(exc).split())
    cause = cause.split(" at /", 1)[0]  # Zenoh appends the Rust source location
    if len(cause) > 160:
        cause = cause[:157] + "..."
    return ServerUnreachable(arm.policy, endpoints, cause)


def _clients(plan: EvalPlan, arms: Iterable[ArmSpec]):
    """One connected PolicyClient per arm; arms reaching the same endpoints share one Zenoh session.

    Raises :class:`ServerUnreachable` (after closing what it opened) when a server cannot be reached, and
    :class:`ChunksTooShort` when the plan's async broker (``rollout.lead``) needs longer chunks than a server's.
    """
    from dynamem.client import ClientConfig, PolicyClient
    from dynamem.protocol import TransportError
    from dynamem.protocol.transport import ZenohOptions, open_session

    sessions: dict[tuple, Any] = {}
    clients: dict[str, Any] = {}
    try:
        for arm in arms:
            eps = plan.endpoints_for(arm.policy)
            try:
                if eps not in sessions:
                    sessions[eps] = open_session(ZenohOptions(mode="client", connect=eps))
                cfg = ClientConfig(policy=arm.policy, namespace=plan.namespace,
                                   zenoh=ZenohOptions(mode="client", connect=eps), timeout_s=plan.timeout_s,
                                   discover_timeout_s=max(plan.timeout_s, 20.0),
                                   request_options=dict(arm.options))
                c = PolicyClient(cfg, session=sessions[eps])
                clients[arm.name] = c
                c.connect()
            except (RuntimeError, TransportError) as exc:
                raise _unreachable(arm, eps, exc) from exc
            r = plan.rollout
            if r.lead and c.spec.chunk_len < r.replan + r.lead:
                raise ChunksTooShort(arm.policy, int(c.spec.chunk_len), r.replan, r.lead)
    except BaseException:
        _close(clients, list(sessions.values()))
        raise
    return clients, list(sessions.values())


def _close(clients: dict[str, Any], sessions: list) -> None:
    for c in clients.values():
        try:
            c.close()
        except Exception as exc:  # noqa: BLE001 - closing anyway
            log.debug("closing a client failed: %s", exc)
    for s in sessions:
        s.close()


# A failure of the serving side, not of the policy: the episode is worth running again (elsewhere).
INFRA_ERRORS: tuple[type[BaseException], ...] = (ServerGone, RequestTimeout, EpisodeLost, NoServerFound, Overloaded)


def is_infra_failure(exc: BaseException) -> bool:
    """True for a failure of the serving infrastructure (the server went away, stopped answering or refused
    the episode), as opposed to a policy or environment failure: the episode is worth running again."""
    return isinstance(exc, INFRA_ERRORS)


def _existing_videos(run_dir: Path, arm: str, task: str) -> set[str]:
    d = video_dir(run_dir, arm, task)
    out = set()
    if d.is_dir():
        for p in d.glob("seed*-*.mp4"):
            out.add(p.stem.rsplit("-", 1)[1])
    return out


def _todo(plan: EvalPlan, run_dir: Path, shard: int, num_shards: int,
          max_episodes: int | None) -> tuple[list, list]:
    """(this shard's items, those not yet recorded in any results file of the run, at most max_episodes)."""
    mine = shard_items(work_items(plan), shard, num_shards)
    done = {episode_key(r) for _, r in read_run(run_dir)}
    todo = [it for it in mine if (it[2], it[0], it[1]) not in done]
    return mine, todo if max_episodes is None else todo[:max_episodes]


class _Episodes:
    """This shard's open clients, env runner and results file; runs and records one item at a time."""

    def __init__(self, plan: EvalPlan, run_dir: Path, shard: int, num_shards: int, arm_names: Iterable[str],
                 on_retry=None):
        from dynamem.sim_eval.backbones import wants_privileged

        self.plan, self.run_dir, self.shard, self.num_shards = plan, run_dir, shard, num_shards
        self.on_retry = on_retry  # called with (task, seed, arm, attempt dict) before each retry
        self.arms = {a.name: a for a in plan.arms}
        self.clients, self.sessions = _clients(plan, [self.arms[n] for n in arm_names])
        self.privileged = {name: wants_privileged(c.spec) for name, c in self.clients.items()}
        self.runner = EpisodeRunner(plan.rollout)
        self.writer = ResultsWriter(run_dir / "results" / shard_file(shard, num_shards))

    def run(self, task: str, seed: int, arm_name: str) -> dict:
        """One episode (run again from its start on another replica after an infrastructure failure, at most
        ``plan.max_retries`` times), its video if the run still wants one, its record appended durably."""
        client = self.clients[arm_name]
        failures: list[dict] = []
        while True:
            try:
                rec = self._attempt(task, seed, arm_name)
                break
            except Exception as exc:
                if not is_infra_failure(exc):
                    raise
                attempt = {"attempt": len(failures) + 1, "server_id": getattr(client, "episode_server_id", None),
                           "error": f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:500]}
                failures.append(attempt)
                _note_error(self.run_dir, self.shard, self.num_shards, task, seed, arm_name, attempt["error"],
                            kind="infrastructure", server_id=attempt["server_id"], attempt=attempt["attempt"])
                if len(failures) > self.plan.max_retries:
                    raise
                if self.on_retry is not None:
                    self.on_retry(task, seed, arm_name, attempt)
                log.warning("episode %s seed %s arm %s: infrastructure failure on %s (%s); retry %d of %d on "
                            "another replica", task, seed, arm_name, attempt["server_id"], attempt["error"],
                            len(failures), self.plan.max_retries)
                switch = getattr(client, "switch_server", None)
                if switch is not None:
                    switch()
                if isinstance(exc, Overloaded):  # every replica may be draining or full: give them a moment
                    time.sleep(min(5.0, 1.0 * len(failures)))
        rec["retries"] = len(failures)
        rec["infra_failures"] = failures
        self.writer.append(rec)
        return rec

    def _attempt(self, task: str, seed: int, arm_name: str) -> dict:
        """One run of the episode from its start (and its video); the record, not yet appended."""
        video = self.plan.rollout.video
        have = _existing_videos(self.run_dir, arm_name, task) if video == "first" else set()
        every = video == "all" or (video == "paired" and seed in paired_seeds(self.plan.seeds))
        record = every or (video == "first" and not {"success", "failure"} <= have)
        eid = f"{arm_name}-{task}-{seed}-{uuid.uuid4().hex[:8]}"
        rec, frames = self.runner.run(self.clients[arm_name], self.arms[arm_name], task, seed, episode_id=eid,
                                      record_frames=record, privileged=self.privileged[arm_name])
        rec["shard"] = f"{self.shard}/{self.num_shards}"
        outcome = "success" if rec["success"] else "failure"
        rec["video"] = None
        if frames and (every or outcome not in have):
            path = video_dir(self.run_dir, arm_name, task) / f"seed{seed:06d}-{outcome}.mp4"
            write_video(path, frames)
            rec["video"] = str(path.relative_to(self.run_dir))
        return rec

    def close(self) -> None:
        self.writer.close()
        self.runner.close()
        _close(self.clients, self.sessions)


def run_shard(plan: EvalPlan, run_dir: str | Path, shard: int = 0, num_shards: int = 1, *,
              progress: str = "bar", max_episodes: int | None = None) -> int:
    """Run this shard's items that are not yet recorded. Returns the number of episodes that errored.

    ``max_episodes``: stop after that many (benchmarks, tests). Errored episodes are not recorded (so a
    ``--resume`` retries them) and are reported; the shard goes on with its next item. A server that cannot be
    reached at all ends the shard with :class:`ServerUnreachable` (a ``fatal`` progress event first); so does a
    server whose chunks are too short for the plan's ``lead`` (:class:`ChunksTooShort`).
    """
    run_dir = Path(run_dir)
    mine, todo = _todo(plan, run_dir, shard, num_shards, max_episodes)
    prog = _Progress(progress, len(todo), f"shard {shard}/{num_shards}")
    prog.event(event="start", shard=shard, num_shards=num_shards, items=len(mine), done=len(mine) - len(todo),
               todo=len(todo), pid=os.getpid())
    errors = ran = 0
    try:
        if todo:
            errors, ran = _run_items(plan, run_dir, shard, num_shards, todo, prog, progress)
    except ShardFatal as exc:
        prog.event(event="fatal", shard=shard, error=str(exc))
        prog.close()
        raise
    prog.event(event="end", shard=shard, errors=errors, episodes=ran)
    prog.close()
    return errors


def _note_error(run_dir: Path, shard: int, num_shards: int, task: str, seed: int, arm: str,
                error: str, kind: str = "episode", **extra: Any) -> None:
    """Append an errored episode attempt to ``logs/errors-<i>-of-<N>.jsonl`` (the report counts the retried
    and the lost ones). ``kind``: ``infrastructure`` (the serving side failed; retried on another replica) or
    ``episode`` (anything else)."""
    path = run_dir / "logs" / f"errors-{shard}-of-{num_shards}.jsonl"
    try:
        with ResultsWriter(path) as w:
            w.append({"arm": arm, "task": task, "seed": int(seed), "error": error[:500], "kind": kind, **extra,
                      "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    except OSError as exc:  # the episode stays unrecorded either way; only the report's tally is lost
        log.warning("could not note the error: %s", exc)


def _run_items(plan: EvalPlan, run_dir: Path, shard: int, num_shards: int, todo: list, prog: _Progress,
               progress: str) -> tuple[int, int]:
    """(errored, recorded) over ``todo``; under a parent (jsonl) stop early if that parent is gone."""
    def on_retry(task: str, seed: int, arm: str, attempt: dict) -> None:
        prog.event(event="retry", shard=shard, task=task, seed=seed, arm=arm, **attempt)

    eps = _Episodes(plan, run_dir, shard, num_shards, dict.fromkeys(it[2] for it in todo), on_retry=on_retry)
    errors = ran = 0
    parent = os.getppid()
    try:
        for task, seed, arm_name in todo:
            if progress == "jsonl" and os.getppid() != parent:
                break  # our eval parent is gone: stop rather than race a resumed run
            prog.event(event="begin", shard=shard, task=task, seed=seed, arm=arm_name)
            try:
                rec = eps.run(task, seed, arm_name)
            except Exception as exc:  # noqa: BLE001 - report, leave unrecorded, go on
                errors += 1
                if not is_infra_failure(exc):  # an infrastructure failure was noted by the retry loop
                    _note_error(run_dir, shard, num_shards, task, seed, arm_name, f"{type(exc).__name__}: {exc}")
                prog.event(event="error", shard=shard, task=task, seed=seed, arm=arm_name,
                           error=f"{type(exc).__name__}: {exc}")
                if progress != "jsonl":
                    print(f"episode {task} seed {seed} arm {arm_name} failed: {type(exc).__name__}: {exc}",
                          file=sys.stderr)
                continue
            ran += 1
            prog.event(event="episode", shard=shard, task=task, seed=seed, arm=arm_name, success=rec["success"],
                       csr=rec["csr"], steps=rec["steps"], wall_s=rec["wall_s"], retries=rec["retries"])
    finally:
        eps.close()
    return errors, ran
