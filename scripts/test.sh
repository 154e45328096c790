#!/usr/bin/env bash
# The test command: set up (scripts/setup.sh), then the whole suite. Real Zenoh sessions between real processes
# on 127.0.0.1 and real robosuite environments (short horizons, small images).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
exec .venv/bin/python -m pytest -q -m "not slow and not gpu" "$@" tests
