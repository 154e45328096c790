"""Children that die with their parent: the kernel's parent-death signal, armed by the child after exec.

A parent that must not leave orphans (``dynamem eval --shards N`` and its workers and embedded servers, a Ray
actor and its server) starts each child with :func:`die_with_parent_env` merged into the child's environment;
``dynamem`` (:func:`dynamem.cli.main`) calls :func:`arm_parent_death` first thing, which asks the kernel to
SIGTERM it when that parent dies, even by ``kill -9``, and exits at once if the parent is already gone.

Why not ``subprocess.Popen(preexec_fn=...)``: that runs Python in the forked child of a multithreaded parent
(Zenoh's runtime, the progress pumps, Ray's threads) before exec, where a lock another thread held at the fork
(an import's module lock, the dynamic loader's) is never released, and the child hangs forever as a copy of its
parent. Such a copy has no death signal, so it outlives the parent; Python's documentation warns of exactly this.
Armed after exec, nothing is inherited from the fork, and the ``getppid`` check closes the window between the
fork and the ``prctl`` call.

:class:`SignalRelay` is how a long-lived process (``dynamem serve``, ``dynamem router``) acts on SIGTERM and
SIGINT: a Python signal handler runs in the main thread between any two bytecodes, including while that thread
holds a lock (inside ``Event.wait``, or inside the handler itself when a second signal lands). A handler that takes
a lock (``Event.set``, a log call) can then wait forever for itself: the signal is delivered and the process never
exits. Two signals close together (a parent-death SIGTERM and a supervisor's) hung ``dynamem serve`` this way. The
relay's handler only writes the signal number to a pipe; a thread of its own reads it and runs the callback, where
taking locks is safe.

:func:`sigterm_exits` is how a batch command (``dynamem eval``, ``dynamem study``) acts on SIGTERM: the first one
raises ``SystemExit(143)`` in the main thread, so the command's ``finally`` blocks stop its workers and servers;
any later one (a scheduler that repeats its SIGTERM, a parent-death signal on top of a supervisor's) is absorbed
until the context exits, so it cannot cut that cleanup short and leave the children orphaned.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from types import FrameType

__all__ = ["ENV_VAR", "EXIT_INTERRUPTED", "SignalRelay", "arm_parent_death", "die_with_parent_env", "sigterm_exits"]

ENV_VAR = "DYNAMEM_DIE_WITH_PARENT"
# the exit status of a verb stopped by Ctrl-C (128 + SIGINT, the shell's convention): dynamem.cli returns it, and
# `dynamem study` reads it from a stage child as "interrupted", not as a failure to fix
EXIT_INTERRUPTED = 130
_PR_SET_PDEATHSIG = 1


def die_with_parent_env() -> dict[str, str]:
    """The environment entry that makes a ``dynamem`` child SIGTERM itself when this process dies."""
    return {ENV_VAR: str(os.getpid())}


@contextlib.contextmanager
def sigterm_exits() -> Iterator[None]:
    """While the context is on (in the main thread): the first SIGTERM raises ``SystemExit(128 + SIGTERM)``; later
    ones are absorbed, so the cleanup that the exception runs is not interrupted. The previous handler comes back
    on exit. Outside the main thread (where ``signal.signal`` is refused) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = False

    def _on_sigterm(signum: int, frame: FrameType | None) -> None:
        nonlocal fired
        if fired:
            return                  # the first one's SystemExit is already unwinding: let its cleanup finish
        fired = True
        raise SystemExit(128 + signum)

    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def arm_parent_death() -> bool:
    """In a child started with :func:`die_with_parent_env`: arm the kernel's parent-death signal (SIGTERM) and
    exit (status 143, as SIGTERM) if the parent has already gone. The variable is removed from the environment so
    that this process's own children do not check against the wrong parent. True when armed; False without the
    variable, or off Linux (where the workers' own ``getppid`` check between episodes still stops them)."""
    want = os.environ.pop(ENV_VAR, None)
    if not want or not sys.platform.startswith("linux"):
        return False
    # an ignored or blocked SIGTERM is inherited across fork and exec (a supervisor that ignores it, nohup-like
    # wrappers): the death signal would then be no death; this process installs its own handler later if it has one
    if signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if str(os.getppid()) != want:  # the parent died before the signal was armed: nobody will stop us later
        os._exit(128 + int(signal.SIGTERM))
    return True


class SignalRelay:
    """Run ``callback(signum)`` on a relay thread, once per signal received, for each of ``signals``.

    The installed handler takes no lock and calls nothing but ``os.write`` (non-blocking; a signal that finds the
    pipe full is dropped, which only happens after thousands of unread signals), so it cannot deadlock however
    the signals interleave with the main thread. Must be created in the main thread (``signal.signal``'s rule);
    it stays installed for the life of the process."""

    def __init__(self, signals: Iterable[int], callback: Callable[[int], None], name: str = "dynamem-signals"):
        self._callback = callback
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        threading.Thread(target=self._run, name=name, daemon=True).start()
        for sig in signals:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        with contextlib.suppress(OSError):  # a full pipe
            os.write(self._w, bytes((int(signum),)))

    def _run(self) -> None:
        while data := os.read(self._r, 64):
            for signum in data:
                self._callback(signum)
