#!/bin/sh
# The mcu-c32 run with the whole-image matching loss on real-photo pairs (issue 16).
# Resumes from tools/train/runs/mcu-c32 when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mcu-c32 there first: see tools/train/README.md).
# Usage: tools/train/train_mcu.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mcu-c32 tools/train/configs/mcu-c32.json \
    5200 0:0.001,4600:0.0002,5000:0.00004 "$@"
