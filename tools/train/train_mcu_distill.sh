#!/bin/sh
# mcu-c32 taught by mid-c64 (issue 16): the shipped MCU model's state (mcu-c32-long at the end of
# its 20 000 iterations: model, Adam state, data stream) continued for 6 000 more iterations of
# its recipe plus the distillation term (losses.py: KL from the shipped mid-c64's similarities
# over the whole-image candidates, weight 1): lr 1e-3, ÷5 at 24 000 and 25 000. It replaces the
# shipped MCU model only if its whole-image validation at 26 000 beats 31.0 %.
# First start: cp -r tools/train/checkpoints/mcu-c32-long tools/train/runs/mcu-c32-distill
# Usage: tools/train/train_mcu_distill.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mcu-c32-distill tools/train/configs/mcu-c32.json \
    26000 0:0.001,24000:0.0002,25000:0.00004 \
    --distill-from tools/train/checkpoints/mid-c64-long/checkpoint.pt --w-distill 1 "$@"
