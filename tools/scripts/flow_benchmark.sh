#!/usr/bin/env bash
# Dense-flow benchmark of `autoscaler flow` (issue 19): EPE and Fl of the EpicFlow-style
# interpolation (LA: locally weighted affine, NW: weighted mean) against nearest-neighbour fill
# from the same matches, on synthetic pairs with exact flow (tools/examples/flow_pair.rs) made
# from the corpus photos of one split of tools/train/corpus/manifest.tsv (default: the 43
# held-out `val` photos; tune on `train`, report on `val`).
#
#   tools/scripts/flow_benchmark.sh [SPLIT] [MAX_PHOTOS]
#
# Env: PHOTOS (default ~/.cache/autoscaler-corpus/photos-1600, files named by the first 20 hex
# digits of the photo's sha256), MATCH_ARGS (default "--step 4"), FLOW_ARGS (extra flags for
# the LA and NW runs), WORK (default: a temp dir, removed), MOTIONS (default "translation
# homography piecewise"). Needs jq. Writes nothing in the repository; prints a Markdown table:
# means over pairs of each pair's EPE and Fl over all valid-GT pixels.
set -euo pipefail
cd "$(dirname "$0")/../.."
split=${1:-val}
max=${2:-1000}
photos=${PHOTOS:-$HOME/.cache/autoscaler-corpus/photos-1600}
match_args=${MATCH_ARGS:---step 4}
flow_args=${FLOW_ARGS:-}
motions=${MOTIONS:-translation homography piecewise}
command -v jq >/dev/null || { echo "flow_benchmark: needs jq" >&2; exit 1; }
[ -d "$photos" ] || { echo "flow_benchmark: no photo directory $photos" >&2; exit 1; }
cargo build --release -q -p autoscaler-tools --bin autoscaler --example flow_pair
bin=target/release/autoscaler
pair=target/release/examples/flow_pair
if [ -n "${WORK:-}" ]; then work=$WORK; mkdir -p "$work"; else
    work=$(mktemp -d); trap 'rm -rf "$work"' EXIT; fi

list=()
while IFS=$'\t' read -r name _ _ _ sha _ _ _ s; do
    [ "$s" = "$split" ] || continue
    f="$photos/${sha:0:20}.png"
    [ -f "$f" ] && list+=("$f")
done < <(grep -v '^#' tools/train/corpus/manifest.tsv | tail -n +2)
list=("${list[@]:0:$max}")
[ ${#list[@]} -gt 0 ] || { echo "flow_benchmark: no $split photo found in $photos" >&2; exit 1; }

rows=$work/rows.tsv
: > "$rows"
for photo in "${list[@]}"; do
    id=$(basename "$photo" .png)
    for motion in $motions; do
        d=$work/$id-$motion
        "$pair" "$photo" "$d" "$motion" >/dev/null
        # shellcheck disable=SC2086
        if ! "$bin" -q match "$d/a.png" "$d/b.png" -o "$d/m.json" $match_args 2>/dev/null; then
            echo "$motion	$id	0	nan	nan	nan	nan	nan	nan	nan" >> "$rows"; continue
        fi
        n=$(jq '.matches | length' "$d/m.json")
        sparse=$("$bin" eval --matches "$d/m.json" --gt "$d/gt.flo" --json | jq -r '.matched.epe')
        line="$motion	$id	$n	$sparse"
        for method in nearest nw affine; do
            extra=$flow_args; [ "$method" = nearest ] && extra=
            # shellcheck disable=SC2086
            "$bin" -q flow "$d/a.png" --matches "$d/m.json" -o "$d/$method.flo" \
                --interpolation "$method" $extra
            line="$line	$("$bin" eval --flo "$d/$method.flo" --gt "$d/gt.flo" --json \
                | jq -r '"\(.all.epe)\t\(.all.fl)"')"
        done
        echo "$line" >> "$rows"
    done
done

echo "split $split, ${#list[@]} photos, 320×240 pairs, match $match_args${flow_args:+, flow $flow_args}"
echo
echo "| motion | pairs | matches | sparse EPE | NN fill EPE | NN Fl % | NW EPE | NW Fl % | LA EPE | LA Fl % |"
echo "|---|---|---|---|---|---|---|---|---|---|"
awk -F'\t' '
function row(k, label) {
    printf "| %s | %d | %.0f | %.2f | %.2f | %.1f | %.2f | %.1f | %.2f | %.1f |\n", label, c[k],
        s[k,3]/c[k], s[k,4]/c[k], s[k,5]/c[k], 100*s[k,6]/c[k], s[k,7]/c[k], 100*s[k,8]/c[k],
        s[k,9]/c[k], 100*s[k,10]/c[k]
}
$3 > 0 { order[$1] = order[$1] ? order[$1] : ++n; name[order[$1]] = $1
         c[$1]++; c["all"]++; for (i = 3; i <= 10; i++) { s[$1,i] += $i; s["all",i] += $i } }
$3 == 0 { failed++ }
END { for (i = 1; i <= n; i++) row(name[i], name[i]); row("all", "**all**")
      if (failed) printf "\n%d pairs gave no match and are left out\n", failed }
' "$rows"
