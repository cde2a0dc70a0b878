#!/bin/sh
# The whole-image matching recipe on real-photo pairs (issue 16) that train_mcu.sh,
# train_mcu_long.sh and train_mid.sh run with their own model, length and schedule: Adam,
# 192-px crops of real-photo and texture pairs, the 201-candidate window loss plus the dense
# whole-image softmax (temperature 0.07), one thread, a checkpoint every 100 iterations and the
# real-pair validation every 1000. Resumes from RUN when it holds a checkpoint.
# Usage: tools/train/matching_recipe.sh PYTHON RUN CONFIG ITERATIONS LR_SCHEDULE [train.py flags]
[ $# -ge 5 ] || { echo "usage: $0 PYTHON RUN CONFIG ITERATIONS LR_SCHEDULE [flags]" >&2; exit 2; }
PY=$1 RUN=$2 CONFIG=$3 ITERATIONS=$4 SCHEDULE=$5
shift 5
RESUME=
[ -f "$RUN/checkpoint.pt" ] && RESUME=--resume
exec nice -n 10 "$PY" tools/train/train.py --config "$CONFIG" --run-dir "$RUN" \
    --iterations "$ITERATIONS" --optimizer adam --lr-schedule "$SCHEDULE" \
    --textured --crop 192 --pairs 2 --pairs-source real \
    --loss matching --temperature 0.07 --w-window 1 --w-dense 1 --dense-stride 4 --dense-points 256 \
    --threads 1 --checkpoint-every 100 --keep-every 1000 --log-every 10 \
    --val-every 1000 --val-pairs 16 --val-mma-every 1000 $RESUME "$@"
