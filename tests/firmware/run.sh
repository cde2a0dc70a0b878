#!/usr/bin/env bash
# Builds the firmware for Cortex-M7 and Cortex-M4, runs it on qemu (mps2-an500, mps2-an386),
# compares its descriptor digest with the host engine's for the same model and image, and writes
# the results table. Exits non-zero on any mismatch or failure.
#
#   tests/firmware/run.sh                  the test; its table goes to tests/firmware/target/RESULTS.md
#   tests/firmware/run.sh --update-docs    also rewrites the committed tests/firmware/RESULTS.md and
#                                          README's firmware section (shipped model only)
#
# The test never modifies tracked files. With the shipped model it also checks the rows of the
# committed table that no toolchain changes (model and image bytes, scratch, MACs, digest), so a
# stale table fails it; code size, stack and instruction counts differ between compilers (rustup's
# rustc and Debian's) and are regenerated only by --update-docs, whose table names its compiler.
#
# Environment (all optional):
#   AUTOSCALER_FW_MODEL  quantized model blob (.asq), relative to the repository root;
#                        default: the shipped model-weights/autoscaler-mcu-c32.asq, else (before
#                        training has produced it) tests/data/random/random-x4-c8.safetensors
#                        quantized by convert-weights
#   AUTOSCALER_FW_IMAGE  8-bit RGB PNG; default tests/data/images/astronaut.png (64×48)
#   AUTOSCALER_FW_TILE   output tile edge the firmware uses; default 16
#   AUTOSCALER_FW_STREAM BANDxSTRIP: the streamed schedule (ExtractConfig::streamed) instead of
#                        tiles, e.g. 64x1; default unset (tiles)
#   AUTOSCALER_CROSS     auto (default), rustup or debian: the cross toolchain, chosen by
#                        tools/scripts/cross-toolchain.sh (the rustup target if it is or can be
#                        installed, else Debian's rustc-web with -Zbuild-std=core and lld-22)
#   FW_QEMU_TIMEOUT      seconds per emulated run; default 300
#
# Instruction counts: qemu runs with `-icount shift=0` (every instruction advances virtual time by
# exactly 1 ns) and the firmware reads the CMSDK timer (25 MHz, 40 ns a tick) before and after the
# extraction, so instructions = ticks × 40, to ±40. A known 2,000,000-instruction loop is
# measured the same way on every run and must come out within ±80 of that. The sink (the
# descriptor digest) is timed around each tile it takes; the tables give the engine's figure,
# the extraction less the sink's.
set -euo pipefail
name=firmware
# shellcheck source=prologue.sh
source "$(dirname "$0")/prologue.sh" "$@"

target=thumbv7em-none-eabihf
timeout_s="${FW_QEMU_TIMEOUT:-300}"

for tool in qemu-system-arm llvm-size-22 llvm-objdump-22 python3; do
    command -v "$tool" >/dev/null || die "$tool not found (apt-get install qemu-system-arm llvm-22 lld-22)"
done

# --- inputs --------------------------------------------------------------------------------
shipped=model-weights/autoscaler-mcu-c32.asq
committed="$fw/RESULTS.md"
results="$fw/target/RESULTS.md"
mkdir -p "$fw/target"
if [ -z "${AUTOSCALER_FW_MODEL:-}" ]; then
    if [ -f "$shipped" ]; then
        AUTOSCALER_FW_MODEL=$shipped
    else
        # Until training has produced the shipped model: the committed random-init x4 C=8 float
        # model, quantized here by convert-weights (deterministic: same bytes every time).
        AUTOSCALER_FW_MODEL=tests/firmware/target/random-x4-c8.asq
        say "warning: no shipped $shipped yet; using the random-init test model, converted to $AUTOSCALER_FW_MODEL"
        mkdir -p tests/firmware/target
        cargo build -q --release -p autoscaler-tools --bin convert-weights || die "cannot build convert-weights"
        target/release/convert-weights --weights tests/data/random/random-x4-c8.safetensors \
            --config tests/data/random/random-x4-c8.json --calibration tests/data/calibration \
            --output "$AUTOSCALER_FW_MODEL" >/dev/null || die "convert-weights failed"
    fi
