#!/usr/bin/env bash
# Builds the C API's static library, libautoscaler_c.a (crate capi/, profile `capi`: fat LTO,
# panic = "abort", the halting panic handler), for the host or a bare-metal Cortex-M target,
# and prints its path on the last line.
#
#   tools/scripts/capi-build.sh                                  host
#   tools/scripts/capi-build.sh thumbv7em-none-eabihf cortex-m7  Cortex-M7 (or cortex-m4)
#
# The Cortex-M toolchain is chosen by tools/scripts/cross-toolchain.sh, as for the Rust
# firmware (rustup's target if installed or installable, else Debian's rustc-web with
# -Zbuild-std=core; AUTOSCALER_CROSS=rustup|debian forces one). Outputs: target/capi-host/
# or target/capi-<path>-<cpu>/.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
target="${1:-}"
cpu="${2:-}"
args=(rustc -q -p autoscaler-c --profile capi --features panic-handler --crate-type staticlib)
if [ -z "$target" ]; then
    out=target/capi-host
    nice -n 5 cargo "${args[@]}" --target-dir "$out" >&2
    lib="$out/capi/libautoscaler_c.a"
else
    [ -n "$cpu" ] || { echo "capi-build: a target needs a CPU (cortex-m7, cortex-m4)" >&2; exit 2; }
    . tools/scripts/cross-toolchain.sh
    cross_toolchain "$target" || exit 1
    echo "capi-build: $target ($cpu), $cross_desc" >&2
    out="target/capi-$cross_path-$cpu"
    env "${cross_env[@]}" RUSTFLAGS="-C target-cpu=$cpu --remap-path-prefix=$root=autoscaler" \
        nice -n 5 cargo "${args[@]}" --target "$target" --target-dir "$out" "${cross_flags[@]}" >&2
    lib="$out/$target/capi/libautoscaler_c.a"
fi
[ -f "$lib" ] || { echo "capi-build: no $lib produced" >&2; exit 1; }
echo "$lib"
