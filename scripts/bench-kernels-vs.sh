#!/usr/bin/env bash
# The training step's and the sampling call's kernel time, this build against another build of
# adaplan (e.g. an older revision's), alternated round by round so that a shared machine's slow
# spells fall on both. Prints one row per round and the best of each side.
#   usage: scripts/bench-kernels-vs.sh OTHER_BINARY ROUNDS [bench kernels options...]
#   e.g.   git worktree add /tmp/old a5ee87d && (cd /tmp/old && cargo build --release)
#          scripts/bench-kernels-vs.sh /tmp/old/target/release/adaplan 3 --dim 48 --mults 1,1,1 --batch 16
set -euo pipefail
cd "$(dirname "$0")/.."
other=$1; rounds=$2; shift 2
source scripts/setup.sh
new=target/release/adaplan
# "kernel time X s": the training step's first, the sampling call's second (both versions)
times() { "$1" bench kernels "${@:2}" 2>/dev/null | grep -o '^kernel time [0-9.]* s' | awk '{print $3}' | paste -sd' '; }
echo "| round | other: train s | other: sample s | this: train s | this: sample s |"
echo "|---:|---:|---:|---:|---:|"
best=(inf inf inf inf)
for r in $(seq 1 "$rounds"); do
  read -r ot os < <(times "$other" "$@")
  read -r nt ns < <(times "$new" "$@" --no-baseline)
  echo "| $r | $ot | $os | $nt | $ns |"
  i=0
  for v in $ot $os $nt $ns; do
    best[$i]=$(awk -v a="${best[$i]}" -v b="$v" 'BEGIN { print (a == "inf" || b < a) ? b : a }')
    i=$((i + 1))
  done
done
echo "| best | ${best[0]} | ${best[1]} | ${best[2]} | ${best[3]} |"
awk -v a="${best[0]}" -v b="${best[2]}" -v c="${best[1]}" -v d="${best[3]}" \
  'BEGIN { printf "\nspeed-up (best other / best this): training step %.2fx, sampling call %.2fx\n", a / b, c / d }'
