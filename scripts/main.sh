#!/usr/bin/env bash
# The main job on the embedded default: set up (scripts/setup.sh), then `dynamem eval --config configs/main.toml`:
# embedded policy servers (peer-mode Zenoh on loopback) with the trained memvla policy (memory, zeroed and
# control arms) and the scripted expert (oracle arm), DynaMem on all of them, a 2-shard
# robosuite evaluation over the five memory tasks, and the report under runs/main/report/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
exec .venv/bin/dynamem eval --config configs/main.toml "$@"
