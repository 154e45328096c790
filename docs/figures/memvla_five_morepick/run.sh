#!/bin/bash
# more-PickPlace-demos probe (decisions.txt 13:44)
set -e
cd /work/main && source .venv/bin/activate
echo "start $(date -u +%H:%M:%S)"
dynamem collect PickPlace --episodes 160 --workers 2 --seed-start 5000 --image-size 128 -o /work/exp/five2c/demos/PickPlace.h5 --no-progress
echo "collected $(date -u +%H:%M:%S)"
python -c "import json; from dynamem.memvla.relabel import relabel_file; print(json.dumps(relabel_file('/work/exp/five2c/demos/PickPlace.h5')))"
mkdir -p /work/exp/five2c/cache
dynamem memory cache /work/exp/five2c/demos/PickPlace.h5 -o /work/exp/five2c/cache/PickPlace.h5 --memory dynamem --quiet
echo "cached $(date -u +%H:%M:%S)"
dynamem train --demos /work/exp/five/demos/PickPlace.h5 --cache /work/exp/five/cache/dynamem/PickPlace.h5 --demos /work/exp/five/dagger/dynamem/PickPlace.h5 --cache /work/exp/five/cache/dynamem/dagger-PickPlace.h5 --demos /work/exp/five2/dagger/dynamem/round2/PickPlace.h5 --cache /work/exp/five2/cache/dynamem/dagger2-PickPlace.h5 --demos /work/exp/five/demos/PutBackBlock.h5 --cache /work/exp/five/cache/dynamem/PutBackBlock.h5 --demos /work/exp/five/dagger/dynamem/PutBackBlock.h5 --cache /work/exp/five/cache/dynamem/dagger-PutBackBlock.h5 --demos /work/exp/five2/dagger/dynamem/round2/PutBackBlock.h5 --cache /work/exp/five2/cache/dynamem/dagger2-PutBackBlock.h5 --demos /work/exp/five/demos/PressButtonN.h5 --cache /work/exp/five/cache/dynamem/PressButtonN.h5 --demos /work/exp/five/dagger/dynamem/PressButtonN.h5 --cache /work/exp/five/cache/dynamem/dagger-PressButtonN.h5 --demos /work/exp/five2/dagger/dynamem/round2/PressButtonN.h5 --cache /work/exp/five2/cache/dynamem/dagger2-PressButtonN.h5 --demos /work/exp/five/demos/BinFill.h5 --cache /work/exp/five/cache/dynamem/BinFill.h5 --demos /work/exp/five/dagger/dynamem/BinFill.h5 --cache /work/exp/five/cache/dynamem/dagger-BinFill.h5 --demos /work/exp/five2/dagger/dynamem/round2/BinFill.h5 --cache /work/exp/five2/cache/dynamem/dagger2-BinFill.h5 --demos /work/exp/five/demos/ReopenDrawer.h5 --cache /work/exp/five/cache/dynamem/ReopenDrawer.h5 --demos /work/exp/five/dagger/dynamem/ReopenDrawer.h5 --cache /work/exp/five/cache/dynamem/dagger-ReopenDrawer.h5 --demos /work/exp/five2/dagger/dynamem/round2/ReopenDrawer.h5 --cache /work/exp/five2/cache/dynamem/dagger2-ReopenDrawer.h5 --demos /work/exp/five2c/demos/PickPlace.h5 --cache /work/exp/five2c/cache/PickPlace.h5 --out /work/exp/five2c/train/memory --arm memory --init-from /work/exp/five/train/dynamem/memory/model.safetensors --steps 6000 --batch-size 64 --dim 128 --lr 0.0003 --seed 0 --aux-progress 0.0 --aux-past 0.0 --upweight 3.0 --history-dropout 0.15 --slot-dropout 0.0 --inject belief --belief-teacher 0.5 --aux-task 1.0 --head-scene --head-prev-action --gate-scale 10.0 --mem-pool 8 --aux-stage 1.0 --threads 2 --no-progress --stream-frames
echo "trained $(date -u +%H:%M:%S)"
dynamem eval --config /work/exp/five2c/eval.toml
echo "evaluated $(date -u +%H:%M:%S)"
