#!/bin/sh
# The streaming-shaped MCU model (configs/mcu-stream-c32.json, make_configs.py: skip
# projections, a pointwise deepest stage, a one-stage attention net on F; 5,613 MACs per pixel,
# 35 % less streamed scratch than mcu-c32; issues 16 and 17) on mcu-c32-long's recipe and
# schedule: 20 000 iterations, lr 1e-3, /5 at 14 000 and 18 000. The data stream is the same
# (seed, iteration), so its validation every 1000 iterations compares with mcu-c32-long's at
# the same iteration, architecture against architecture.
# Resumes from tools/train/runs/mcu-stream-c32 when it holds a checkpoint (copy the committed
# state from tools/train/checkpoints/mcu-stream-c32 there first: see tools/train/README.md).
# Usage: tools/train/train_mcu_stream.sh [PYTHON] [extra train.py flags, e.g. --stop-at N]
PY=${1:-python}
[ $# -gt 0 ] && shift
exec sh tools/train/matching_recipe.sh "$PY" tools/train/runs/mcu-stream-c32 tools/train/configs/mcu-stream-c32.json \
    20000 0:0.001,14000:0.0002,18000:0.00004 "$@"
