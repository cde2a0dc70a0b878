#!/bin/sh
# The mid-c64 run with the whole-image matching loss on real-photo pairs (issue 16).
# Planned as 12 000 iterations (lr /5 at 10 000 and 11 000); cut at iteration 1100, before any
# later validation was seen, to 4 000 (lr /5 at 3 300 and 3 700) so that it ships within a session.
# Resumes from tools/train/runs/mid-c64 when it holds a checkpoint (copy the committed state
# from tools/train/checkpoints/mid-c64 there first: see tools/train/README.md).
# Usage: tools/train/train_mid.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
RUN=tools/train/runs/mid-c64
RESUME=
[ -f $RUN/checkpoint.pt ] && RESUME=--resume
exec nice -n 10 "$PY" tools/train/train.py --config tools/train/configs/mid-c64.json --run-dir $RUN \
    --iterations 4000 --optimizer adam --lr-schedule 0:0.001,3300:0.0002,3700:0.00004 \
    --textured --crop 192 --pairs 2 --pairs-source real \
    --loss matching --temperature 0.07 --w-window 1 --w-dense 1 --dense-stride 4 --dense-points 256 \
    --threads 1 --checkpoint-every 100 --keep-every 1000 --log-every 10 \
    --val-every 1000 --val-pairs 16 --val-mma-every 1000 $RESUME "$@"
