#!/usr/bin/env bash
# Worst-case stack of every public entry point (issue 41 item 4, docs/RELIABILITY.md "Bounded
# stack"): for each entry of `stack_probe list` and each model, bisects the smallest thread
# stack (1 KiB steps) on which `stack_probe` runs it; a stack overflow aborts the child
# process, which is the signal. Prints one row per entry: the KiB it needs on each model, the
# worst, and the worst less the `baseline` entry's (an empty closure: the thread's own guard
# page, TLS and start-up frames).
#
#   tools/scripts/stack.sh                 # release build, every shipped model
#   PROFILE=dev tools/scripts/stack.sh     # the debug build the tests run
#   tools/scripts/stack.sh 'extract/rows/*' model-weights/autoscaler-mid-c64.asq
set -euo pipefail
cd "$(dirname "$0")/../.."
profile=${PROFILE:-release}
pattern=${1:-*}
shift || true
models=("$@")
if [ ${#models[@]} -eq 0 ]; then
    models=(model-weights/autoscaler-{mcu,mid,single,x2,x4}-c*.asq)
fi
# PROBE=path: an already built probe (e.g. a copy, to measure one build while changing another).
if [ -z "${PROBE:-}" ]; then
    nice -n 10 cargo build -q --profile "$profile" -p autoscaler-tools --example stack_probe
    dir=$([ "$profile" = dev ] && echo debug || echo "$profile")
    PROBE=target/$dir/examples/stack_probe
fi
probe=$PROBE

# Smallest KiB (between 8 and 1024) on which ENTRY runs with MODEL; 0 if it fails everywhere.
needs() {
    local entry=$1 model=$2 lo=8 hi=1024
    if ! "$probe" "$entry" "$model" $((hi * 1024)) >/dev/null 2>&1; then
        echo 0
        return
    fi
    while [ $((hi - lo)) -gt 1 ]; do
        local mid=$(((lo + hi) / 2))
        if "$probe" "$entry" "$model" $((mid * 1024)) >/dev/null 2>&1; then
            hi=$mid
        else
            lo=$mid
        fi
    done
    echo "$hi"
}

base=$(needs baseline "${models[0]}")
printf '%-36s' "entry (KiB; baseline ${base})"
for m in "${models[@]}"; do
    n=$(basename "$m" .asq)
    printf ' %7s' "${n#autoscaler-}"
done
printf ' %7s %7s\n' worst '-base'
"$probe" list | while read -r entry; do
    # shellcheck disable=SC2053
    [[ $entry == $pattern ]] || continue
    printf '%-36s' "$entry"
    worst=0
    for m in "${models[@]}"; do
        k=$(needs "$entry" "$m")
        printf ' %7s' "$k"
        [ "$k" -gt "$worst" ] && worst=$k
    done
    printf ' %7s %7s\n' "$worst" $((worst - base))
done
