#!/usr/bin/env bash
# PickPlace with the HOME_YAW expert (docs/memvla.md, "PickPlace's grasp failures were the expert's wrist"): the
# regression control arm of docs/figures/memvla_flow (same seeds 1000-1119, same flags, seed 0, 4,000 steps) on
# demos from the expert that grasps a quarter turn from the folded yaw, evaluated on seeds 0-49 (eval.toml).
#   bash docs/figures/memvla_homeyaw/run.sh        # from the repository root; writes runs/homeyaw
# The measured run used --threads 2 and ran alone except for an expert benchmark beside its last minutes.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p runs/homeyaw/train && cd runs/homeyaw
dynamem collect PickPlace --episodes 120 --workers 2 --seed-start 1000 --image-size 128 -o demos/PickPlace.h5
dynamem memory cache demos/PickPlace.h5 -o cache/dynamem/PickPlace.h5 --memory dynamem --quiet
dynamem train --demos demos/PickPlace.h5 --cache cache/dynamem/PickPlace.h5 --arm control --steps 4000 \
  --batch-size 64 --dim 128 --lr 0.001 --seed 0 --inject belief --belief-teacher 0.5 --aux-task 1.0 --head-scene \
  --gate-scale 10.0 --mem-pool 8 --aux-stage 1.0 --threads 2 --no-progress --out train/regression
cd - > /dev/null
dynamem eval --config "$here/eval.toml"
