"""A long-lived `dynamem serve` does not keep memory for every client process that ever connected.

Zenoh's shared-memory transport (on by default in Zenoh 1.10) makes a server attach and mlock a 16 MiB segment
per same-host client process that sends a message over 3 KB, for good. The server leaves it off unless
``--zenoh-shm``; these tests run short-lived client processes (real sessions, 12 KB images) against a real server
and read its /proc/PID/status. bench/soak.py measures the same at scale.
"""

from __future__ import annotations

import subprocess
import sys

from dynamem.client.launch import ServerProcess, process_memory_mb

N_PROCS = 8
# Locked memory and RSS growth allowed for N_PROCS client processes: the fixed server grows ~0.05 MB per client
# process (bench/soak.py); with shared memory on, each process costs 17.25 MB of locked RSS.
MAX_GROWTH_MB = 1.0 * N_PROCS
# Acts per client process: Zenoh sets up a client's shared-memory pool lazily, so a process that sends only a few
# messages may exit before using it (measured: 5 acts leaked 1-4 segments per 8 processes, 40 acts all 8).
ACTS = 40

CLIENT = """
import sys
import numpy as np
from dynamem.client import PolicyClient
from dynamem.protocol.transport import ZenohOptions
endpoint, namespace = sys.argv[1], sys.argv[2]
rng = np.random.default_rng(0)
obs = {"observation/state": rng.standard_normal(8).astype(np.float32),
       "observation/image": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)}  # 12 KB: over the 3 KB threshold
with PolicyClient("builtin", namespace=namespace, zenoh=ZenohOptions(mode="client", connect=(endpoint,)),
                  timeout_s=30, discover_timeout_s=30) as c:
    c.begin(task="growth")
    for _ in range(int(sys.argv[3])):
        assert c.act(obs).actions.shape == (10, 7)
    c.end()
print("ok")
"""


def _run_clients(endpoint: str, namespace: str, n: int) -> None:
    for _ in range(n):  # one after the other: each is a fresh process, a fresh Zenoh session
        r = subprocess.run([sys.executable, "-c", CLIENT, endpoint, namespace, str(ACTS)], check=False,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]


def _growth(*extra: str) -> tuple[dict, dict]:
    with ServerProcess("builtin", *extra) as sp:
        assert sp.proc is not None
        _run_clients(sp.endpoint, sp.namespace, 1)  # warm-up: first-request allocations are not growth
        before = process_memory_mb(sp.proc.pid)
        _run_clients(sp.endpoint, sp.namespace, N_PROCS)
        after = process_memory_mb(sp.proc.pid)
        assert sp.running(), "server died"
        return before, after


def test_short_lived_clients_leave_nothing_locked_and_rss_flat():
    before, after = _growth()
    assert after["VmLck"] == 0, f"server holds {after['VmLck']:.1f} MB locked after {N_PROCS} client processes"
    grown = after["VmRSS"] - before["VmRSS"]
    assert grown < MAX_GROWTH_MB, f"server RSS grew {grown:.1f} MB over {N_PROCS} client processes"


def test_shared_memory_opt_in_is_what_the_bound_catches():
    """The same probe with ``--zenoh-shm`` (Zenoh's default before) exceeds both bounds: the test above can fail.
    If this starts failing, Zenoh no longer keeps peer segments locked and the default may be revisited."""
    before, after = _growth("--zenoh-shm")
    assert after["VmLck"] - before["VmLck"] > MAX_GROWTH_MB, (before, after)
    assert after["VmRSS"] - before["VmRSS"] > MAX_GROWTH_MB, (before, after)
