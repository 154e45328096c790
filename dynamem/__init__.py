"""dynamem: a policy-serving system for memory-augmented robot policies.

Subpackages (each a top-level folder of the repository): ``dynamem.protocol``, ``dynamem.client``,
``dynamem.server``, ``dynamem.memory``, ``dynamem.sim_eval``. Importing ``dynamem`` imports none of them.
"""

__version__ = "0.1.0"
