"""A server told to stop is gone within its bounds even when its shutdown hangs (the exit watchdog). A real
process: serve_forever with zenoh off, SIGTERM, a shutdown that never returns (the fault injected: a Zenoh close
stuck on a vanished peer looks the same from outside)."""

import contextlib
import signal
import subprocess
import sys
import textwrap
import time

SERVER = textwrap.dedent("""
    import sys, time
    from dynamem.server.adapters.builtin import BuiltinPolicy
    from dynamem.server.daemon import PolicyServer, ServerConfig
    server = PolicyServer(BuiltinPolicy(), ServerConfig(namespace="wd", episode_drain_s=0.0, drain_timeout_s=0.5))
    server.EXIT_GRACE_S = 1.0
    if sys.argv[1] == "hang":
        server.shutdown = lambda: time.sleep(600)
    if sys.argv[1] == "slow":  # a shutdown that takes 2 s (live episodes draining, a slow Zenoh close)
        server.EXIT_GRACE_S = 10.0
        real_shutdown = server.shutdown
        server.shutdown = lambda: (time.sleep(2.0), real_shutdown())
    server.install_signal_handlers()
    server.start(zenoh=False)
    print("ready", flush=True)
    server.serve_forever()
    print("returned", flush=True)
""")


def _stop(mode: str) -> tuple[int, float, str]:
    proc = subprocess.Popen([sys.executable, "-c", SERVER, mode], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
        return rc, time.monotonic() - t0, proc.stdout.read() + proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_a_hung_shutdown_ends_the_process_after_its_bound():
    rc, took, out = _stop("hang")
    assert rc == 1 and "returned" not in out and "did not finish" in out, out
    assert took >= 1.5  # not before the drain + shutdown bounds and the grace (0 + 0.5 + 1 s)


def test_a_normal_shutdown_is_not_cut_short():
    rc, _, out = _stop("normal")
    assert rc == 0 and "returned" in out


def test_a_barrage_of_stop_signals_does_not_hang_the_server():
    """SIGTERM and SIGINT sent without pause through a 2 s shutdown (a parent-death SIGTERM landing beside a
    supervisor's): the shutdown finishes and serve_forever returns. A handler that took a lock (Event.set) in
    the signal context deadlocked inside itself here, nested, about half the time (the exit watchdog then ended
    the process with "did not finish"); dynamem.lifetime.SignalRelay keeps locks out of the handler."""
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", SERVER, "slow"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            deadline = time.monotonic() + 30  # the shutdown takes 2 s, the watchdog's bound is 11.5 s
            while proc.poll() is None and time.monotonic() < deadline:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
                    proc.send_signal(signal.SIGINT)
                time.sleep(0.001)
            assert proc.poll() is not None, "the server outlived its exit watchdog"
            out = proc.stdout.read() + proc.stderr.read()
            assert "returned" in out and "did not finish" not in out, (proc.returncode, out[-2000:])
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)
