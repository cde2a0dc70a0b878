#!/usr/bin/env bash
# The paper's Table 1 on our validation pairs: trains every learned row for the same budget on
# the same data stream, then evaluates them all (tools/train/table1.py) into
# model-weights/RESULTS.md and model-weights/table1.json, and ships the AutoScaler x2 row as
# model-weights/autoscaler-x2-c32.* (tools/scripts/ship-model.sh). The shipped single-c32 is no
# longer this study's row: it is the version-2 retrain (tools/train/train_table1.sh single), and
# x2 and x4 follow it when their retrains finish.
#   tools/train/table1.sh [PYTHON]
# Resumable. The AutoScaler x4 row is the shipped run's checkpoint at the same iteration
# (tools/train/reproduce.sh trains it; its learning rate is constant until after that point).
set -euo pipefail
PY="${1:-python3}"
ITERATIONS=1000
cd "$(dirname "$0")/../.."
for v in single concat2 x2 cnn31 daisy-attention; do
    RUN=tools/train/runs/table1-$v-c32
    RESUME=""
    [ -f "$RUN/checkpoint.pt" ] && RESUME="--resume"
    nice -n 10 "$PY" tools/train/train.py --config tools/train/configs/$v-c32.json \
        --run-dir "$RUN" --iterations $ITERATIONS --lr-drops 0 --optimizer adam --lr 0.001 --textured \
        --data-cache tools/train/runs/cache --keep-every 500 --val-every 500 --seed 0 $RESUME
done
[ -f tools/train/runs/x4-c32/checkpoint-$ITERATIONS.pt ] || {
    echo "tools/train/runs/x4-c32/checkpoint-$ITERATIONS.pt missing: run tools/train/reproduce.sh first" >&2
    exit 1
}
cargo build --release -q -p autoscaler-tools --bin autoscaler --bin convert-weights
"$PY" tools/train/table1.py --iteration $ITERATIONS --json model-weights/table1.json \
    --markdown model-weights/RESULTS.md
for v in x2; do
    tools/scripts/ship-model.sh tools/train/runs/table1-$v-c32/checkpoint-$ITERATIONS.pt autoscaler-$v-c32 "$PY"
done
