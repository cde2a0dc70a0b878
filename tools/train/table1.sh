#!/usr/bin/env bash
# The paper's Table 1 (wave 1's architecture study) on our validation pairs: trains every learned
# row for the same budget on the same data stream, then evaluates them all
# (tools/train/table1.py) into model-weights/RESULTS.md and model-weights/table1.json. It ships
# nothing: the shipped single, x2 and x4 are the version-2 retrains
# (tools/train/train_table1.sh), which RESULTS.md compares in a table of their own.
#   tools/train/table1.sh [PYTHON]
# Resumable. The AutoScaler x4 row is wave 1's x4 run at the same iteration
# (tools/train/train_x4_wave1.sh trains it; its learning rate is constant until after that point).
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
    echo "tools/train/runs/x4-c32/checkpoint-$ITERATIONS.pt missing: run tools/train/train_x4_wave1.sh first" >&2
    exit 1
}
cargo build --release -q -p autoscaler-tools --bin autoscaler --bin convert-weights
"$PY" tools/train/table1.py --iteration $ITERATIONS --json model-weights/table1.json \
    --markdown model-weights/RESULTS.md
