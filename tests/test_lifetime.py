"""dynamem.lifetime: a child started with die_with_parent_env() goes when its parent does, even by kill -9, and a
child whose parent is already gone exits at once; real processes, no mocks."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from dynamem.lifetime import ENV_VAR

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux")

# the child: arms the signal the way `dynamem` does first thing, says so, reports what its own children would
# inherit, then sleeps far longer than the test waits
CHILD = textwrap.dedent("""
    import os, sys, time
    from dynamem.lifetime import arm_parent_death
    armed = arm_parent_death()
    print(f"armed={armed} inherited={os.environ.get('DYNAMEM_DIE_WITH_PARENT')}", flush=True)
    time.sleep(120)
""")

# the parent: starts the child (a thread is running in it, as in `dynamem eval`), prints its pid, then waits
PARENT = textwrap.dedent("""
    import subprocess, sys, threading, time
    from dynamem.lifetime import die_with_parent_env
    threading.Thread(target=time.sleep, args=(120,), daemon=True).start()
    env = {**__import__("os").environ, **die_with_parent_env()}
    child = subprocess.Popen([sys.executable, "-c", sys.argv[1]], env=env, stdout=sys.stdout)
    print(f"child={child.pid}", flush=True)
    time.sleep(120)
""")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "State:\tZ" not in f.read()
    except OSError:
        return False


def _kill_9_parent_then_child_goes(code: list[str], check=lambda child, lines: None) -> None:
    """Start ``python -c *code`` (a parent that starts CHILD), run ``check(child_pid, first_lines)``, kill -9 the
    parent, then wait (20 s at most) for the child to go."""
    parent = subprocess.Popen([sys.executable, "-c", *code], stdout=subprocess.PIPE, text=True)
    try:
        lines = [parent.stdout.readline().strip() for _ in range(2)]
        child = int(next(x for x in lines if x.startswith("child=")).split("=")[1])
        assert _alive(child)
        check(child, lines)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 20
        while _alive(child):
            assert time.monotonic() < deadline, "the child outlived its kill -9ed parent"
            time.sleep(0.05)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_child_goes_when_its_parent_is_killed_9():
    def armed_and_clean(child, lines):
        assert "armed=True inherited=None" in lines  # armed, and its own children start clean

    _kill_9_parent_then_child_goes([PARENT, CHILD], armed_and_clean)


def test_a_child_whose_parent_is_already_gone_exits_at_once():
    env = {**os.environ, ENV_VAR: "1"}  # pid 1 is never our parent: as if the parent died before the prctl
    res = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=30,
                         check=False)
    assert res.returncode == 128 + signal.SIGTERM and "armed" not in res.stdout


def test_without_the_variable_nothing_is_armed():
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    proc = subprocess.Popen([sys.executable, "-c", CHILD], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "armed=False inherited=None"
    finally:
        proc.kill()
        proc.wait(10)


def test_an_inherited_ignored_or_blocked_sigterm_does_not_keep_the_child_alive():
    """A parent that ignores and blocks SIGTERM (both survive exec) still gets a child that dies with it."""
    wrapped = ("import signal; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
               "signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM}); import sys; "
               "exec(compile(sys.argv.pop(1), 'parent', 'exec'))")

    def sigterm_neither_ignored_nor_blocked(child, lines):
        with open(f"/proc/{child}/status") as f:
            status = dict(line.split(":\t", 1) for line in f.read().splitlines() if ":\t" in line)
        term = 1 << (signal.SIGTERM - 1)
        assert not int(status["SigIgn"], 16) & term and not int(status["SigBlk"], 16) & term

    _kill_9_parent_then_child_goes([wrapped, PARENT, CHILD], sigterm_neither_ignored_nor_blocked)


# a batch command under sigterm_exits: its cleanup (the `finally` that stops workers and servers) takes a while
CLEANUP = textwrap.dedent("""
    import signal, sys, time
    from dynamem.lifetime import sigterm_exits
    before = signal.getsignal(signal.SIGTERM)
    try:
        with sigterm_exits():
            try:
                print("ready", flush=True)
                time.sleep(60)
            finally:
                print("cleaning", flush=True)
                time.sleep(1.5)                 # a second SIGTERM lands here
                print("cleaned", flush=True)
    finally:
        print(f"restored={signal.getsignal(signal.SIGTERM) is before}", flush=True)
""")


def test_a_second_sigterm_does_not_cut_the_cleanup_short():
    """The first SIGTERM exits (143) through the cleanup; one sent during that cleanup is absorbed, and the
    handler from before the context is back afterwards."""
    proc = subprocess.Popen([sys.executable, "-c", CLEANUP], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.stdout.readline().strip() == "cleaning"
        proc.send_signal(signal.SIGTERM)
        rest = proc.stdout.read().split()
        assert proc.wait(20) == 128 + signal.SIGTERM
        assert rest == ["cleaned", "restored=True"]
    finally:
        if proc.poll() is None:
            proc.kill()
