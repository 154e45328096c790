#!/usr/bin/env bash
# Set-up on a fresh machine: a virtual environment in .venv with dynamem and everything its tests and main job
# need. Idempotent and quick when nothing changed (a stamp records the hash of pyproject.toml).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# Headless MuJoCo rendering uses EGL on Mesa (llvmpipe); install the system libraries if they are missing.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || ! ldconfig -p 2>/dev/null | grep -q 'libGL.so.1'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing EGL/Mesa libraries for headless rendering"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1 \
      libgl1-mesa-dri libglvnd0 >/dev/null
  else
    echo "[setup] warning: libEGL/libGL not found; install libegl1 libgl1-mesa-dri for rendering" >&2
  fi
fi

# The report's browser test (tests/sim_eval/test_report_html.py) opens report.html in headless Chromium through
# chromedriver; install Debian's packages if they are missing.
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing chromium and chromium-driver for the report's browser test"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null
  else
    echo "[setup] warning: chromium/chromedriver not found; the report's browser test will be skipped" >&2
  fi
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.dynamem-installed
want=$(sha256sum pyproject.toml | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "[setup] installing dynamem[sim,torch,dev] into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch: the CPU wheel (a plain 'torch' would pull a multi-GB CUDA build)
  .venv/bin/python -c "import torch" 2>/dev/null || .venv/bin/python -m pip install -q torch==2.13.0
  .venv/bin/python -m pip install -q -e '.[sim,torch,dev]'
  echo "$want" > "$stamp"
fi
