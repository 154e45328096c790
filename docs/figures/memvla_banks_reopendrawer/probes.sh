#!/usr/bin/env bash
# Two probes on the ReopenDrawer bank rows (docs/memvla.md, "The bank rows on ReopenDrawer"), run after
# `dynamem study --config configs/study_banks_reopendrawer.toml` (F, default runs/study-banks-reopendrawer):
# the study's own `dynamem train` command for train/dynamem/memory (its study.log) with one change each,
#   seed1: --seed 1 (run to run: the yardstick for the differences between banks)
#   hdrop: --history-dropout 0.15 (the shipped PickPlace + PutBackBlock model's dropout, on a third recipe)
# trained side by side, then each evaluated with its memory and zeroed arms on ReopenDrawer seeds 0-49.
#   bash docs/figures/memvla_banks_reopendrawer/probes.sh [F] [OUT]
set -euo pipefail
F=${1:-runs/study-banks-reopendrawer}
OUT=${2:-runs/banks-reopendrawer-probes}
here=$(dirname "$0")
train() {  # $1 = probe name, the rest = its one change
  local name=$1; shift
  dynamem train --demos "$F/demos/ReopenDrawer.h5" --cache "$F/cache/dynamem/ReopenDrawer.h5" \
    --out "$OUT/$name/memory" --arm memory --steps 4000 --batch-size 64 --dim 128 --lr 0.001 --seed 0 \
    --aux-progress 0.0 --aux-past 0.0 --upweight 3.0 --history-dropout 0.0 --slot-dropout 0.0 --inject belief \
    --belief-teacher 0.5 --aux-task 1.0 --head-scene --gate-scale 10.0 --mem-pool 8 --aux-stage 1.0 \
    --threads 1 --no-progress "$@" > "$OUT/$name.train.log" 2>&1
}
mkdir -p "$OUT"
train seed1 --seed 1 & p1=$!
train hdrop --history-dropout 0.15 & p2=$!
wait $p1 && wait $p2     # argparse: the later --seed / --history-dropout wins
for name in seed1 hdrop; do
  sed -e "s#@OUT@#$OUT#g" "$here/$name/eval.toml" > "$OUT/$name.eval.toml"
  dynamem eval --config "$OUT/$name.eval.toml"
done
