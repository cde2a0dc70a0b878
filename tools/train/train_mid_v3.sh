#!/bin/sh
# Descriptors v3, mid class (issue 35): the shipped mid-c64 state (tools/train/checkpoints/
# mid-c64-long, iteration 12 000) continued with the two levers that won their A/B
# (tools/train/README.md, "Descriptors v3: the A/B runs"): NUMERICS §13 per-picture input
# normalisation and 30 % of the pairs with wave 1's scale-heavy geometry; lr 2e-4, /5 at
# 15 000, to 16 000; validation v3's in-run subset every 1000. The ship rule (fixed before the
# run ends) is README's: valsets.py --ship-rule against validation-v3.json's shipped mid float.
# Resumes from tools/train/runs/mid-c64-v3 when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mid-c64-v3 there first).
# Usage: tools/train/train_mid_v3.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
RUN=tools/train/runs/mid-c64-v3
INIT=
[ -f "$RUN/checkpoint.pt" ] || INIT="--init-from tools/train/checkpoints/mid-c64-long/checkpoint.pt"
# shellcheck disable=SC2086
exec sh tools/train/matching_recipe.sh "$PY" "$RUN" tools/train/configs/mid-c64.json \
    16000 0:0.0002,15000:0.00004 --input-norm image --scale-pairs 0.3 \
    --val-mma-protocol v3 --val-v3-pairs 4 $INIT "$@"
