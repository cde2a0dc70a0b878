#!/usr/bin/env bash
# The C firmware (tests/firmware-c/main.c) on qemu's Cortex-M7 (mps2-an500) and Cortex-M4
# (mps2-an386): the engine's C API linked into a C program by Debian's gcc-arm-none-eabi.
# Builds the static library for the host (to size the firmware's buffers, gen_config.c) and
# for each core (tools/scripts/capi-build.sh), runs both, and checks the descriptor digest
# against the host's Rust API (examples/digest.rs) and, for the shipped model, against the
# Rust firmware's (tests/firmware/RESULTS.md). Exits non-zero on any mismatch or failure.
#
#   tests/firmware-c/run.sh                 the test; its table goes to tests/firmware-c/target/
#   tests/firmware-c/run.sh --update-docs   also rewrites the committed tests/firmware-c/RESULTS.md
#                                           and README's sentence on it (AUTOSCALER_CROSS=debian,
#                                           shipped model); without it, a default run checks the
#                                           committed table's compiler-independent rows
#
# Instructions per frame: counted as the Rust firmware counts them (qemu -icount shift=0, the
# CMSDK timer, the sink timed apart), and compared with the Rust firmware's committed row when
# both were built by the same rustc (the committed table names its compiler): the C build must
# be within 2 % of it.
#
# Environment (all optional): AUTOSCALER_FW_MODEL (default the shipped
# model-weights/autoscaler-mcu-c32.asq), AUTOSCALER_FW_IMAGE (8-bit RGB PNG, default
# tests/data/images/astronaut.png), AUTOSCALER_FW_TILE (default 16), AUTOSCALER_CROSS
# (auto, rustup or debian: tools/scripts/cross-toolchain.sh), FW_QEMU_TIMEOUT (default 300 s).
# Installs gcc-arm-none-eabi and qemu-system-arm when missing and run as root.
set -euo pipefail
name=firmware-c
# shellcheck source=../firmware/prologue.sh
source "$(dirname "$0")/../firmware/prologue.sh" "$@"

need=()
command -v arm-none-eabi-gcc >/dev/null || need+=(gcc-arm-none-eabi)
command -v qemu-system-arm >/dev/null || need+=(qemu-system-arm)
if [ "${#need[@]}" -gt 0 ]; then
    [ "$(id -u)" = 0 ] || die "missing ${need[*]} (sudo apt-get install ${need[*]})"
    say "apt-get install ${need[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get -o DPkg::Lock::Timeout=600 update -qq
    apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

shipped=model-weights/autoscaler-mcu-c32.asq
model="${AUTOSCALER_FW_MODEL:-$shipped}"
image="${AUTOSCALER_FW_IMAGE:-tests/data/images/astronaut.png}"
tile="${AUTOSCALER_FW_TILE:-16}"
timeout_s="${FW_QEMU_TIMEOUT:-300}"
[ -f "$model" ] || die "model $model not found"
[ -f "$image" ] || die "image $image not found"
default_run=0
if [ "$model" = "$shipped" ] && [ "$image" = tests/data/images/astronaut.png ] && [ "$tile" = 16 ]; then
    default_run=1
fi
[ "$update_docs" = 0 ] || [ "$default_run" = 1 ] || die "--update-docs documents the shipped model on the default image and tile only"
out="$fw/target"
mkdir -p "$out"
say "model $model, image $image, output tile ${tile}×$tile"

# --- host: the Rust API's digest, the pixels, the buffer sizes ---------------------------
host_lib=$(tools/scripts/capi-build.sh | tail -1)
rust_out=$(nice -n 5 cargo run -q --release --example digest -- "$model" "$image" --pixels "$out/pixels.raw") ||
    die "examples/digest.rs failed"