fi
export AUTOSCALER_FW_MODEL
export AUTOSCALER_FW_IMAGE="${AUTOSCALER_FW_IMAGE:-tests/data/images/astronaut.png}"
export AUTOSCALER_FW_TILE="${AUTOSCALER_FW_TILE:-16}"
export AUTOSCALER_FW_STREAM="${AUTOSCALER_FW_STREAM:-}"
[ -f "$AUTOSCALER_FW_MODEL" ] || die "model $AUTOSCALER_FW_MODEL not found"
[ -f "$AUTOSCALER_FW_IMAGE" ] || die "image $AUTOSCALER_FW_IMAGE not found"
if [ "$update_docs" = 1 ] && { [ "$AUTOSCALER_FW_MODEL" != "$shipped" ] ||
    [ "$AUTOSCALER_FW_IMAGE" != tests/data/images/astronaut.png ] || [ "$AUTOSCALER_FW_TILE" != 16 ] ||
    [ -n "$AUTOSCALER_FW_STREAM" ]; }; then
    die "--update-docs documents the shipped model on the default image and tile only"
fi
if [ -n "$AUTOSCALER_FW_STREAM" ]; then
    schedule="streamed bands × strips $AUTOSCALER_FW_STREAM"
else
    schedule="output tile $AUTOSCALER_FW_TILE×$AUTOSCALER_FW_TILE"
fi
say "model $AUTOSCALER_FW_MODEL, image $AUTOSCALER_FW_IMAGE, $schedule"

# --- toolchain -----------------------------------------------------------------------------
. "$root/tools/scripts/cross-toolchain.sh"
cross_toolchain "$target" || die "no cross toolchain"
say "toolchain: $cross_desc"

# --- host digest ---------------------------------------------------------------------------
# The host engine, untiled, over a full descriptor buffer (examples/digest.rs).
say "host: cargo run --release --example digest"
host_out=$(cargo run -q --release --example digest -- "$AUTOSCALER_FW_MODEL" "$AUTOSCALER_FW_IMAGE") ||
    die "host digest failed"
host_digest=$(printf '%s\n' "$host_out" | sed -n 's/^digest: //p')
[ -n "$host_digest" ] || die "host digest tool printed no digest"
say "host digest $host_digest"

# --- build and run per core ----------------------------------------------------------------
declare -A out elf
status=0
for core in m7 m4; do
    case $core in
        m7) cpu=cortex-m7; machine=mps2-an500 ;;
        m4) cpu=cortex-m4; machine=mps2-an386 ;;
    esac
    say "build $core ($cpu)"
    # Panic locations embed source paths: remapping the checkout makes the image, and the flash
    # sizes in the table, the same wherever the repository was cloned.
    (cd "$fw" && env "${cross_env[@]}" \
        RUSTFLAGS="-C link-arg=-Tlink.x -C target-cpu=$cpu --remap-path-prefix=$root=autoscaler" \
        nice -n 5 cargo build -q --release --target "$target" --target-dir "target/$cross_path-$core" "${cross_flags[@]}") ||
        die "build for $core failed"
    elf[$core]="$fw/target/$cross_path-$core/$target/release/autoscaler-firmware"
    say "run $machine ($cpu), timeout ${timeout_s}s"
    rc=0
    out[$core]=$(timeout "$timeout_s" qemu-system-arm -machine "$machine" -cpu "$cpu" -nographic \
        -monitor none -serial none -semihosting-config enable=on,target=native \
        -icount shift=0 -kernel "${elf[$core]}" 2>&1) || rc=$?
    printf '%s\n' "${out[$core]}" | sed "s/^/  [$core] /"
    if [ "$rc" -eq 124 ]; then
        die "$machine run timed out after ${timeout_s}s"
    elif [ "$rc" -ne 0 ]; then
        die "$machine run failed with exit code $rc"
    fi
done

field() { printf '%s\n' "${out[$1]}" | sed -n "s/^$2: //p" | head -1; }

for core in m7 m4; do
    d=$(field "$core" digest)
    if [ "$d" = "$host_digest" ]; then
        say "$core digest $d matches the host; engine $(($(field "$core" instructions) - $(field "$core" sink_instructions))) instructions"
    else
        say "$core digest '${d}' DIFFERS from the host's $host_digest"
        status=1
    fi
    cal=$(field "$core" calibration | awk '{print $1}')
    if [ -z "$cal" ] || [ $((cal > 2000000 ? cal - 2000000 : 2000000 - cal)) -gt 80 ]; then
        say "$core timer calibration off: '$cal' instructions measured for 2000000"
        status=1
    fi
done

