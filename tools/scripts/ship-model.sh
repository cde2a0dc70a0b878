#!/usr/bin/env bash
# Ships a trained checkpoint as the model in model-weights/: exports the float files, then
# tools/scripts/convert-model.sh regenerates everything derived from them (the quantized blob
# and its conversion report, the pinned descriptor digests the tests check, the validation
# metrics for the model card and, for autoscaler-mcu-c32, the firmware table). Then the files
# that compare the shipped models: the model's degradation-set row in
# tools/train/validation-degradation.json, the quality-against-MACs plot, and its rows of the
# firmware table of every model (tests/firmware/MODELS.md). Last it prints the model card and
# VALIDATION.md rows (tools/train/card_rows.py) for pasting: prose around them is written by hand.
#
#   tools/scripts/ship-model.sh CHECKPOINT [NAME] [PYTHON]
#     CHECKPOINT  a train.py checkpoint, e.g. tools/train/checkpoints/x4-c32-v2/checkpoint.pt
#     NAME        default autoscaler-x4-c32
#     PYTHON      an interpreter with tools/train/requirements.txt (default python3)
#   EVAL_FLAGS (environment) extra tools/train/eval.py flags, e.g. "--no-baselines --threads 2"
#     when re-shipping a model whose card already has this validation set's baseline rows
#   WHOLEVAL_FLAGS extra tools/train/wholeval.py flags for the degradation set, e.g. "--threads 2"
#   EXPORT_FLAGS extra tools/train/export.py flags, e.g. "--normalize-rounding norm-exact" (the
#     v3 models: NUMERICS.md §12's norm correction)
#   SHIP_FIRMWARE=0 skips the firmware rows (emulating x4 at 160×120 takes several minutes)
set -euo pipefail
ck="${1:?usage: ship-model.sh CHECKPOINT [NAME] [PYTHON]}"
name="${2:-autoscaler-x4-c32}"
py="${3:-python3}"
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
out="model-weights/$name"
[ -f "$ck" ] || { echo "ship-model.sh: checkpoint $ck does not exist" >&2; exit 1; }

echo "==> export $ck -> $out.{safetensors,json}"
# shellcheck disable=SC2086
"$py" tools/train/export.py --checkpoint "$ck" --out "$out" --no-golden ${EXPORT_FLAGS:-}

"$root/tools/scripts/convert-model.sh" "$name" "$py"

# wholeval.py labels a result by the checkpoint path as given, from tools/train (as the
# committed keys are), and its iteration.
ck_train="$(realpath --relative-to=tools/train "$ck")"
echo "==> degradation set ($ck_train) -> tools/train/validation-degradation.json"
deg="$(mktemp /tmp/ship-degradation.XXXXXX.json)"
trap 'rm -f "$deg"' EXIT
(cd tools/train && "$py" wholeval.py --set degradation --checkpoint "$ck_train" --json "$deg" ${WHOLEVAL_FLAGS:-})
key="$("$py" - "$deg" <<'PY'
import json, os, sys
path = "tools/train/validation-degradation.json"
with open(path) as f:
    table = json.load(f)
with open(sys.argv[1]) as f:
    new = {k: v for k, v in json.load(f).items() if k != "ncc9"}
table.update(new)
with open(path + ".tmp", "w") as f:
    json.dump(table, f, indent=1)
    f.write("\n")
os.replace(path + ".tmp", path)
print(next(iter(new)))
PY
)"

echo "==> quality plot -> model-weights/quality-vs-macs.png"
# validation-real.json holds the models shipped before eval.py measured real pairs; a model's own
# eval.json, later on the command line, replaces its entry.
evals=()
for order in mcu mid single x2 x4; do
    for f in model-weights/autoscaler-"$order"-*.eval.json; do
        [ -f "$f" ] && evals+=("$f")
    done
done
"$py" tools/train/quality_plot.py --out model-weights/quality-vs-macs.png \
    tools/train/validation-real.json "${evals[@]}"

if [ "${SHIP_FIRMWARE:-1}" != 0 ]; then
    echo "==> firmware rows -> tests/firmware/MODELS.md"
    FW_MODELS="$name" tests/firmware/models.sh --update-docs
fi

echo "==> rows for MODEL_CARD.md and VALIDATION.md"
"$py" tools/train/card_rows.py "$name" --degradation "$key"
echo "shipped $name from $ck"