hfield() { printf '%s\n' "$rust_out" | sed -n "s/^$1: //p"; }
host_digest=$(hfield digest)
size=$(hfield image)
width=${size%x*}
height=${size#*x}
say "host digest (Rust API, untiled) $host_digest"
cc -std=c99 -Wall -Wextra -Werror -Icapi/include "$fw/gen_config.c" "$host_lib" -o "$out/gen_config"
"$out/gen_config" "$model" "$width" "$height" "$tile" >"$out/config.h"
sed -n 's/^#define \(FW_SCRATCH_LEN\|FW_PREPARED_LEN\) /  \1 /p' "$out/config.h"

# --- per core: the static library, the C program, qemu ----------------------------------
. tools/scripts/cross-toolchain.sh
cross_toolchain thumbv7em-none-eabihf || die "no cross toolchain"
declare -A run elf
for core in m7 m4; do
    case $core in
        m7) cpu=cortex-m7 machine=mps2-an500 fpu=fpv5-sp-d16 ;;
        m4) cpu=cortex-m4 machine=mps2-an386 fpu=fpv4-sp-d16 ;;
    esac
    lib=$(AUTOSCALER_CROSS=$cross_path tools/scripts/capi-build.sh thumbv7em-none-eabihf "$cpu" | tail -1)
    elf[$core]="$out/firmware-c-$cross_path-$core.elf"
    say "build $core: arm-none-eabi-gcc $(arm-none-eabi-gcc -dumpversion), $lib"
    arm-none-eabi-gcc -std=c99 -Wall -Wextra -Werror -O2 -g \
        -mcpu="$cpu" -mthumb -mfloat-abi=hard -mfpu="$fpu" \
        -ffreestanding -ffunction-sections -fdata-sections -nostdlib -nostartfiles \
        -Icapi/include -I"$out" \
        -DFW_MODEL_PATH="\"$root/$model\"" -DFW_IMAGE_PATH="\"$out/pixels.raw\"" \
        -T "$fw/link.ld" -Wl,--gc-sections -Wl,-z,noexecstack \
        "$fw/main.c" "$lib" -lgcc -o "${elf[$core]}" || die "build for $core failed"
    say "run $machine ($cpu), timeout ${timeout_s}s"
    rc=0
    run[$core]=$(timeout "$timeout_s" qemu-system-arm -machine "$machine" -cpu "$cpu" -nographic \
        -monitor none -serial none -semihosting-config enable=on,target=native \
        -icount shift=0 -kernel "${elf[$core]}" 2>&1) || rc=$?
    printf '%s\n' "${run[$core]}" | sed "s/^/  [$core] /"
    [ "$rc" -ne 124 ] || die "$machine run timed out after ${timeout_s}s"
    [ "$rc" -eq 0 ] || die "$machine run failed with exit code $rc"
done

field() { printf '%s\n' "${run[$1]}" | sed -n "s/^$2: //p" | head -1; }
engine() { echo $(($(field "$1" instructions) - $(field "$1" sink_instructions))); }

# The Rust firmware's committed table: its digest and, where the same rustc built both, its
# engine instructions per frame.
committed=tests/firmware/RESULTS.md
rust_row() { grep -F "| $1 |" "$committed" | head -1 | awk -F'|' -v c="$2" '{ gsub(/[ `]/, "", $(c + 2)); print $(c + 2) }'; }
rust_compiler=$(sed -n 's/.*build: `thumbv7em-none-eabihf` by \([A-Za-z]* rustc [0-9.]*\).*/\1/p' "$committed" | head -1)
c_compiler=$(printf '%s' "$cross_desc" | sed -n 's/^\([A-Za-z]* rustc [0-9.]*\).*/\1/p')
# The library is an archive: gcc's ld links the program, whatever links a Rust binary.
lib_desc=${cross_desc%%, linked by*}

