#!/usr/bin/env bash
# Flow matching against chunked regression (docs/memvla.md, "Flow matching against chunked regression"): two
# control arms (memory zeroed throughout training) on the same 120 PickPlace expert demos, one per action head,
# trained side by side, then evaluated in one `dynamem eval` on seeds 0-49 (eval.toml beside this script).
#   bash docs/figures/memvla_flow/run.sh            # from the repository root; writes runs/flow-vs-regression
# Since 45d11f2 (2026-12-24) PickPlace and PutBackBlock demos come from the HOME_YAW experts; the card's figures for
# this config were measured on the earlier experts' demos, which cfc773c collects (docs/memvla.md, "Which expert").
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p runs/flow-vs-regression/train && cd runs/flow-vs-regression
dynamem collect PickPlace --episodes 120 --workers 2 --seed-start 1000 --image-size 128 -o demos/PickPlace.h5
dynamem memory cache demos/PickPlace.h5 -o cache/dynamem/PickPlace.h5 --memory dynamem --quiet
common=(--demos demos/PickPlace.h5 --cache cache/dynamem/PickPlace.h5 --arm control --steps 4000 --batch-size 64
        --dim 128 --lr 0.001 --seed 0 --inject belief --belief-teacher 0.5 --aux-task 1.0 --head-scene
        --gate-scale 10.0 --mem-pool 8 --aux-stage 1.0 --threads 1 --no-progress)
dynamem train "${common[@]}" --out train/regression > train/regression.log 2>&1 & a=$!
dynamem train "${common[@]}" --action-head flow --out train/flow > train/flow.log 2>&1 & b=$!
wait $a; wait $b
cd - > /dev/null
dynamem eval --config "$here/eval.toml"