# --- results table -------------------------------------------------------------------------
# Section sizes from the ELF: code = vector table + .text; the model blob and the test image are
# statics in .rodata whose sizes the firmware prints.
section() { llvm-size-22 -A "$1" | awk -v s="$2" '$1 == s { print $2; f = 1 } END { if (!f) print 0 }'; }
row() { printf '| %s | %s | %s |\n' "$1" "$2" "$3"; }
declare -A code rodata ram model_len image_len scratch prepared stack instr sink macs ipm
for core in m7 m4; do
    e=${elf[$core]}
    code[$core]=$(($(section "$e" .vector_table) + $(section "$e" .text)))
    rodata[$core]=$(section "$e" .rodata)
    ram[$core]=$(($(section "$e" .data) + $(section "$e" .bss) + $(section "$e" .uninit)))
    model_len[$core]=$(field "$core" model_bytes)
    image_len[$core]=$(field "$core" image_bytes)
    scratch[$core]=$(field "$core" scratch_bytes)
    prepared[$core]=$(field "$core" prepared_bytes)
    stack[$core]=$(field "$core" stack_high_water)
    # The engine's instructions: the extraction's call less what its sink (the test's digest,
    # timed in the firmware's TimedSink) spent.
    instr[$core]=$(($(field "$core" instructions) - $(field "$core" sink_instructions)))
    sink[$core]=$(field "$core" sink_instructions)
    macs[$core]=$(field "$core" macs)
    ipm[$core]=$(awk -v i="${instr[$core]}" -v m="${macs[$core]}" 'BEGIN { printf "%.2f", (m > 0 ? i / m : 0) }')
done
other_const() { echo $((${rodata[$1]} - ${model_len[$1]} - ${image_len[$1]})); }

# The conv kernel's innermost multiply-accumulate loops, from each ELF's disassembly
# (hot_loop.py), and the DSP multiply-accumulates in the whole M7 binary.
declare -A loops
for core in m7 m4; do
    dis="$fw/target/$cross_path-$core/disassembly.txt"
    llvm-objdump-22 -d --no-show-raw-insn "${elf[$core]}" >"$dis"
    loops[$core]=$(python3 "$fw/hot_loop.py" "$dis" | sed 's/^/  - /')
