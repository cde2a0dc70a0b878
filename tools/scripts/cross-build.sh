#!/usr/bin/env bash
# Cross-builds the no_std library for a Cortex-M target, to check that it really is core-only.
#
#   tools/scripts/cross-build.sh [TARGET]      (default thumbv7em-none-eabihf)
#
# The toolchain (rustup target, else Debian's rustc-web with -Zbuild-std=core; AUTOSCALER_CROSS=
# rustup|debian forces one) is chosen by tools/scripts/cross-toolchain.sh, as for the firmware.
# Each path builds into its own target directory, so switching paths never reuses the other's
# artifacts.
set -euo pipefail
target="${1:-thumbv7em-none-eabihf}"
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
. tools/scripts/cross-toolchain.sh

cross_toolchain "$target" || exit 1
echo "cross-build: $cross_desc"
out="target/cross-$cross_path"
env "${cross_env[@]}" cargo build --release -p autoscaler --target "$target" --target-dir "$out" "${cross_flags[@]}"
rlib="$out/$target/release/libautoscaler.rlib"
[ -f "$rlib" ] || { echo "cross-build: no rlib produced" >&2; exit 1; }
echo "cross-build: $rlib ($(stat -c %s "$rlib") bytes)"
