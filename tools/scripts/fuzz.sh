#!/usr/bin/env bash
# Coverage-guided fuzzing of the engine, the C API and the tools' readers (fuzz/; the targets
# and what each checks are listed in docs/RELIABILITY.md). libFuzzer through libfuzzer-sys,
# instrumented as cargo-fuzz does it (sancov 8-bit counters, comparison tracing,
# AddressSanitizer, debug assertions), built by the pinned stable rustc: the -Z flags need
# RUSTC_BOOTSTRAP=1, set for this build only, so no nightly toolchain is installed. Needs a
# C++ compiler for libFuzzer itself (g++).
#
#   tools/scripts/fuzz.sh [SECONDS] [TARGET…]
#     SECONDS  run time per target (default 20: CI's bounded smoke run)
#     TARGET   only these targets (default: all of fuzz/Cargo.toml's)
#   FUZZ_RUNS=N  also stop each target after N executions (a campaign: SECONDS is then its cap)
#
# Each target starts from its committed seeds (fuzz/corpus/TARGET, read only) and keeps what
# it finds in target/fuzz/corpus/TARGET (reused by the next run). A crash stops the script with
# the input's path (target/fuzz/artifacts/TARGET/); reproduce it with
#   target/fuzz/x86_64-unknown-linux-gnu/release/TARGET ARTIFACT
# Prints a table: executions, coverage (edges), corpus size and time per target.
set -euo pipefail
cd "$(dirname "$0")/../.."
seconds=${1:-20}
shift || true
[[ "$seconds" =~ ^[0-9]+$ ]] && [ "$seconds" -gt 0 ] ||
    { echo "fuzz.sh: SECONDS must be a positive integer, got '$seconds'" >&2; exit 2; }
runs=()
if [ -n "${FUZZ_RUNS:-}" ]; then
    [[ "$FUZZ_RUNS" =~ ^[0-9]+$ ]] && [ "$FUZZ_RUNS" -gt 0 ] ||
        { echo "fuzz.sh: FUZZ_RUNS must be a positive integer, got '$FUZZ_RUNS'" >&2; exit 2; }
    runs=(-runs="$FUZZ_RUNS")
fi
if ! command -v g++ >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "fuzz: apt-get install g++ (libFuzzer is C++)"
        apt-get -o DPkg::Lock::Timeout=600 update -qq
        apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends g++ >/dev/null
    else
        echo "fuzz.sh: libFuzzer needs a C++ compiler (sudo apt-get install g++)" >&2
        exit 2
    fi
fi

host=x86_64-unknown-linux-gnu
out=target/fuzz
flags=(
    -Cpasses=sancov-module
    -Cllvm-args=-sanitizer-coverage-level=4
    -Cllvm-args=-sanitizer-coverage-inline-8bit-counters
    -Cllvm-args=-sanitizer-coverage-pc-table
    -Cllvm-args=-sanitizer-coverage-trace-compares
    -Zsanitizer=address
    -Cdebug-assertions
    -Coverflow-checks
    --cfg fuzzing
)
echo "fuzz: building the targets (instrumented, release, $host)"
RUSTC_BOOTSTRAP=1 RUSTFLAGS="${flags[*]}" cargo build --quiet --release --locked \
    --manifest-path fuzz/Cargo.toml --target "$host" --target-dir "$out" --bins

mapfile -t all < <(sed -n 's/^name = "\([a-z_]*\)"$/\1/p' fuzz/Cargo.toml | grep -v '^autoscaler-fuzz$')
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=("${all[@]}")

printf '| target | executions | exec/s | coverage (edges) | features | corpus | seconds |\n|---|---:|---:|---:|---:|---:|---:|\n' >"$out/table.md"
total=0
for t in "${targets[@]}"; do
    bin="$out/$host/release/$t"
    [ -x "$bin" ] || { echo "fuzz.sh: no target '$t' (fuzz/Cargo.toml has: ${all[*]})" >&2; exit 2; }
    mkdir -p "$out/corpus/$t" "$out/artifacts/$t"
    log="$out/$t.log"
    echo "fuzz: $t for ${seconds}s"
    start=$(date +%s)
    if ! ASAN_OPTIONS=detect_leaks=0 "$bin" -max_total_time="$seconds" "${runs[@]}" -timeout=10 -rss_limit_mb=2048 \
        -max_len=400000 -print_final_stats=1 \
        -artifact_prefix="$out/artifacts/$t/" "$out/corpus/$t" "fuzz/corpus/$t" >"$log" 2>&1; then
        tail -n 40 "$log" >&2
        echo "fuzz.sh: $t FAILED; inputs in $out/artifacts/$t/ (log $log)" >&2
        exit 1
    fi
    secs=$(( $(date +%s) - start ))
    executed=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n1)
    rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n1)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -n1 | cut -d' ' -f2)
    ft=$(grep -o 'ft: [0-9]*' "$log" | tail -n1 | cut -d' ' -f2)
    corp=$(find "$out/corpus/$t" "fuzz/corpus/$t" -type f | wc -l)
    total=$((total + ${executed:-0}))
    printf '| %s | %s | %s | %s | %s | %s | %s |\n' "$t" "${executed:-?}" "${rate:-?}" "${cov:-?}" "${ft:-?}" "$corp" "$secs" >>"$out/table.md"
done
printf '| **all** | **%s** | | | | | |\n' "$total" >>"$out/table.md"
cat "$out/table.md"
echo "fuzz: ok, no crash in $total executions"
