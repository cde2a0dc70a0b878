# The shared start of tests/firmware/run.sh, models.sh and profile.sh, tests/firmware-c/run.sh
# and tools/scripts/stm32h743-size.sh, sourced with the script's arguments after it sets `name` (the prefix
# of its messages): `fw` (the script's folder), `root` (the working directory from here on),
# `say`, `die`, and `update_docs` from the one flag the scripts take.
fw="$(cd "$(dirname "${BASH_SOURCE[1]}")" && pwd)"
root="$(cd "$fw/../.." && pwd)"
cd "$root"
say() { printf '%s: %s\n' "$name" "$*"; }
die() { printf '%s: error: %s\n' "$name" "$*" >&2; exit 1; }

update_docs=0
for arg in "$@"; do
    case $arg in
        --update-docs) update_docs=1 ;;
        *) die "unknown argument '$arg' (usage: ${fw#"$root"/}/$(basename "${BASH_SOURCE[1]}") [--update-docs])" ;;
    esac
done
