#!/usr/bin/env bash
# The ReopenDrawer bank rows' DynaMem memory arm trained twice more (docs/memvla.md, "The bank rows on
# ReopenDrawer"): with the flow head, and with seed 1; after
# `dynamem study --config configs/study_banks_reopendrawer.toml` (F, default runs/study-banks-reopendrawer).
# Each is the study's own `dynamem train` command for train/dynamem/memory (its study.log) with one change.
#   bash docs/figures/memvla_banks_reopendrawer/more/run.sh [F]      # from the repository root
set -euo pipefail
F=${1:-runs/study-banks-reopendrawer}
here=$(cd "$(dirname "$0")" && pwd)
out=runs/banks-reopendrawer-more
mkdir -p "$out"
train() {
  local name=$1; shift
  dynamem train --demos "$F/demos/ReopenDrawer.h5" --cache "$F/cache/dynamem/ReopenDrawer.h5" \
    --out "$out/$name/memory" --arm memory --steps 4000 --batch-size 64 --dim 128 --lr 0.001 --seed 0 \
    --aux-progress 0.0 --aux-past 0.0 --upweight 3.0 --history-dropout 0.0 --slot-dropout 0.0 --inject belief \
    --belief-teacher 0.5 --aux-task 1.0 --head-scene --gate-scale 10.0 --mem-pool 8 --aux-stage 1.0 \
    --threads 1 --no-progress "$@" > "$out/$name.log" 2>&1
}
train flow --action-head flow & a=$!
train seed1 --seed 1 & b=$!      # the later --seed wins
wait $a; wait $b
dynamem eval --config "$here/eval.toml"