done
dsp_counts=$(awk '{ o = $2; sub(/\.w$/, "", o) }
    o ~ /^(smlad|smladx|smlabb|smlabt|smlatb|smlatt|smulbb|smuad|sxtb16|sxtab16)$/ { n[o]++ }
    END { s = ""; for (k in n) s = s sprintf("%s%s ×%d", (s == "" ? "" : ", "), k, n[k]); print (s == "" ? "none" : s) }' \
    "$fw/target/$cross_path-m7/disassembly.txt")

tmp=$(mktemp "$results.XXXXXX")
trap 'rm -f "$tmp"' EXIT
{
    echo "# Firmware results (generated by tests/firmware/run.sh --update-docs — do not edit)"
    echo
    echo "Model \`$AUTOSCALER_FW_MODEL\` ($(field m7 model_desc)), image \`$AUTOSCALER_FW_IMAGE\` ($(field m7 image)), $schedule, $(field m7 tiles) tiles."
    if [ "$AUTOSCALER_FW_MODEL" != "$shipped" ]; then
        echo
        echo "**Not the shipped model** (\`$shipped\`): the digest is this blob's. Sizes, scratch, stack and MACs depend only on the architecture and the image size, so they hold for any model of the same architecture."
        echo
    fi
    echo "qemu $(qemu-system-arm --version | head -1 | awk '{print $4}'), \`-icount shift=0\`; build: \`$target\` by $cross_desc, \`-C target-cpu=cortex-m7|cortex-m4\`, release, fat LTO."
    echo
    row "" "Cortex-M7 (mps2-an500)" "Cortex-M4 (mps2-an386)"
    row "---" "---:" "---:"
    row "flash: code (.vector_table + .text), bytes" "${code[m7]}" "${code[m4]}"
    row "flash: model blob (weights, tables), bytes" "${model_len[m7]}" "${model_len[m4]}"
    row "flash: test image, bytes" "${image_len[m7]}" "${image_len[m4]}"
    row "flash: other constants (.rodata rest), bytes" "$(other_const m7)" "$(other_const m4)"
    row "static RAM (.data + .bss), bytes" "${ram[m7]}" "${ram[m4]}"
    row "  of which scratch (\`scratch_len\`), bytes" "${scratch[m7]}" "${scratch[m4]}"
    row "  of which prepared conv layers (\`prepared_len\`, kernel \`$(field m7 kernel)\`), bytes" "${prepared[m7]}" "${prepared[m4]}"
    row "stack high-water mark (painted), bytes" "${stack[m7]}" "${stack[m4]}"
    row "instructions for the extraction, engine only (the call less its sink)" "${instr[m7]}" "${instr[m4]}"
    row "instructions in the sink (the test's descriptor digest; inside the call, not above)" "${sink[m7]}" "${sink[m4]}"
    row "MACs (\`Plan::macs\`, tiled)" "${macs[m7]}" "${macs[m4]}"
    row "MACs untiled (tiling's halo recomputation ×)" "$(field m7 macs_untiled) (×$(awk -v t="${macs[m7]}" -v u="$(field m7 macs_untiled)" 'BEGIN { printf "%.2f", t / u }'))" "$(field m4 macs_untiled)"
    row "instructions per MAC" "${ipm[m7]}" "${ipm[m4]}"
    row "instructions for \`Model::parse\` (validation + CRC-32)" "$(field m7 parse_instructions)" "$(field m4 parse_instructions)"
    row "instructions for \`Prepared::new\` (once per model)" "$(field m7 prepare_instructions)" "$(field m4 prepare_instructions)"
    row "instructions for \`Plan::new\` (once per image size; \`extract_planned\` runs the plan)" "$(field m7 plan_instructions)" "$(field m4 plan_instructions)"
    row "descriptor digest" "\`$(field m7 digest)\`" "\`$(field m4 digest)\`"
    echo
    echo "Host digest (examples/digest.rs, untiled): \`$host_digest\` — $([ "$status" -eq 0 ] && echo "both cores match bit for bit" || echo "MISMATCH")."
    echo
    echo "Instructions are counted by qemu, not cycles: \`-icount shift=0\` makes each instruction 1 ns of virtual time and the CMSDK timer ticks every 40 ns, so instructions = ticks × 40 (resolution 40; a 2,000,000-instruction calibration loop reads exactly 2,000,000). The sink, the test's digest of the descriptors, is timed around each tile it takes (to ±40 a tile) and left out of the engine's figure and its instructions per MAC. Real M7/M4 cycle counts differ (dual issue on M7, wait states, memory)."
    echo "The stack is painted from the end of .bss to the stack pointer before the run and scanned after it; the figure is the deepest use from the top of RAM, including the start-up code and \`main\`."
    echo
    echo "Inner loops of the conv kernels, \`autoscaler::conv\` (innermost loops with multiply-accumulates; \`tests/firmware/hot_loop.py\`):"
    echo "- Cortex-M7:"
    echo "${loops[m7]}"
    echo "- Cortex-M4:"
    echo "${loops[m4]}"
    echo
    echo "16-bit DSP multiply-accumulates anywhere in the M7 binary: $dsp_counts."
} >"$tmp"
mv "$tmp" "$results"
trap - EXIT
say "wrote ${results#"$root"/}"

# The rows that no toolchain changes, as "label|M7|M4" lines of a results table.
fixed_rows() {
    grep -E '^\| (flash: model blob|flash: test image|  of which scratch|MACs|descriptor digest)' "$1" |
        awk -F'|' '{ for (i = 2; i <= 4; i++) gsub(/^ +| +$/, "", $i); print $2 "|" $3 "|" $4 }'
}

if [ "$update_docs" = 1 ]; then
    [ "$status" -eq 0 ] || die "firmware results differ from the host: the committed table is left as it was"
    cp "$results" "$committed.tmp" && mv "$committed.tmp" "$committed"
    say "wrote ${committed#"$root"/}"
    # README's firmware section is the head of the committed table (model line, the table
    # itself), between its marker comments.
    python3 - "$committed" README.md <<'PY' || die "cannot update README.md"
import os
import sys
results, readme = sys.argv[1], sys.argv[2]
lines = open(results, encoding="utf-8").read().splitlines()
start = next(i for i, l in enumerate(lines) if l.startswith("Model `"))
end = next(i for i in range(start, len(lines)) if lines[i].startswith("Host digest"))
block = "\n".join(lines[start:end + 1])
text = open(readme, encoding="utf-8").read()
a = text.index("<!-- firmware-table:begin -->") + len("<!-- firmware-table:begin -->")
b = text.index("<!-- firmware-table:end -->")
new = text[:a] + "\n" + block + "\n" + text[b:]
if new != text:
    open(readme + ".tmp", "w", encoding="utf-8").write(new)
    os.replace(readme + ".tmp", readme)
PY
    say "updated README.md's firmware table"
elif [ "$AUTOSCALER_FW_MODEL" = "$shipped" ] && [ "$AUTOSCALER_FW_IMAGE" = tests/data/images/astronaut.png ] &&
    [ "$AUTOSCALER_FW_TILE" = 16 ] && [ -z "$AUTOSCALER_FW_STREAM" ]; then
    if stale=$(diff <(fixed_rows "$committed") <(fixed_rows "$results")); then
        say "committed table agrees on model and image bytes, scratch, MACs and digest"
    else
        printf '%s\n' "$stale" | sed 's/^/  /'
        say "the committed ${committed#"$root"/} is stale in the rows above (< committed, > this run):"
        say "regenerate it with tests/firmware/run.sh --update-docs"
        status=1
    fi
fi

[ "$status" -eq 0 ] || die "firmware results differ from the host or from the committed table"
say "ok: M7 and M4 match the host digest $host_digest"
