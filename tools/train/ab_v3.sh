#!/bin/sh
# Descriptors v3 (issue 35): the recipe's short A/B runs. Every arm continues the shipped MCU
# model's committed state (checkpoints/mcu-c32-long, iteration 20 000) on the same data stream
# (seed 0, pairs 40 000 onwards, rendered once into a cache the arms share) at a constant lr of
# 2e-4 to iteration END, with the real-pair validation every 250 iterations; the arms differ in
# one lever each:
#   base         the shipped recipe, unchanged
#   inorm-image  NUMERICS §13 per-image input normalisation (--input-norm image)
#   inorm-local  NUMERICS §13 local input normalisation, 65×65 window (--input-norm local)
#   fine         the pixel-precision term (losses.py) at weight 1, ±3 px
#   scale        30 % of the pairs with wave 1's scale-heavy geometry (train_pairs.py)
#   camera       30 % of the pairs through two cameras' exposures (train_pairs.camera_views)
# Usage: tools/train/ab_v3.sh PYTHON ARM [END, default 21500] [extra train.py flags]
# Resumes when runs/ab-v3-ARM holds a checkpoint.
[ $# -ge 2 ] || { echo "usage: $0 PYTHON ARM [END] [flags]" >&2; exit 2; }
PY=$1 ARM=$2 END=${3:-21500}
[ $# -ge 3 ] && shift 3 || shift 2
case $ARM in
    base) FLAGS= ;;
    inorm-image) FLAGS="--input-norm image" ;;
    inorm-local) FLAGS="--input-norm local" ;;
    fine) FLAGS="--w-fine 1 --fine-radius 3" ;;
    scale) FLAGS="--scale-pairs 0.3" ;;
    camera) FLAGS="--camera-pairs 0.3" ;;
    *) echo "$0: unknown arm $ARM" >&2; exit 2 ;;
esac
RUN=tools/train/runs/ab-v3-$ARM
INIT=
[ -f "$RUN/checkpoint.pt" ] || INIT="--init-from tools/train/checkpoints/mcu-c32-long/checkpoint.pt"
# shellcheck disable=SC2086
exec sh tools/train/matching_recipe.sh "$PY" "$RUN" tools/train/configs/mcu-c32.json "$END" 0:0.0002 \
    --data-cache tools/train/runs/cache-ab-v3 --val-every 250 --val-mma-every 250 $INIT $FLAGS "$@"
