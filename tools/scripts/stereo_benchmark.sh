#!/usr/bin/env bash
# Stereo measurement of issue 19 on synthetic rectified pairs with exact disparity (8–70 px;
# tools/examples/stereo_pair.rs, 741×500) made from the first N held-out `val` photos of
# tools/train/corpus/manifest.tsv: `match --radius 80 --radius-y 0 --step 2` plus each set of
# extra flags, scored by `eval --gt disp.pfm` (share of matches within 2 px of the truth, over
# matches on pixels with ground truth; the match count is all matches; "all pairs" pools them).
# A stand-in for the Middlebury pair the issue quotes: nothing is chosen on benchmark ground
# truth.
#
#   tools/scripts/stereo_benchmark.sh [N] ["FLAGS" ...]     (default: N = 10; "" and the
#                                                            filters of docs/CLI.md)
# Env: PHOTOS (default ~/.cache/autoscaler-corpus/photos-1600), BIN (default the release
# autoscaler, built here), MODEL (a .asq for `extract --model`; default the CLI's embedded
# model), WORK (default: a temp dir, removed; descriptors are cached there per model). Needs jq.
# Writes nothing in the repository.
set -euo pipefail
cd "$(dirname "$0")/../.."
n=${1:-10}
shift || true
if [ $# -eq 0 ]; then set -- "" "--fb-threshold 1" "--mutual" "--ratio 0.95" \
    "--ratio 0.95 --fb-threshold 1" "--fb-threshold 1 --support 40"; fi
photos=${PHOTOS:-$HOME/.cache/autoscaler-corpus/photos-1600}
command -v jq >/dev/null || { echo "stereo_benchmark: needs jq" >&2; exit 1; }
cargo build --release -q -p autoscaler-tools --bin autoscaler --example stereo_pair
bin=${BIN:-target/release/autoscaler}
if [ -n "${WORK:-}" ]; then work=$WORK; mkdir -p "$work"; else
    work=$(mktemp -d); trap 'rm -rf "$work"' EXIT; fi
ids=()
while IFS=$'\t' read -r name _ _ _ sha _ _ _ s; do
    [ "$s" = val ] && [ -f "$photos/${sha:0:20}.png" ] && ids+=("${sha:0:20}:${name#*:}")
done < <(grep -v '^#' tools/train/corpus/manifest.tsv | tail -n +2)
ids=("${ids[@]:0:$n}")
for entry in "${ids[@]}"; do
    id=${entry%%:*}
    d=$work/$id
    tag=$(basename "${MODEL:-embedded}" .asq)
    [ -f "$d/disp.pfm" ] || target/release/examples/stereo_pair "$photos/$id.png" "$d" >/dev/null
    if [ ! -f "$d/right-$tag.npy" ]; then
        for side in left right; do
            "$bin" -q extract "$d/$side.png" ${MODEL:+--model "$MODEL"} -o "$d/$side-$tag.npy"
        done
    fi
done
echo "| flags | $(for e in "${ids[@]}"; do printf '%s | ' "${e#*:}"; done)all pairs |"
echo "|---|$(for _ in "${ids[@]}"; do printf -- '---|'; done)---|"
for flags in "$@"; do
    line="| \`${flags:-(none)}\` |"
    pooled_within=0 pooled_scored=0 pooled_count=0
    for entry in "${ids[@]}"; do
        d=$work/${entry%%:*}
        # shellcheck disable=SC2086
        tag=$(basename "${MODEL:-embedded}" .asq)
        if "$bin" -q match "$d/left-$tag.npy" "$d/right-$tag.npy" --radius 80 --radius-y 0 --step 2 \
            -o "$d/m.json" $flags 2>/dev/null; then
            count=$(jq '.matches | length' "$d/m.json")
            read -r share scored < <("$bin" eval --matches "$d/m.json" --gt "$d/disp.pfm" \
                --json | jq -r '"\(.matched.within_2px * 100) \(.matched.pixels)"')
            line="$line $(printf '%.1f %% of %d' "$share" "$count") |"
            pooled_within=$(jq -n "$pooled_within + $share * $scored / 100")
            pooled_scored=$((pooled_scored + scored))
            pooled_count=$((pooled_count + count))
        else
            line="$line none |"
        fi
    done
    if [ "$pooled_scored" -gt 0 ]; then
        line="$line $(printf '%.2f %% of %d' "$(jq -n "100 * $pooled_within / $pooled_scored")" \
            "$pooled_count") |"
    else
        line="$line none |"
    fi
    echo "$line"
done
