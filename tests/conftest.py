"""Suite-wide set-up. Server fixtures (real `dynamem serve` processes, in-process servers) come from the
serverprocs plugin; see tests/serverprocs.py."""

from __future__ import annotations

import os

import pytest

pytest.register_assert_rewrite("serverprocs")

pytest_plugins = ["serverprocs"]

os.environ.setdefault("MUJOCO_GL", "egl")
