#!/usr/bin/env bash
# Before/after of the shipped MCU and mid models in one run (BENCHMARKS.md, "Per-op profile"):
# two op_profile builds interleaved, each with the default schedule, untiled and full-width
# streamed, one thread, CPU time; prints each run's headline line.
#
#   tools/bench/op_profile_ab.sh BEFORE_BINARY [ROUNDS]
#
# BEFORE_BINARY: `target/release/examples/op_profile` built at the commit to compare with,
# copied aside (e.g. `git stash; cargo build --release -p autoscaler-tools --example
# op_profile; cp target/release/examples/op_profile /tmp/op_profile_base; git stash pop`).
set -euo pipefail
cd "$(dirname "$0")/../.."
before="${1:?usage: op_profile_ab.sh BEFORE_BINARY [ROUNDS]}"
rounds="${2:-3}"
cargo build --release -q -p autoscaler-tools --example op_profile
after=target/release/examples/op_profile
img=examples/data/motorcycle-left-320.png
for r in $(seq "$rounds"); do
    for m in mcu-c32 mid-c64; do
        for b in "$before" "$after"; do
            tag=$([ "$b" = "$before" ] && echo before || echo after)
            "$b" --runs 9 --image "$img" --schedule default --schedule untiled \
                --schedule streamed:4096x1 "model-weights/autoscaler-$m.asq" 2>&1 |
                grep -E '^\*\*' | sed "s/^/$tag round $r: /"
        done
    done
done
