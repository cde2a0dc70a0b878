#!/usr/bin/env bash
# The C API on the host: the header is what the pinned cbindgen generates, it compiles as C99
# and as C++ (its extern "C" guard), and capi/tests/capi_test.c — every function, its error
# paths, and the descriptor digest of each extraction path against the Rust API's for the same
# model and image — passes under AddressSanitizer and UndefinedBehaviorSanitizer.
#
#   tools/scripts/capi-test.sh
#
# The Rust side is examples/digest.rs (the engine's extract_into, untiled, and digest_map),
# which also writes the pixels it read so that the C test runs the same image. Then the host
# example capi/examples/describe.c (no sanitizers), whose digest must be the same.
# Environment: AUTOSCALER_CAPI_MODEL (default model-weights/autoscaler-mcu-c32.asq),
# AUTOSCALER_CAPI_IMAGE (default tests/data/images/astronaut.png).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
say() { printf 'capi-test: %s\n' "$*"; }
die() { printf 'capi-test: error: %s\n' "$*" >&2; exit 1; }

model="${AUTOSCALER_CAPI_MODEL:-model-weights/autoscaler-mcu-c32.asq}"
image="${AUTOSCALER_CAPI_IMAGE:-tests/data/images/astronaut.png}"
[ -f "$model" ] || die "model $model not found"
[ -f "$image" ] || die "image $image not found"
out=target/capi-host
mkdir -p "$out"

tools/scripts/capi-header.sh --check

say "build the host static library"
lib=$(tools/scripts/capi-build.sh | tail -1)

say "header: C99 and C++ with warnings as errors"
printf '#include "autoscaler.h"\nint main(void) { return autoscaler_abi_version() == AUTOSCALER_ABI_VERSION ? 0 : 1; }\n' >"$out/header_c.c"
cc -std=c99 -pedantic -Wall -Wextra -Werror -Icapi/include "$out/header_c.c" "$lib" -o "$out/header_c"
"$out/header_c" || die "a C99 program sees another ABI version than the library's"
printf '#include "autoscaler.h"\nint main() { autoscaler_config c = autoscaler_config_tiles(16, 16); return c.tile_width == 16 ? 0 : 1; }\n' >"$out/header_cxx.cc"
c++ -std=c++11 -pedantic -Wall -Wextra -Werror -Icapi/include "$out/header_cxx.cc" "$lib" -o "$out/header_cxx"
"$out/header_cxx" || die "the C++ program failed"

say "Rust API digest: examples/digest.rs on $model, $image"
rust_out=$(nice -n 5 cargo run -q --release --example digest -- "$model" "$image" --pixels "$out/pixels.raw") ||
    die "examples/digest.rs failed"
field() { printf '%s\n' "$rust_out" | sed -n "s/^$1: //p"; }
rust_digest=$(field digest)
size=$(field image)
sha="sha256:$(sha256sum "$model" | awk '{print $1}')"

say "capi_test.c with -fsanitize=address,undefined"
cc -std=c99 -pedantic -Wall -Wextra -Werror -g -O1 -fno-omit-frame-pointer \
    -fsanitize=address,undefined -fno-sanitize-recover=all \
    -Icapi/include capi/tests/capi_test.c "$lib" -pthread -o "$out/capi_test"
ASAN_OPTIONS=detect_leaks=1:abort_on_error=0 UBSAN_OPTIONS=print_stacktrace=1 \
    "$out/capi_test" "$model" "$out/pixels.raw" "${size%x*}" "${size#*x}" "$rust_digest" "$sha"
say "capi/examples/describe.c (the README's host example)"
cc -std=c99 -pedantic -Wall -Wextra -Werror -Icapi/include capi/examples/describe.c "$lib" -o "$out/describe"
example=$("$out/describe" "$model" "$out/pixels.raw" "${size%x*}" "${size#*x}") || die "describe failed"
printf '%s\n' "$example" | sed 's/^/  /'
[ "$(printf '%s\n' "$example" | sed -n 's/^digest: //p')" = "$rust_digest" ] ||
    die "describe.c's digest differs from the Rust API's $rust_digest"
say "ok: the C API's digests equal the Rust API's ($rust_digest)"
