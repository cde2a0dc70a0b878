#!/usr/bin/env bash
# The Python package (python/, issue 40) as a fresh machine gets it, then its tests:
#
#   tools/scripts/python-test.sh
#
# 1. Debian's python3-venv when `python3 -m venv` cannot make a venv (installed as root;
#    otherwise the script names it and stops);
# 2. a clean venv at target/python-ci-venv and `pip install ./python`, the one-command install
#    (pip fetches maturin from PyPI, maturin runs cargo);
# 3. `maturin build --release`: the abi3 manylinux wheel, checked by name;
# 4. `cargo fmt --check` and clippy on the python/ crate (it is outside the root workspace,
#    so .ci/run's workspace-wide steps do not see it), mypy on the package and its stubs;
# 5. pytest python/tests against the CLI of this checkout (target/release/autoscaler, built if
#    missing), with a local Dask cluster of two workers for autoscaler.batch.
#
# Cargo builds into the workspace's target/ (CARGO_TARGET_DIR), so after
# `cargo test --workspace --release` only pyo3, numpy and the extension are compiled; python/'s
# Cargo.lock is used as it is (--locked). Modifies no tracked file.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"

step() { printf '\n==> %s (at %d s)\n' "$*" "$SECONDS"; }
py="${AUTOSCALER_PYTHON3:-python3}"

if ! "$py" -c 'import ensurepip, venv' 2>/dev/null; then
    if [ "$(id -u)" = 0 ]; then
        step "apt-get install python3-venv"
        export DEBIAN_FRONTEND=noninteractive
        apt-get -o DPkg::Lock::Timeout=600 update -qq
        apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends python3-venv >/dev/null
    else
        echo "python-test: $py cannot make a venv: sudo apt-get install python3-venv" >&2
        exit 1
    fi
fi

export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$root/target}"
export MATURIN_PEP517_ARGS="--locked"
venv=target/python-ci-venv
step "clean venv, pip install ./python"
rm -rf "$venv"
"$py" -m venv "$venv"
"$venv/bin/pip" install -q ./python
"$venv/bin/pip" install -q -r python/requirements-test.txt

step "maturin build --release (the wheel)"
rm -rf target/python-wheels
"$venv/bin/maturin" build --release --locked -q -m python/Cargo.toml -o target/python-wheels
wheel=$(ls target/python-wheels/autoscaler-*-cp39-abi3-manylinux_*.whl)
echo "wheel: $wheel ($(du -h "$wheel" | cut -f1))"

step "python/: cargo fmt --check, clippy, mypy"
(cd python && cargo fmt -- --check && PYO3_PYTHON="$root/$venv/bin/python" \
    cargo clippy --locked --quiet -- -D warnings)
(cd python && "$root/$venv/bin/python" -m mypy --cache-dir "$root/target/mypy-cache" autoscaler)

step "pytest python/tests"
cli="$root/target/release/autoscaler"
[ -x "$cli" ] || cargo build --release --quiet -p autoscaler-tools --bin autoscaler
# From the repository root, so `import autoscaler` is the installed package, not python/'s
# sources (which have no extension module).
AUTOSCALER_CLI="$cli" "$venv/bin/python" -m pytest python/tests -q -p no:cacheprovider
echo "python-test: done in $SECONDS s"
