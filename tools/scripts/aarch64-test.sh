#!/usr/bin/env bash
# Builds the engine for aarch64-unknown-linux-gnu and runs its kernel tests (lib tests,
# tests/engine_kernels.rs, tests/engine_tiling.rs; release) under qemu user mode, twice:
#
#   tools/scripts/aarch64-test.sh
#
# - `qemu-aarch64` with its default CPU (`max`: NEON and the dotprod extension), so both
#   ConvKernel::Neon and ConvKernel::Sdot are compared bit for bit with the portable kernels;
# - `-cpu cortex-a53` (Armv8.0, no dotprod): the run-time detection must leave Sdot out, and
#   Neon is tested alone.
#
# Needs the rustup target (installed with `rustup target add` when missing), a linker and the
# AArch64 C library (Debian gcc-aarch64-linux-gnu, libc6-dev-arm64-cross) and qemu-user
# (qemu-aarch64). Missing Debian packages are installed when we are root; otherwise they are
# named and the script stops. Build output goes to target/aarch64 (CARGO_TARGET_DIR).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"

target=aarch64-unknown-linux-gnu
step() { printf '\n==> %s\n' "$*"; }

need=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user)
missing=()
for pkg in "${need[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ "${#missing[@]}" -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then
        step "apt-get install ${missing[*]}"
        export DEBIAN_FRONTEND=noninteractive
        apt-get -o DPkg::Lock::Timeout=600 update -qq
        apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "aarch64-test: missing Debian packages: ${missing[*]} (sudo apt-get install ${missing[*]})" >&2
        exit 1
    fi
fi

if ! rustup target list --installed 2>/dev/null | grep -qx "$target"; then
    step "rustup target add $target"
    if ! rustup target add "$target" >&2; then
        echo "aarch64-test: the rustup target $target cannot be installed (no route to rustup's server?)" >&2
        exit 1
    fi
fi

sysroot=/usr/aarch64-linux-gnu
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/aarch64}"
tests=(--release -p autoscaler --target "$target" --lib --test engine_kernels --test engine_tiling)

step "aarch64 kernel tests under qemu-aarch64 (cpu max: NEON + dotprod)"
CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L $sysroot" \
    cargo test "${tests[@]}"

step "aarch64 kernel tests under qemu-aarch64 -cpu cortex-a53 (NEON, no dotprod)"
CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -cpu cortex-a53 -L $sysroot" \
    cargo test "${tests[@]}"

# The NEON and sdot modules' docs link items that only AArch64 builds have, so only a
# document-private-items run for this target sees a broken one.
step "rustdoc of the engine's private items for $target (warnings are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc -q -p autoscaler --no-deps --document-private-items --target "$target"
