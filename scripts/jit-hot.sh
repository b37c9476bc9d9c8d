#!/usr/bin/env bash
# Where a running adaplan process spends its time inside the shader code lavapipe compiled
# (JIT code has no symbols, so perf alone shows bare addresses): samples PID with perf for
# SECONDS, takes the hottest REGION bytes of JIT code, disassembles them from the live
# process with gdb, and prints each instruction with its samples and a summary by opcode.
# Needs perf and gdb (apt-get install linux-perf gdb), and root or perf_event_paranoid <= 1.
#   bash scripts/jit-hot.sh PID [SECONDS=5] [REGION=4096] [OUT_DIR=/tmp/jit-hot]
set -euo pipefail
pid=$1; secs=${2:-5}; region=${3:-4096}; out=${4:-/tmp/jit-hot}
mkdir -p "$out"
perf record -F 2000 -p "$pid" -o "$out/perf.data" -- sleep "$secs" >/dev/null 2>&1
perf script -i "$out/perf.data" -F ip 2>/dev/null >"$out/ips.txt"
start=$(python3 - "$out/ips.txt" "$region" <<'PY'
import sys, collections
ips = [int(l, 16) for l in open(sys.argv[1]) if l.strip()]
region = int(sys.argv[2])
jit = [a for a in ips if 0x7f0000000000 <= a < 0x800000000000]
# the window of `region` bytes (aligned to 256) holding the most samples
c = collections.Counter(a >> 8 for a in jit)
best = max(c, key=lambda k: sum(c.get(k + d, 0) for d in range(region // 256)))
print(hex(best << 8))
print(f"{len(jit)} of {len(ips)} samples in JIT code", file=sys.stderr)
PY
)
gdb -p "$pid" -batch -ex "x/$((region / 3))i $start" 2>/dev/null | grep "0x" >"$out/dis.txt" || true
python3 - "$out/ips.txt" "$out/dis.txt" "$start" "$region" <<'PY'
import sys, collections
ips = collections.Counter(int(l, 16) for l in open(sys.argv[1]) if l.strip())
start, region = int(sys.argv[3], 16), int(sys.argv[4])
ops, n, lines = collections.Counter(), 0, []
for l in open(sys.argv[2]):
    l = l.strip().replace("=>", "").strip()
    try:
        a = int(l.split()[0].rstrip(":"), 16)
    except ValueError:
        continue
    if a >= start + region:
        break
    op = l.split("\t")[1].split()[0] if "\t" in l else "?"
    k = ips.get(a, 0)
    ops[op] += k
    n += k
    lines.append(f"{k:5d} {l[:120]}")
open(sys.argv[2].replace("dis.txt", "annotated.txt"), "w").write("\n".join(lines) + "\n")
print(f"region {hex(start)} +{region}: {n} samples ({100 * n / max(sum(ips.values()), 1):.0f} % of all)")
for op, k in ops.most_common(16):
    print(f"  {op:14s} {k:6d} {100 * k / max(n, 1):5.1f} %")
PY
echo "annotated disassembly: $out/annotated.txt" >&2
