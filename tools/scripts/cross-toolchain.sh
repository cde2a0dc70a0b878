# Chooses the toolchain that cross-compiles for a bare-metal Cortex-M target. Sourced (not run)
# by tools/scripts/cross-build.sh and tests/firmware/run.sh, so both always agree:
#
#   . tools/scripts/cross-toolchain.sh
#   cross_toolchain thumbv7em-none-eabihf || exit 1
#   env "${cross_env[@]}" cargo build --target thumbv7em-none-eabihf "${cross_flags[@]}" ...
#
# Two paths:
# - rustup: the rustup toolchain of rust-toolchain.toml with its prebuilt `core` for the target
#   (`rustup target add`). Links with the toolchain's own rust-lld.
# - debian: Debian's rustc-web, building `core` from rust-web-src with -Zbuild-std=core.
#   RUSTC_BOOTSTRAP=1 is what lets that stable rustc accept -Z flags; it is confined to the
#   commands that get cross_env. This rustc has no rust-lld of its own (the target's default
#   linker), so the linker is lld-22's ld.lld, named explicitly.
#
# AUTOSCALER_CROSS selects: `rustup` or `debian` forces that path (an error if it is not
# available); unset or `auto` takes rustup when the target is installed or `rustup target add`
# installs it, and Debian's otherwise.
#
# Sets: cross_env (VAR=value words for `env`), cross_flags (extra cargo arguments), cross_path
# (rustup or debian) and cross_desc (one line naming the compiler, for logs and result tables).

cross_debian_rustc=/usr/bin/rustc
cross_debian_lld=/usr/lib/llvm-22/bin/ld.lld

cross_rustup_ready() {
    local target=$1
    command -v rustup >/dev/null 2>&1 || return 1
    rustup target list --installed 2>/dev/null | grep -qx "$target" && return 0
    # Without a route to rustup's distribution server this fails within seconds (or says the
    # component is unavailable for the pinned toolchain); the caller then takes Debian's path.
    echo "cross-toolchain: rustup target add $target" >&2
    rustup target add "$target" >&2 || return 1
    rustup target list --installed 2>/dev/null | grep -qx "$target"
}

cross_debian_ready() {
    [ -x "$cross_debian_rustc" ] &&
        [ -d "$("$cross_debian_rustc" --print sysroot)/lib/rustlib/src/rust/library/core" ] &&
        [ -x "$cross_debian_lld" ]
}

cross_toolchain() {
    local target=$1 want="${AUTOSCALER_CROSS:-auto}"
    cross_env=()
    cross_flags=()
    case $want in
        auto | rustup)
            if cross_rustup_ready "$target"; then
                cross_path=rustup
                cross_desc="rustup $(rustc --version | awk '{print $1, $2}') with the prebuilt $target core"
                return 0
            fi
            if [ "$want" = rustup ]; then
                echo "cross-toolchain: AUTOSCALER_CROSS=rustup, but the rustup target $target cannot be installed" >&2
                return 1
            fi
            ;;
        debian) ;;
        *)
            echo "cross-toolchain: AUTOSCALER_CROSS must be auto, rustup or debian, not '$want'" >&2
            return 1
            ;;
    esac
    if ! cross_debian_ready; then
        echo "cross-toolchain: no $target toolchain: install the rustup target, or" >&2
        echo "  apt-get install rustc-web rust-web-src lld-22" >&2
        return 1
    fi
    local var
    var="CARGO_TARGET_$(printf '%s' "$target" | tr 'a-z-' 'A-Z_')_LINKER"
    cross_path=debian
    cross_env=(RUSTC="$cross_debian_rustc" RUSTC_BOOTSTRAP=1 "$var=$cross_debian_lld")
    cross_flags=(-Zbuild-std=core)
    cross_desc="Debian $("$cross_debian_rustc" --version | awk '{print $1, $2}') with -Zbuild-std=core, linked by lld-22"
}
