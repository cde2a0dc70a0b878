#!/bin/sh
# Descriptors v3, MCU class (issue 35): the shipped mcu-c32 state (tools/train/checkpoints/
# mcu-c32-long, iteration 20 000) continued with the two levers that won their A/B
# (tools/train/README.md, "Descriptors v3: the A/B runs"): NUMERICS §13 per-picture input
# normalisation and 30 % of the pairs with wave 1's scale-heavy geometry; lr 2e-4, /5 at
# 24 000, to 26 000; validation v3's in-run subset every 1000. The ship rule (fixed before the
# run ends) is README's: valsets.py --ship-rule against validation-v3.json's shipped MCU float.
# Resumes from tools/train/runs/mcu-c32-v3 when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mcu-c32-v3 there first).
# Usage: tools/train/train_mcu_v3.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
RUN=tools/train/runs/mcu-c32-v3
INIT=
[ -f "$RUN/checkpoint.pt" ] || INIT="--init-from tools/train/checkpoints/mcu-c32-long/checkpoint.pt"
# shellcheck disable=SC2086
exec sh tools/train/matching_recipe.sh "$PY" "$RUN" tools/train/configs/mcu-c32.json \
    26000 0:0.0002,24000:0.00004 --input-norm image --scale-pairs 0.3 \
    --val-mma-protocol v3 --val-v3-pairs 4 $INIT "$@"
