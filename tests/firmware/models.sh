#!/usr/bin/env bash
# The firmware table for every shipped model (model-weights/*.asq) at 64×48, 160×120 and 320×240
# on the emulated Cortex-M7 and Cortex-M4:
# tests/firmware/run.sh once per model and size, with the streamed schedule (full-width bands,
# 1-row strips: no halo recomputation), its digests checked against the host as always, then
# tests/firmware/profile.py --plugin once on its M7 image for the instructions of the ops without
# MACs, and the rows collected into one table.
#
#   tests/firmware/models.sh                 table to tests/firmware/target/MODELS.md
#   tests/firmware/models.sh --update-docs   also rewrites the committed tests/firmware/MODELS.md
#
# With FW_MODELS naming some of the shipped models (re-shipping one), the rows of the others are
# kept from the committed tests/firmware/MODELS.md, so the table still has every model.
#
# Not part of the test command: x4 at 320×240 alone is about 41 G emulated instructions per run
# (three runs: M7, M4 and the M7 profile, about 6 minutes on a 2-core machine), the whole table
# about 20 minutes.
# Each run's full table stays in tests/firmware/target/models/, with its profile beside it.
# Environment: AUTOSCALER_CROSS as for run.sh; FW_MODELS="a b" picks model stems
# (default: every model-weights/*.asq, cheapest first); FW_REUSE=1 keeps a run's table from
# tests/firmware/target/models/ when it is newer than its model (for adding a model).
set -euo pipefail
name=models
# shellcheck source=prologue.sh
source "$(dirname "$0")/prologue.sh" "$@"

shipped=()
for order in mcu mid single x2 x4; do
    for f in model-weights/autoscaler-"$order"-*.asq; do
        [ -f "$f" ] && shipped+=("$(basename "$f" .asq)")
    done
done
if [ -n "${FW_MODELS:-}" ]; then
    read -r -a stems <<<"$FW_MODELS"
else
    stems=("${shipped[@]}")
fi
[ "${#stems[@]}" -gt 0 ] || die "no model-weights/*.asq"
sizes=("tests/data/images/astronaut.png:64" "examples/data/motorcycle-left.png:160"
    "examples/data/motorcycle-left-320.png:320")

# The profiler's qemu plugin (tests/firmware/count_plugin.c), for the non-MAC ops column.
plugin="$fw/target/count_plugin.so"
if [ ! -f "$plugin" ] || [ "$fw/count_plugin.c" -nt "$plugin" ]; then
    mkdir -p "$fw/target"
    cc -O2 -shared -fPIC -o "$plugin" "$fw/count_plugin.c" || die "cannot build $fw/count_plugin.c"
fi

mkdir -p "$fw/target/models"
# One row of a run's table: the M7 and M4 cells of the row whose label starts with $2.
cells() {
    grep -F "| $2" "$1" | head -1 | awk -F'|' '{ gsub(/^ +| +$/, "", $3); gsub(/^ +| +$/, "", $4); print $3 "|" $4 }'
}
fps() { awk -v n="$1" 'BEGIN { printf "%.2f", 480e6 / n }'; }
share() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f %%", 100 * a / b }'; }

