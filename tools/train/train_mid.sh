#!/bin/sh
# The mid-c64 run with the whole-image matching loss on real-photo pairs (issue 16).
# Planned as 12 000 iterations (lr /5 at 10 000 and 11 000); cut at iteration 1100, before any
# later validation was seen, to 4 000 (lr /5 at 3 300 and 3 700) so that it ships within a session.
# Resumes from tools/train/runs/mid-c64 when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mid-c64 there first: see tools/train/README.md).
# Usage: tools/train/train_mid.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mid-c64 tools/train/configs/mid-c64.json \
    4000 0:0.001,3300:0.0002,3700:0.00004 "$@"
