#!/usr/bin/env bash
# Refreshes this adapter's shipped kernel choices (src/gpu/tune/shipped.json): runs the main
# job (default configs/quick.toml) into scratch folders with an empty tuning cache and shipped
# choices off, then writes the choices it measured into shipped.json under this adapter's key,
# keeping other adapters' entries. Run it on a quiet machine: the choices are timings.
# Needs python3 (the standard library only) for the JSON merge. docs/kernels.md, "Shipped choices".
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --quiet
scratch="$(mktemp -d)"
ADAPLAN_CACHE_DIR="$scratch/cache" ./target/release/adaplan run -c "${1:-configs/quick.toml}" \
  --out "$scratch/run" --results "$scratch/results" --set gpu.shipped_choices=false
python3 - "$scratch/cache/autotune.json" src/gpu/tune/shipped.json <<'PY'
import json, os, sys
measured, shipped = sys.argv[1], sys.argv[2]
m = json.load(open(measured))
s = json.load(open(shipped))
if s.get("format") != m["format"]:
    s = {"format": m["format"], "adapters": {}}
for adapter, choices in m["adapters"].items():
    s["adapters"][adapter] = dict(sorted(choices.items()))
    print(f"{len(choices)} choices for {adapter}")
tmp = shipped + ".tmp"
with open(tmp, "w") as f:
    json.dump(s, f, indent=1, sort_keys=True)
    f.write("\n")
os.replace(tmp, shipped)
PY
echo "run record: $scratch/results/run.json"
