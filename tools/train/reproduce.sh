#!/usr/bin/env bash
# Reproduce the shipped x4-c32 model from scratch, then evaluate and ship it.
# (Wave 1's recipe, also in tools/train/train_x4_wave1.sh; the version-2 retrain replaces it.)
#   tools/train/reproduce.sh [PYTHON]
# Resumable: rerun after an interruption and training continues from the last checkpoint.
# The recipe is the one MODEL_CARD.md describes (Adam, texture-weighted source pixels, the lr
# schedule below: 1e-3, ÷5 at 1200, back to 1e-3 at 2700, ÷5 at 5300 and at 6300; the paper's
# SGD recipe is train.py's default and is much slower here, see tools/train/README.md).
set -euo pipefail
PY="${1:-python3}"
cd "$(dirname "$0")/../.."
RUN=tools/train/runs/x4-c32
mkdir -p "$RUN"
RESUME=""
[ -f "$RUN/checkpoint.pt" ] && RESUME="--resume"
nice -n 10 "$PY" tools/train/train.py --config tools/train/configs/x4-c32.json \
    --run-dir "$RUN" --iterations 6700 --optimizer adam \
    --lr-schedule 0:0.001,1200:0.0002,2700:0.001,5300:0.0002,6300:0.00004 \
    --textured --data-cache tools/train/runs/cache --keep-every 500 --val-every 500 --seed 0 $RESUME
tools/scripts/ship-model.sh "$RUN/checkpoint.pt" autoscaler-x4-c32 "$PY"
