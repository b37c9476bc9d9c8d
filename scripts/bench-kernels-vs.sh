#!/usr/bin/env bash
# The training step's and the sampling call's kernel time, this build against another build of
# adaplan (e.g. an older revision's), alternated round by round so that a shared machine's slow
# spells fall on both. Prints one row per round, the best and the median of each side, and the
# speed-ups of both.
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
rows=()
for r in $(seq 1 "$rounds"); do
  read -r ot os < <(times "$other" "$@")
  read -r nt ns < <(times "$new" "$@" --no-baseline)
  echo "| $r | $ot | $os | $nt | $ns |"
  rows+=("$ot $os $nt $ns")
done
# best (least) and median of column $1 over the rounds
stat() { printf '%s\n' "${rows[@]}" | awk -v c="$1" '{ print $c }' | sort -g | awk -v kind="$2" '
  { v[NR] = $1 } END { if (kind == "best") print v[1]; else print (NR % 2 ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2) }'; }
summary=""
for kind in best median; do
  read -r a b c d < <(echo "$(stat 1 $kind) $(stat 2 $kind) $(stat 3 $kind) $(stat 4 $kind)")
  echo "| $kind | $a | $b | $c | $d |"
  summary+=$(awk -v k="$kind" -v a="$a" -v b="$b" -v c="$c" -v d="$d" \
    'BEGIN { printf "%s: training step %.2fx, sampling call %.2fx; ", k, a / c, b / d }')
done
echo
echo "speed-up (other / this): ${summary%; }"
