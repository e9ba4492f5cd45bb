#!/usr/bin/env bash
# The dive record's cost on the default mission: `cavepi sim` without and with --mcap,
# alternated N times (default 5) on the same machine; prints each wall time and the medians.
# Usage: scripts/bench-record.sh [N]   (after `cargo build --release`)
set -euo pipefail
n=${1:-5}
bin="$(dirname "$0")/../target/release/cavepi"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
plain=() rec=()
for i in $(seq "$n"); do
  for mode in plain mcap; do
    args=(sim --seed 1 --no-plots --quiet --out "$tmp/$mode")
    [ "$mode" = mcap ] && args+=(--mcap)
    s=$(date +%s.%N); "$bin" "${args[@]}" >/dev/null 2>&1; e=$(date +%s.%N)
    w=$(echo "$e - $s" | bc -l)
    printf '%s %d: %.2f s\n' "$mode" "$i" "$w"
    if [ "$mode" = mcap ]; then rec+=("$w"); else plain+=("$w"); fi
  done
done
median() { printf '%s\n' "$@" | sort -g | awk '{a[NR]=$1} END {print (NR%2 ? a[(NR+1)/2] : (a[NR/2]+a[NR/2+1])/2)}'; }
mp=$(median "${plain[@]}"); mr=$(median "${rec[@]}")
bytes=$(stat -c %s "$tmp/mcap/dive/dive_0.mcap")
sim_s=$(grep -o '"sim_time_s": [0-9.]*' "$tmp/mcap/summary.json" | awk '{print $2}')
printf 'median without %.2f s, with --mcap %.2f s: ratio %.3f\n' "$mp" "$mr" "$(echo "$mr / $mp" | bc -l)"
printf 'record: %.1f MB for %.0f s of mission, %.1f MB per minute\n' "$(echo "$bytes/1000000" | bc -l)" "$sim_s" "$(echo "$bytes/1000000*60/$sim_s" | bc -l)"
