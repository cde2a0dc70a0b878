#!/bin/sh
# The firmware budget model (issue 38 item 3): configs/mcu-budget-c32.json (make_configs.py;
# 3 004 MACs per output pixel against mcu-c32's 5 828, a one-stage attention look-ahead, skip
# projections, F as the full-resolution 1×1 plus the up-sampled decoder) trained from scratch
# on the v3 recipe that made the shipped mcu-c32 (NUMERICS §13 per-picture input normalisation,
# 30 % scale-heavy pairs) and mcu-c32-long's schedule: lr 1e-3, /5 at 14 000 and 18 000, to
# 20 000; validation v3's in-run subset every 1000. Ship rule, fixed before the run starts:
# README "The mcu-budget-c32 run". Resumes from tools/train/runs/mcu-budget-c32 when it holds a
# checkpoint (copy the committed state from tools/train/checkpoints/mcu-budget-c32 there first).
# Usage: tools/train/train_mcu_budget.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mcu-budget-c32 tools/train/configs/mcu-budget-c32.json \
    20000 0:0.001,14000:0.0002,18000:0.00004 --input-norm image --scale-pairs 0.3 \
    --val-mma-protocol v3 --val-v3-pairs 4 "$@"
