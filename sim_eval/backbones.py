"""What sim_eval's rollout clients need to know about a server's backbone: does it read privileged state?

The sim backbones themselves (``scripted``, ``scripted-memoryless``, ``replay``) run on the server and live in
``dynamem.server.adapters`` (scripted.py, replay.py). A backbone that reads privileged simulator state says so
in its spec with the optional marker key ``privileged/`` (:data:`PRIVILEGED_MARKER`); rollout clients send the
task's ``privileged/*`` observation keys only to servers whose spec has it.
"""

from __future__ import annotations

from dynamem.protocol import PolicySpec

__all__ = ["PRIVILEGED_MARKER", "wants_privileged"]

PRIVILEGED_MARKER = "privileged/"


def wants_privileged(spec: PolicySpec) -> bool:
    """True when a server's spec declares that its backbone reads ``privileged/*`` observation keys."""
    return any(k.startswith(PRIVILEGED_MARKER) for k in spec.observation)