status=0
declare -A rust_instr ratio
for core in m7 m4; do
    col=$([ "$core" = m7 ] && echo 1 || echo 2)
    d=$(field "$core" digest)
    if [ "$d" = "$host_digest" ]; then
        say "$core digest $d matches the host's Rust API"
    else
        say "$core digest '$d' DIFFERS from the host's $host_digest"
        status=1
    fi
    rust_instr[$core]=-
    ratio[$core]=-
    if [ "$default_run" = 1 ]; then
        rd=$(rust_row "descriptor digest" "$col")
        if [ "$d" = "$rd" ]; then
            say "$core digest matches the Rust firmware's ($committed)"
        else
            say "$core digest '$d' DIFFERS from the Rust firmware's $rd ($committed)"
            status=1
        fi
        ri=$(rust_row "instructions for the extraction, engine only (the call less its sink)" "$col")
        if [ "$c_compiler" = "$rust_compiler" ]; then
            rust_instr[$core]=$ri
            ratio[$core]=$(awk -v c="$(engine "$core")" -v r="$ri" 'BEGIN { printf "%+.2f %%", 100 * (c - r) / r }')
            if awk -v c="$(engine "$core")" -v r="$ri" 'BEGIN { d = (c - r) / r; exit !(d <= 0.02 && d >= -0.02) }'; then
                say "$core engine instructions $(engine "$core"), Rust firmware $ri: ${ratio[$core]} (within 2 %)"
            else
                say "$core engine instructions $(engine "$core"), Rust firmware $ri: ${ratio[$core]}, NOT within 2 %"
                status=1
            fi
        else
            say "$core engine instructions $(engine "$core"); the committed Rust row is $rust_compiler's, this build $c_compiler's: not compared"
        fi
    fi
done

# --- results table -----------------------------------------------------------------------
section() { arm-none-eabi-size -A "$1" | awk -v s="$2" '$1 == s { print $2; f = 1 } END { if (!f) print 0 }'; }
row() { printf '| %s | %s | %s |\n' "$1" "$2" "$3"; }
declare -A code other ram
for core in m7 m4; do
    e=${elf[$core]}
    code[$core]=$(($(section "$e" .isr_vector) + $(section "$e" .text)))
    other[$core]=$(section "$e" .rodata)
    ram[$core]=$(($(section "$e" .data) + $(section "$e" .bss)))
