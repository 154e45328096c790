#!/usr/bin/env bash
# The test command: set up (scripts/setup.sh), then the fast suite (everything not marked slow). Real
# Zenoh sessions between real processes on 127.0.0.1 and real robosuite environments (short horizons, small
# images). Extra arguments go to pytest; a -m of your own replaces the default selection:
#   bash scripts/test.sh                         # the fast suite
#   bash scripts/test.sh -m slow                 # the multi-minute eval/collect/main-job tests (CI runs both)
#   bash scripts/test.sh tests/sim_eval -k eval  # a part of the fast suite
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
select=(-m "not slow")
where=(tests)
for a in "$@"; do
  case "$a" in
    -m|-m*|--markexpr|--markexpr=*) select=() ;;
    tests|tests/*) where=() ;;
  esac
done
exec .venv/bin/python -m pytest -q "${select[@]}" "$@" "${where[@]}"
