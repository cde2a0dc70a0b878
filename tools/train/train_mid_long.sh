#!/bin/sh
# The mid-c64 run on its originally planned length (issue 16): 12 000 iterations, /5 at 10 000
# and 11 000. The shipped mid-c64 is that recipe cut to 4 000 iterations (train_mid.sh, lr /5 at
# 3 300 and 3 700); this run continues its final state (model, Adam state, data stream at
# iteration 4 000) with the lr back at 1e-3, a warm restart, rather than repeat 3 300 identical
# iterations. It spans sessions and ships only if its whole-image validation beats mid-c64's.
# First start: cp -r tools/train/checkpoints/mid-c64 tools/train/runs/mid-c64-long; later starts
# resume from tools/train/runs/mid-c64-long (copy the committed state from
# tools/train/checkpoints/mid-c64-long there first: see tools/train/README.md).
# Usage: tools/train/train_mid_long.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mid-c64-long tools/train/configs/mid-c64.json \
    12000 0:0.001,10000:0.0002,11000:0.00004 "$@"