declare -A measured=()
for stem in "${stems[@]}"; do
    model=model-weights/$stem.asq
    [ -f "$model" ] || die "$model not found"
    for spec in "${sizes[@]}"; do
        image=${spec%%:*}
        band=${spec##*:}
        out="$fw/target/models/$stem-$band.md"
        if [ "${FW_REUSE:-0}" = 1 ] && [ -f "$out" ] && [ "$out" -nt "$model" ] && [ -f "$out.profile" ]; then
            say "$stem, $image: reusing ${out#"$root"/}"
        else
            say "$stem, $image, streamed ${band}x1"
            AUTOSCALER_FW_MODEL=$model AUTOSCALER_FW_IMAGE=$image AUTOSCALER_FW_STREAM=${band}x1 \
                FW_QEMU_TIMEOUT="${FW_QEMU_TIMEOUT:-1800}" "$fw/run.sh" >"$out.log" 2>&1 ||
                die "run.sh failed for $stem at $image (see ${out#"$root"/}.log)"
            cp "$fw/target/RESULTS.md" "$out"
            # run.sh builds under target/<toolchain>-m7: the one it just built is the newest.
            elf=$(ls -t "$fw"/target/*-m7/thumbv7em-none-eabihf/release/autoscaler-firmware | head -1)
            python3 "$fw/profile.py" "$elf" --plugin "$plugin" --top 0 --lines 0 >"$out.profile" ||
                die "profile.py failed for $stem at $image"
        fi
        nonmac=$(sed -n 's/^Ops without MACs .*: \([0-9]*\) instructions$/\1/p' "$out.profile")
        [ -n "$nonmac" ] || die "no non-MAC figure in ${out#"$root"/}.profile"
        IFS='|' read -r i7 i4 <<<"$(cells "$out" "instructions for the extraction")"
        IFS='|' read -r p7 p4 <<<"$(cells "$out" "instructions per MAC")"
        IFS='|' read -r scratch _ <<<"$(cells "$out" "  of which scratch")"
        IFS='|' read -r prepared _ <<<"$(cells "$out" "  of which prepared")"
        IFS='|' read -r s7 s4 <<<"$(cells "$out" "stack high-water")"
        IFS='|' read -r code _ <<<"$(cells "$out" "flash: code")"
        IFS='|' read -r blob _ <<<"$(cells "$out" "flash: model blob")"
        IFS='|' read -r macs _ <<<"$(cells "$out" "MACs (")"
        IFS='|' read -r untiled _ <<<"$(cells "$out" "MACs untiled")"
        recompute=$(printf '%s\n' "$untiled" | sed -n 's/.*(×\([0-9.]*\)).*/\1/p')
        digest=$(cells "$out" "descriptor digest" | cut -d'|' -f1)
        size=$(sed -n 's/.*image `[^`]*` (\([0-9]*x[0-9]*\).*/\1/p' "$out" | head -1)
        measured[$stem]+="| $stem | ${size/x/×} | $i7 / $i4 | $nonmac ($(share "$nonmac" "$i7")) | $p7 / $p4 | $macs (×$recompute) | $scratch | $prepared | $s7 / $s4 | $((scratch + prepared + s7)) / $((scratch + prepared + s4)) | $code + $blob | $(fps "$i7") / $(fps "$i4") | $digest |"$'\n'
    done
done

# Table order is the shipped order; a model not measured this time keeps its committed rows.
rows=()
for stem in "${shipped[@]}" "${stems[@]}"; do
    if [ -n "${measured[$stem]+x}" ]; then
        rows+=("${measured[$stem]%$'\n'}")
        unset "measured[$stem]"
    elif [[ " ${stems[*]} " != *" $stem "* ]]; then
        kept=$(grep "^| $stem | " "$fw/MODELS.md" || true)
        [ -n "$kept" ] || die "$stem has no rows in tests/firmware/MODELS.md (add it to FW_MODELS)"
        rows+=("$kept")
    fi
done

table="$fw/target/MODELS.md"
tmp=$(mktemp "$table.XXXXXX")
trap 'rm -f "$tmp"' EXIT
{
    echo "# Firmware table, every shipped model (generated by tests/firmware/models.sh --update-docs — do not edit)"
    echo
    echo "$(sed -n 's/^\(qemu .*\)$/\1/p' "$fw/target/models/${stems[0]}-64.md" | head -1)"
    echo
    echo "Streamed schedule (\`ExtractConfig::streamed\`, full-width bands, 1-row strips), kernel \`pairs\`, prepared once (\`Prepared::new\`: output-stage constants and residual tables; the filters are read from the blob, in flash). Each row is one \`tests/firmware/run.sh\` run, whose M7 and M4 digests matched the host engine's. Cells with two figures are M7 / M4. The 320×240 image, \`examples/data/motorcycle-left-320.png\`, is the same view as the 160×120 one (\`examples/data/LICENSE.md\`)."
    echo
    echo "Instructions per frame are the engine's: \`extract_planned\` less the test's sink (the descriptor digest, timed per tile; each run's run.sh table, as in \`RESULTS.md\`, gives both). Of which non-MAC ops (M7, share of the frame): the ops that run no multiply-accumulates — up-sampling, concat, map row copies, pyramid, attention softmax, fusion, the vertical blends, descriptor normalisation — counted per instruction by \`tests/firmware/profile.py --plugin\` (the stages of \`PROFILE.md\`) on the same M7 image; the rest is the convs (dense, depthwise, their im2col and output stages), the run loop and the strip geometry. Total RAM is scratch + prepared + stack (the painted high-water mark of the whole firmware)."
    echo
    echo "| model | image | instructions per frame | of which non-MAC ops (M7) | instructions per MAC | MACs executed (recompute ×) | scratch, bytes | prepared, bytes | stack, bytes | total RAM, bytes | flash: code + blob, bytes | frames/s at 480 MHz (upper bound) | digest |"
    echo "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"
    printf '%s\n' "${rows[@]}"
    echo
    echo "Frames per second assume one instruction per cycle at 480 MHz: an upper bound, not a measurement (a real M7 dual-issues some pairs and stalls on memory; an M4 tops out at 240 MHz or less)."
} >"$tmp"
mv "$tmp" "$table"
trap - EXIT
say "wrote ${table#"$root"/}"
if [ "$update_docs" = 1 ]; then
    cp "$table" "$fw/MODELS.md"
    say "wrote tests/firmware/MODELS.md"
fi
