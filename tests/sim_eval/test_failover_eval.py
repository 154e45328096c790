"""`dynamem eval` against two replicas of the scripted expert behind a real `dynamem router` (real processes,
real Zenoh on 127.0.0.1, real robosuite at 64 px, 30-step episodes): kill -9 the replica that holds the
episode in flight; the episode is recorded as an infrastructure failure (not a policy failure), run again from
its start on the other replica, and the results equal those of a run without the kill."""

import json
import os
import queue
import subprocess
import sys
import threading
import time

import pytest
from dynamem.client import PolicyClient
from dynamem.client.launch import RouterProcess, ServerProcess
from dynamem.protocol import TransportError
from dynamem.protocol.transport import ZenohOptions
from dynamem.sim_eval.results import OUTCOME_FIELDS, read_results

ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1"}
SMALL = ["--image-size", "64", "--cameras", "agentview", "--task-option", "PressButtonN.n_presses=1"]
SEEDS = list(range(100, 106))
SAME = (*OUTCOME_FIELDS, "completion_steps", "csr", "fail_step", "terminated", "truncated")


def _eval(run, router, ns, *extra):
    return [sys.executable, "-m", "dynamem.cli", "eval", "--policy", "scripted", "--tasks", "PressButtonN",
            "--seeds", f"{SEEDS[0]}-{SEEDS[-1]}", "--horizon", "30", *SMALL, "--video", "none", "--shard", "0/1",
            "--connect", router.endpoint, "--namespace", ns, "--timeout", "10", "--progress", "jsonl",
            "-o", str(run), *extra]


class Lines:
    """A child's stdout lines, pumped by a thread, awaited with deadlines (a silent child fails the test)."""

    def __init__(self, proc):
        self._q: queue.Queue = queue.Queue()

        def pump():
            for line in proc.stdout:
                self._q.put(line)
            self._q.put(None)

        threading.Thread(target=pump, daemon=True).start()

    def event(self, kind: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._q.get(timeout=max(0.001, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {kind!r} event within {timeout_s} s") from None
            assert line is not None, f"the eval ended before a {kind!r} event"
            if line.startswith("{") and json.loads(line).get("event") == kind:
                return json.loads(line)

    def rest(self, timeout_s: float) -> str:
        out, deadline = [], time.monotonic() + timeout_s
        while (line := self._q.get(timeout=max(0.001, deadline - time.monotonic()))) is not None:
            out.append(line)
        return "".join(out)


def _records(run):
    return {r["seed"]: r for r in read_results(run / "results" / "shard-0-of-1.jsonl")}


@pytest.mark.slow
def test_kill_9_the_replica_of_an_episode_in_flight_is_retried_elsewhere(tmp_path):
    router = RouterProcess().start()
    ns = "failover"
    reps = [ServerProcess("scripted", "--connect", router.endpoint, namespace=ns).start(wait=False)
            for _ in range(2)]
    probes = []
    try:
        for sp in reps:
            sp.wait_ready(120)
        ref = subprocess.run(_eval(tmp_path / "ref", router, ns), capture_output=True, text=True, env=ENV,
                             timeout=300, check=False)
        assert ref.returncode == 0, ref.stderr[-3000:]
        expect = _records(tmp_path / "ref")
        assert sorted(expect) == SEEDS and not any(r["retries"] for r in expect.values())

        run = tmp_path / "kill"
        errf = open(tmp_path / "kill-stderr.txt", "w")  # noqa: SIM115 - closed below
        proc = subprocess.Popen(_eval(run, router, ns), stdout=subprocess.PIPE, stderr=errf, text=True, env=ENV)
        events = Lines(proc)
        events.event("episode", 120)
        events.event("begin", 60)
        probes = [PolicyClient("scripted", namespace=ns, server_id=sp.server_id, discover_timeout_s=10,
                               zenoh=ZenohOptions(mode="client", connect=(router.endpoint,))) for sp in reps]

        def holder():
            for sp, c in zip(reps, probes):
                try:
                    if c.health().episodes:
                        return sp
                except TransportError:
                    continue
            return None

        deadline = time.monotonic() + 60
        victim = None
        while victim is None and time.monotonic() < deadline:
            victim = holder()
            time.sleep(0.02)
        assert victim is not None, "an episode in flight on one replica"
        victim.kill()
        retry = events.event("retry", 60)
        assert retry["server_id"] == victim.server_id and retry["error"].startswith("ServerGone"), retry
        out = events.rest(300)
        assert proc.wait(30) == 0, (tmp_path / "kill-stderr.txt").read_text()[-3000:]
        errf.close()
    finally:
        for c in probes:
            c.close(end_episode=False)
        for sp in reps:
            sp.stop()
        router.stop()

    got = _records(run)
    assert sorted(got) == SEEDS, "every episode recorded exactly once"
    retried = [r for r in got.values() if r["retries"]]
    assert len(retried) == 1 and retried[0]["seed"] == retry["seed"]
    assert retried[0]["infra_failures"][0]["server_id"] == victim.server_id
    assert retried[0]["server"]["server_id"] != victim.server_id   # finished on the other replica
    for s in SEEDS:
        assert {k: got[s][k] for k in SAME} == {k: expect[s][k] for k in SAME}, s
    noted = read_results(run / "logs" / "errors-0-of-1.jsonl")
    assert [(e["seed"], e["kind"]) for e in noted] == [(retry["seed"], "infrastructure")]
    assert "1 episode(s) retried after infrastructure failures" in out
    print(json.dumps({"retried": retry, "wall_s": {s: got[s]["wall_s"] for s in SEEDS}}))
