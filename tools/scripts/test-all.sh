#!/usr/bin/env bash
# Runs every test of the project: the Rust workspace, the C API on the host, the training data
# code (numpy only, no torch), the no_std cross-build, the emulated firmware runs (Rust and C),
# the STM32H743 example's build and size check and the AArch64 kernel tests under qemu user
# mode. It modifies no tracked file.
#
#   tools/scripts/test-all.sh
#
# Cross toolchains: Debian's path (rustc-web + rust-web-src + lld-22, -Zbuild-std=core) is always
# tested, so a machine without the rustup thumbv7em target cannot hide a broken fallback; the
# rustup target is tested too when it is installed or `rustup target add` can install it
# (tools/scripts/cross-toolchain.sh). AUTOSCALER_CROSS=debian skips the rustup path.
#
# Python: uses $AUTOSCALER_PYTHON if set, else a venv at target/test-venv made from
# tools/train/requirements-test.txt (numpy, scipy, scikit-image, pytest; no torch).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"

step() { printf '\n==> %s\n' "$*"; }

# Debian packages the tests need: the offline Cortex-M toolchain (rustc-web, its core sources,
# lld-22 to link), qemu for the emulated firmware and llvm-22 (llvm-size, llvm-objdump for its
# table); for the C API, cbindgen (the pinned header generator) and gcc-arm-none-eabi (the C
# firmware's compiler; no C library needed). Installed when missing and we are root; otherwise
# the missing ones are named and the script stops.
# Waits for the dpkg lock (up to 10 min): a fresh machine may be running unattended upgrades.
need=(llvm-22 qemu-system-arm rustc-web rust-web-src lld-22 cbindgen gcc-arm-none-eabi)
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
        echo "test-all: missing Debian packages: ${missing[*]} (sudo apt-get install ${missing[*]})" >&2
        exit 1
    fi
fi

step "cargo test --workspace"
cargo test --workspace --release

# The C API: its generated header is current, and the host C test (every function and its
# error paths, digests against the Rust API's) passes under ASan and UBSan.
step "C API on the host (header check, capi/tests/capi_test.c under ASan + UBSan)"
tools/scripts/capi-test.sh

# The vector kernels are chosen at run time in every build (the workspace tests above already
# compare each one this CPU runs with the portable kernels); this also tests them compiled with
# this machine's features, as the benchmark's native build runs them.
step "engine kernel tests, -C target-cpu=native"
RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR=target/native \
    cargo test --release -p autoscaler --lib --test engine_kernels --test engine_tiling

if [ -d tools/train/tests ]; then
    step "pytest tools/train/tests"
    py="${AUTOSCALER_PYTHON:-}"
    if [ -z "$py" ]; then
        venv=target/test-venv
        if [ ! -x "$venv/bin/python" ] || ! cmp -s tools/train/requirements-test.txt "$venv/.requirements"; then
            python3 -m venv "$venv"
            "$venv/bin/pip" install -q -r tools/train/requirements-test.txt
            cp tools/train/requirements-test.txt "$venv/.requirements"
        fi
        py="$venv/bin/python"
    fi
    "$py" -m pytest tools/train/tests -q
fi

. tools/scripts/cross-toolchain.sh
paths=(debian)
if [ "${AUTOSCALER_CROSS:-auto}" != debian ] && cross_rustup_ready thumbv7em-none-eabihf; then
    paths+=(rustup)
else
    echo "test-all: no rustup thumbv7em-none-eabihf target: testing Debian's cross toolchain only"
fi
for path in "${paths[@]}"; do
    step "no_std cross-build (thumbv7em-none-eabihf, $path toolchain)"
    AUTOSCALER_CROSS=$path tools/scripts/cross-build.sh thumbv7em-none-eabihf
done
if [ "${paths[*]}" != debian ]; then
    # Links to the Armv7E-M-only kernel items (SMLAD asm) resolve only in a document-private-items
    # run for this target; rustdoc needs the rustup target's core.
    step "rustdoc of the engine's private items for thumbv7em-none-eabihf (warnings are errors)"
    RUSTDOCFLAGS="-D warnings" cargo doc -q -p autoscaler --no-deps --document-private-items \
        --target thumbv7em-none-eabihf --target-dir target/doc-private
fi
for path in "${paths[@]}"; do
    step "firmware on emulated Cortex-M7 and Cortex-M4 ($path toolchain)"
    AUTOSCALER_CROSS=$path tests/firmware/run.sh
done

for path in "${paths[@]}"; do
    step "C firmware (tests/firmware-c) on emulated Cortex-M7 and Cortex-M4 ($path toolchain)"
    AUTOSCALER_CROSS=$path tests/firmware-c/run.sh
done

# A real part: the STM32H743 example (examples/stm32h743, embassy-stm32, DCMI camera), built,
# not run (qemu has no STM32H7), on the rustup target only, which the script adds; its size
# report is checked against the committed examples/stm32h743/SIZE.md.
if [ "${AUTOSCALER_CROSS:-auto}" != debian ]; then
    step "STM32H743 firmware example: build and size check (rustup toolchain)"
    tools/scripts/stm32h743-size.sh
else
    echo "test-all: AUTOSCALER_CROSS=debian: skipping the STM32H743 example (rustup target only)"
fi

# A format-2 model with every op kind of the graph (NUMERICS.md §11-§12), converted here by
# convert-weights from the committed random-init float model: as trained, which keeps its
# concat, and with the default decoder split (an upsample feeding a residual conv).
step "firmware: the format-2 graph test model (every op kind) on Cortex-M7 and Cortex-M4"
mkdir -p tests/firmware/target
cargo build -q --release -p autoscaler-tools --bin convert-weights
for graph in as-trained split; do
    graph_blob=tests/firmware/target/random-graph-c8-$graph.asq
    flags=()
    if [ "$graph" = as-trained ]; then flags=(--as-trained); fi
    target/release/convert-weights --weights tests/data/random/random-graph-c8.safetensors \
        --config tests/data/random/random-graph-c8.json --calibration tests/data/calibration \
        "${flags[@]}" --output "$graph_blob" >/dev/null
    AUTOSCALER_CROSS=debian AUTOSCALER_FW_MODEL=$graph_blob tests/firmware/run.sh
done

# The AArch64 kernels (NEON, sdot) against the portable ones, under qemu user mode; installs
# the rustup target, the cross linker and qemu-user when missing (tools/scripts/aarch64-test.sh).
step "aarch64 kernel tests under qemu-aarch64 (NEON + sdot, then NEON only)"
tools/scripts/aarch64-test.sh
