#!/bin/sh
# The paper's Table 1 models (single, x2, x4; configs/*-c32-v2.json: the paper's architecture
# with the descriptor normalisation) retrained with the whole-image matching recipe, all on the
# same budget so that Table 1 compares them fairly (issue 16): 4 000 iterations, lr 1e-3, /5 at
# 3 300 and 3 700 (the mid-c64 schedule). Resumes from tools/train/runs/MODEL-c32-v2 when it
# holds a checkpoint (copy a committed state from tools/train/checkpoints/ there first: see
# tools/train/README.md); a run spans sessions.
# Usage: tools/train/train_table1.sh single|x2|x4 [PYTHON] [extra train.py flags, e.g. --stop-at N]
case "$1" in
single | x2 | x4) MODEL=$1 ;;
*) echo "usage: $0 single|x2|x4 [PYTHON] [train.py flags]" >&2; exit 2 ;;
esac
shift
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" "tools/train/runs/$MODEL-c32-v2" \
    "tools/train/configs/$MODEL-c32-v2.json" 4000 0:0.001,3300:0.0002,3700:0.00004 "$@"
