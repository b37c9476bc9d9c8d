#!/usr/bin/env bash
# The GPU check's dry run, as a bare GPU machine would get it: binaries packaged here, then a
# clean copy of the checkout (tracked and unignored files, what the device tool carries) with
# cargo off the PATH. On this machine's software adapter the check must refuse without
# --small, and with --small pass every step, writing at most 8 files under $OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
fail() { echo "test-gpu-check: FAIL: $*" >&2; exit 1; }

bash scripts/gpu-check.sh --package "$tmp/pkg" > /dev/null
mkdir "$tmp/clone"
git ls-files -z -co --exclude-standard | tar --null -T - -cf - 2>/dev/null | tar -xf - -C "$tmp/clone"
bare=(env PATH=/usr/sbin:/usr/bin:/sbin:/bin)
"${bare[@]}" bash -c 'command -v cargo' > /dev/null && fail "cargo is still on the bare PATH"

cd "$tmp/clone"
t0=$SECONDS
rc=0
"${bare[@]}" OUT="$tmp/refused" bash scripts/gpu-check.sh --prebuilt "$tmp/pkg" 2> "$tmp/refused.err" || rc=$?
[ $rc = 3 ] || fail "without --small on a software adapter: exit $rc, want 3"
refusal_s=$((SECONDS - t0))
[ $refusal_s -le 30 ] || fail "the refusal took $refusal_s s"
grep -q '^refused: no GPU on Vulkan' "$tmp/refused/gpu-check/summary.txt" || fail "no refusal line"
grep -q 'adapters found' "$tmp/refused.err" || fail "the refusal does not list the adapters"
grep -q '== ldconfig -p (Vulkan)' "$tmp/refused/gpu-check/facts.txt" || fail "no Vulkan facts"
[ ! -e "$tmp/refused/gpu-check/kernels.log" ] || fail "the refused check ran the kernel tests"

rc=0
"${bare[@]}" OUT="$tmp/small" bash scripts/gpu-check.sh --small --prebuilt "$tmp/pkg" 2> "$tmp/small.err" || rc=$?
s="$tmp/small/gpu-check/summary.txt"
[ $rc = 0 ] || { cat "$s" >&2; fail "--small --prebuilt: exit $rc"; }
n=$(find "$tmp/small" -type f | wc -l)
[ "$n" -le 8 ] || fail "$n files under \$OUT, at most 8 come back"
deep=$(find "$tmp/small" -mindepth 3 | wc -l)
[ "$deep" = 0 ] || fail "files more than 2 folders down"
for st in adapter kernels bench-kernels bench; do
  grep -q "^$st: exit 0," "$s" || { cat "$s" >&2; fail "step $st did not pass"; }
done
grep -q '^kernel tests: test result: ok' "$s" || fail "kernel tests"
for f in facts.txt kernels.log bench-kernels.md bench.md bench.json; do
  [ -s "$tmp/small/gpu-check/$f" ] || fail "$f missing or empty"
done
grep -q '^| U-Net: forward' "$tmp/small/gpu-check/bench.md" || fail "no U-Net rows in bench.md"
grep -q 'K 100' "$tmp/small/gpu-check/bench-kernels.md" || fail "bench kernels did not profile K = 100"
echo "test-gpu-check: ok (refused in $refusal_s s; --small: $n files, every step passed)"
