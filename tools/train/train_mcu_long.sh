#!/bin/sh
# The mcu-c32 recipe on its originally planned schedule (issue 16): 20 000 iterations, lr 1e-3,
# /5 at 14 000 and 18 000. The shipped mcu-c32 is the same recipe cut to 5 200 iterations
# (train_mcu.sh); this run spans sessions and ships when its whole-image validation beats it.
# Resumes from tools/train/runs/mcu-c32-long when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mcu-c32-long there first: see tools/train/README.md).
# Usage: tools/train/train_mcu_long.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
RUN=tools/train/runs/mcu-c32-long
RESUME=
[ -f $RUN/checkpoint.pt ] && RESUME=--resume
exec nice -n 10 "$PY" tools/train/train.py --config tools/train/configs/mcu-c32.json --run-dir $RUN \
    --iterations 20000 --optimizer adam --lr-schedule 0:0.001,14000:0.0002,18000:0.00004 \
    --textured --crop 192 --pairs 2 --pairs-source real \
    --loss matching --temperature 0.07 --w-window 1 --w-dense 1 --dense-stride 4 --dense-points 256 \
    --threads 1 --checkpoint-every 100 --keep-every 1000 --log-every 10 \
    --val-every 1000 --val-pairs 16 --val-mma-every 1000 $RESUME "$@"
