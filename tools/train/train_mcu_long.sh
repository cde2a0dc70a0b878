#!/bin/sh
# The mcu-c32 recipe on its originally planned schedule (issue 16): 20 000 iterations, lr 1e-3,
# /5 at 14 000 and 18 000. The shipped mcu-c32 is the same recipe cut to 5 200 iterations
# (train_mcu.sh); this run spans sessions and ships when its whole-image validation beats it.
# Resumes from tools/train/runs/mcu-c32-long when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mcu-c32-long there first: see tools/train/README.md).
# Usage: tools/train/train_mcu_long.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mcu-c32-long tools/train/configs/mcu-c32.json \
    20000 0:0.001,14000:0.0002,18000:0.00004 "$@"
