#!/usr/bin/env bash
# Converts a shipped float model (model-weights/NAME.{safetensors,json}) into its quantized
# blob again and regenerates everything derived from the blob: the conversion report, the
# pinned descriptor digests the tests check, the validation metrics (float and int8) for the
# model card, and, for the model the firmware embeds (autoscaler-mcu-c32), the firmware table.
# tools/scripts/ship-model.sh runs it after exporting a checkpoint; run it alone after a
# change to the converter.
#
#   tools/scripts/convert-model.sh NAME [PYTHON]
#     NAME        e.g. autoscaler-mcu-c32
#     PYTHON      an interpreter with tools/train/requirements.txt (default python3)
#   EVAL_FLAGS (environment) extra tools/train/eval.py flags, e.g. "--no-baselines" when
#     the card already has this validation set's baseline rows
set -euo pipefail
name="${1:?usage: convert-model.sh NAME [PYTHON]}"
py="${2:-python3}"
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
out="model-weights/$name"
for f in "$out.safetensors" "$out.json"; do
    [ -f "$f" ] || { echo "convert-model.sh: $f does not exist" >&2; exit 1; }
done

echo "==> convert (calibration: tests/data/calibration; fidelity: tests/data/images)"
cargo build --release -q -p autoscaler-tools --bin convert-weights
cargo build --release -q -p autoscaler --example digest
cargo build --release -q -p autoscaler-tools --bin autoscaler
target/release/convert-weights --weights "$out.safetensors" --config "$out.json" \
    --calibration tests/data/calibration --eval-images tests/data/images \
    --output "$out.asq" --report "$out.report.json"

echo "==> pinned digests -> $out.digests"
tmp="$(mktemp "$out.digests.XXXXXX")"
chmod 644 "$tmp"
trap 'rm -f "$tmp"' EXIT
{
    echo "# image tile digest — int8 descriptors of $name.asq (autoscaler::digest), checked by tests/engine_shipped.rs"
    for img in tests/data/images/*.png; do
        for tile in 0 16; do
            if [ "$tile" = 0 ]; then d=$(target/release/examples/digest "$out.asq" "$img" | sed -n 's/^digest: //p')
            else d=$(target/release/examples/digest "$out.asq" "$img" --tile "$tile" | sed -n 's/^digest: //p'); fi
            echo "$img $tile $d"
        done
    done
} > "$tmp"
mv "$tmp" "$out.digests"
trap - EXIT

echo "==> validation metrics -> $out.eval.json"
"$py" tools/train/eval.py --weights "$out.safetensors" --config "$out.json" --blob "$out.asq" \
    --json "$out.eval.json" ${EVAL_FLAGS:-}

if [ "$name" = autoscaler-mcu-c32 ] && [ -x tests/firmware/run.sh ]; then
    cargo build --release -q -p autoscaler-tools --bin autoscaler  # re-embed the new blob
    echo "==> firmware table"
    AUTOSCALER_CROSS=debian tests/firmware/run.sh --update-docs
fi
echo "converted $name"
