#!/usr/bin/env bash
# Geometric verification of issue 19 on real photos seen from another viewpoint: for the first N
# held-out `val` photos of tools/train/corpus/manifest.tsv, a planar pair at 400×320 whose camera
# orbits the plane by DEGREES (tools/examples/warp_pair.rs, exact homography), matched with
# `match --whole-image --geometry homography`, scored by `eval --homography` (MMA@3 of the
# matches and the fitted homography's mean corner error). Prints one table row per photo and the
# mean. Nothing is chosen on benchmark ground truth; writes nothing in the repository.
#
#   tools/scripts/viewpoint_benchmark.sh [N] [DEGREES]        (default: N = 10, DEGREES = 40)
# Env: PHOTOS (default ~/.cache/autoscaler-corpus/photos-1600), MODEL (a .asq for `--model`;
# default the CLI's embedded model), FLAGS (extra `match` flags). Needs jq.
set -euo pipefail
cd "$(dirname "$0")/../.."
n=${1:-10}
degrees=${2:-40}
photos=${PHOTOS:-$HOME/.cache/autoscaler-corpus/photos-1600}
command -v jq >/dev/null || { echo "viewpoint_benchmark: needs jq" >&2; exit 1; }
cargo build --release -q -p autoscaler-tools --bin autoscaler --example warp_pair
bin=target/release/autoscaler
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
echo "| photo | mutual matches | homography inliers | MMA@3 of the inliers | mean corner error |"
echo "|---|---:|---:|---:|---:|"
count=0 sum=0 worst=0
while IFS=$'\t' read -r name _ _ _ sha _ _ _ split; do
    [ "$split" = val ] && [ -f "$photos/${sha:0:20}.png" ] || continue
    [ "$count" -lt "$n" ] || break
    d=$work/$count
    target/release/examples/warp_pair "$photos/${sha:0:20}.png" "$d" "$degrees" 400 320 >/dev/null
    # shellcheck disable=SC2086
    "$bin" -q match "$d/a.png" "$d/b.png" --whole-image --step 4 --geometry homography \
        ${MODEL:+--model "$MODEL"} ${FLAGS:-} -o "$d/m.json"
    matched=$(jq '.stages[] | select(.stage == "mutual nearest") | .remaining' "$d/m.json")
    inliers=$(jq '.geometry.inliers' "$d/m.json")
    report=$("$bin" eval --matches "$d/m.json" --homography "$d/h.txt" --json)
    mma=$(jq -r '.mma[2]' <<<"$report")
    corner=$(jq -r '.model_corner_error' <<<"$report")
    printf '| %s | %s | %s | %.1f %% | %.2f px |\n' "${name#*:}" "$matched" "$inliers" \
        "$(jq -n "$mma * 100")" "$corner"
    sum=$(jq -n "$sum + $corner")
    worst=$(jq -n "[$worst, $corner] | max")
    count=$((count + 1))
done < <(grep -v '^#' tools/train/corpus/manifest.tsv | tail -n +2)
printf '| mean of %d | | | | %.2f px (worst %.2f px) |\n' "$count" "$(jq -n "$sum / $count")" "$worst"