done
results="$out/RESULTS.md"
{
    echo "# C firmware results (generated by tests/firmware-c/run.sh --update-docs — do not edit)"
    echo
    echo "The engine through its C API (\`capi/include/autoscaler.h\`), linked into \`tests/firmware-c/main.c\`."
    echo "Model \`$model\` (\`$(field m7 model)\`), image \`$image\` (${width}x$height), output tile ${tile}×$tile, $(field m7 tiles) tiles, \`autoscaler_extract_planned\` on a prepared model."
    echo "qemu $(qemu-system-arm --version | head -1 | awk '{print $4}'), \`-icount shift=0\`; library: \`libautoscaler_c.a\` for \`thumbv7em-none-eabihf\` by $lib_desc, \`-C target-cpu=cortex-m7|cortex-m4\`, profile \`capi\` (fat LTO); program: arm-none-eabi-gcc $(arm-none-eabi-gcc -dumpversion) \`-O2\`, no C library."
    echo
    row "" "Cortex-M7 (mps2-an500)" "Cortex-M4 (mps2-an386)"
    row "---" "---:" "---:"
    row "flash: code (.isr_vector + .text, the library's included), bytes" "${code[m7]}" "${code[m4]}"
    row "flash: model blob, bytes" "$(field m7 model_bytes)" "$(field m4 model_bytes)"
    row "flash: test image, bytes" "$(field m7 image_bytes)" "$(field m4 image_bytes)"
    row "flash: other constants (.rodata), bytes" "${other[m7]}" "${other[m4]}"
    row "static RAM (.data + .bss), bytes" "${ram[m7]}" "${ram[m4]}"
    row "  of which scratch (\`autoscaler_scratch_len\`), bytes" "$(field m7 scratch_bytes)" "$(field m4 scratch_bytes)"
    row "  of which prepared conv layers (\`autoscaler_prepared_len\`), bytes" "$(field m7 prepared_bytes)" "$(field m4 prepared_bytes)"
    row "stack high-water mark (painted from \`main\`), bytes" "$(field m7 stack_high_water)" "$(field m4 stack_high_water)"
    row "instructions for the extraction, engine only (the call less its sink)" "$(engine m7)" "$(engine m4)"
    row "  the Rust firmware's, same rustc ($committed)" "${rust_instr[m7]}" "${rust_instr[m4]}"
    row "  C against Rust" "${ratio[m7]}" "${ratio[m4]}"
    row "instructions in the sink (\`autoscaler_digest_sink\`, timed apart)" "$(field m7 sink_instructions)" "$(field m4 sink_instructions)"
    row "instructions for \`autoscaler_model_parse\`" "$(field m7 parse_instructions)" "$(field m4 parse_instructions)"
    row "instructions for \`autoscaler_prepare\`" "$(field m7 prepare_instructions)" "$(field m4 prepare_instructions)"
    row "instructions for \`autoscaler_plan_new\`" "$(field m7 plan_instructions)" "$(field m4 plan_instructions)"
    row "MACs (\`autoscaler_plan_info.macs\`)" "$(field m7 macs)" "$(field m4 macs)"
    row "descriptor digest" "\`$(field m7 digest)\`" "\`$(field m4 digest)\`"
    echo
    echo "Host digest (examples/digest.rs, the Rust API, untiled): \`$host_digest\` — $([ "$status" -eq 0 ] && echo "both cores match it, and the Rust firmware's" || echo "MISMATCH")."
} >"$results"
say "wrote ${results#"$root"/}"
# The rows that no compiler changes (model and image bytes, scratch, prepared memory, MACs,
# digest), as "label|M7|M4" lines of a results table.
fixed_rows() {
    grep -E '^\| (flash: model blob|flash: test image|  of which|MACs|descriptor digest)' "$1" |
        awk -F'|' '{ for (i = 2; i <= 4; i++) gsub(/^ +| +$/, "", $i); print $2 "|" $3 "|" $4 }'
}
if [ "$update_docs" = 1 ]; then
    [ "$status" -eq 0 ] || die "results differ: the committed table is left as it was"
    [ "$cross_path" = debian ] || die "--update-docs documents Debian's rustc (AUTOSCALER_CROSS=debian), the compiler of the Rust table"
    cp "$results" "$fw/RESULTS.md.tmp" && mv "$fw/RESULTS.md.tmp" "$fw/RESULTS.md"
    say "wrote tests/firmware-c/RESULTS.md"
    # README's sentence under the Rust firmware table, between its marker comments.
    sentence="The same run from C, through the C interface (\`tests/firmware-c/run.sh\`; \"Using the engine
from C\"): the same digest on both cores, and $(engine m7) instructions on the M7 and $(engine m4) on
the M4 for the extraction (${ratio[m7]} and ${ratio[m4]} against the rows above, the same rustc); its
table, flash and RAM included, is \`tests/firmware-c/RESULTS.md\`."
    python3 - README.md "$sentence" <<'PY' || die "cannot update README.md"
import os
import sys
readme, block = sys.argv[1], sys.argv[2]
text = open(readme, encoding="utf-8").read()
begin, end = "<!-- firmware-c:begin -->", "<!-- firmware-c:end -->"
a = text.index(begin) + len(begin)
b = text.index(end)
new = text[:a] + "\n" + block + "\n" + text[b:]
if new != text:
    open(readme + ".tmp", "w", encoding="utf-8").write(new)
    os.replace(readme + ".tmp", readme)
PY
    say "updated README.md's C firmware sentence"
elif [ "$default_run" = 1 ]; then
    if stale=$(diff <(fixed_rows "$fw/RESULTS.md") <(fixed_rows "$results")); then
        say "committed tests/firmware-c/RESULTS.md agrees on model and image bytes, scratch, prepared memory, MACs and digest"
    else
        printf '%s\n' "$stale" | sed 's/^/  /'
        say "the committed tests/firmware-c/RESULTS.md is stale in the rows above (< committed, > this run):"
        say "regenerate it with AUTOSCALER_CROSS=debian tests/firmware-c/run.sh --update-docs"
        status=1
    fi
fi
[ "$status" -eq 0 ] || die "the C firmware differs from the host or the Rust firmware"
say "ok: M7 and M4 from C match the host digest $host_digest"
