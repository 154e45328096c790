#!/usr/bin/env bash
# mypy --strict on the typed surface: every module of dynamem.protocol and dynamem.client, dynamem.lifetime and
# dynamem.atomic. The source folders map into
# the dynamem namespace through pyproject's package-dir, which mypy cannot read, so the check runs on a view of
# the tree laid out as the installed package (symlinks in a temporary folder).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
view=$(mktemp -d)
trap 'rm -rf "$view"' EXIT
mkdir -p "$view/dynamem"
cp dynamem/__init__.py dynamem/lifetime.py dynamem/atomic.py "$view/dynamem/"
for pkg in protocol client server memory sim_eval; do ln -s "$root/$pkg" "$view/dynamem/$pkg"; done
cd "$view"
"$root/.venv/bin/python" -m mypy --config-file "$root/pyproject.toml" --strict \
  -p dynamem.protocol -p dynamem.client -m dynamem.lifetime -m dynamem.atomic "$@"
