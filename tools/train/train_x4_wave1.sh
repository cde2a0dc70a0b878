#!/usr/bin/env bash
# Wave 1's x4-c32 run (issue 3): the paper's x4 trained with the synthetic 201-candidate loss,
# 6 700 iterations. It was the shipped x4 until the version-2 retrain (tools/train/reproduce.sh)
# replaced it; its final state stays committed in tools/train/checkpoints/x4-c32/, and its
# checkpoint at iteration 1000 is the AutoScaler x4 row of the wave-1 Table 1 (table1.sh).
#   tools/train/train_x4_wave1.sh [PYTHON]
# Resumable: rerun after an interruption and training continues from the last checkpoint.
# The recipe: Adam, texture-weighted source pixels, lr 1e-3, ÷5 at 1200, back to 1e-3 at 2700,
# ÷5 at 5300 and at 6300 (the paper's SGD recipe is train.py's default and is much slower here,
# see tools/train/README.md). It is not shipped: ship-model.sh would add it to model-weights/, the
# quality plot and the firmware table. Evaluate or export it on its own:
#   python tools/train/eval.py --checkpoint tools/train/runs/x4-c32/checkpoint.pt --protocol real
#   python tools/train/export.py --checkpoint tools/train/runs/x4-c32/checkpoint.pt --out DIR/NAME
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
