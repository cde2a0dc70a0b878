#!/usr/bin/env bash
# Reproduce the shipped x4-c32 model from scratch, then evaluate and ship it.
#   tools/train/reproduce.sh [PYTHON]
# Resumable: rerun after an interruption and training continues from the last checkpoint.
# The recipe is the one MODEL_CARD.md describes (Adam 1e-3, one ÷5 drop at half the budget,
# texture-weighted source pixels; the paper's SGD recipe is train.py's default and is much
# slower here, see tools/train/README.md).
set -euo pipefail
PY="${1:-python3}"
cd "$(dirname "$0")/../.."
RUN=tools/train/runs/x4-c32
mkdir -p "$RUN"
RESUME=""
[ -f "$RUN/checkpoint.pt" ] && RESUME="--resume"
nice -n 10 "$PY" tools/train/train.py --config tools/train/configs/x4-c32.json \
    --run-dir "$RUN" --iterations 2000 --lr-drops 1 --lr-step 1200 --optimizer adam --lr 0.001 \
    --textured --data-cache tools/train/runs/cache --keep-every 500 --val-every 500 --seed 0 $RESUME
tools/scripts/ship-model.sh "$RUN/checkpoint.pt" autoscaler-x4-c32 "$PY"
