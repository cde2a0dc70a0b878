#!/usr/bin/env bash
# Ships a trained checkpoint as the model in model-weights/: exports the float files, then
# tools/scripts/convert-model.sh regenerates everything derived from them (the quantized blob
# and its conversion report, the pinned descriptor digests the tests check, the validation
# metrics for the model card and, for autoscaler-mcu-c32, the firmware table).
#
#   tools/scripts/ship-model.sh CHECKPOINT [NAME] [PYTHON]
#     CHECKPOINT  a train.py checkpoint, e.g. tools/train/runs/x4-c32/checkpoint.pt
#     NAME        default autoscaler-x4-c32
#     PYTHON      an interpreter with tools/train/requirements.txt (default python3)
#   EVAL_FLAGS (environment) extra tools/train/eval.py flags, e.g. "--no-baselines" when
#     re-shipping a model whose card already has this validation set's baseline rows
set -euo pipefail
ck="${1:?usage: ship-model.sh CHECKPOINT [NAME] [PYTHON]}"
name="${2:-autoscaler-x4-c32}"
py="${3:-python3}"
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
out="model-weights/$name"

echo "==> export $ck -> $out.{safetensors,json}"
"$py" tools/train/export.py --checkpoint "$ck" --out "$out" --no-golden

"$root/tools/scripts/convert-model.sh" "$name" "$py"
echo "shipped $name from $ck"
