#!/usr/bin/env bash
# The SLURM integration test: a one-node cluster on this machine (local-cluster.sh) runs the
# one-line submission of configs/ci.toml (pipeline.sbatch: training, a 2-task evaluation array,
# the dependent merge), and the merged results must equal one unsharded local run's: per-episode
# results byte for byte, the sweep's metrics apart from clock fields. Needs root, slurm-wlm, munge.
set -euo pipefail
cd "$(dirname "$0")/../.."
t=$(mktemp -d)
# the test's verdict is already printed when this runs: a leftover temp file must not change it
cleanup() {
  local rc=$?
  bash scripts/slurm/local-cluster.sh stop "$t/cluster" || true
  rm -rf "$t" 2>/dev/null || { sleep 1; rm -rf "$t" 2>/dev/null || echo "slurm test: left $t" >&2; }
  exit "$rc"
}
trap cleanup EXIT
fail() { echo "slurm test: FAIL: $*" >&2; tail -n 20 "$t"/*.out "$t"/cluster/*.log >&2 2>/dev/null || true; exit 1; }
source scripts/slurm/local-cluster.sh start "$t/cluster"
export CONFIG=configs/ci.toml SHARDS=2 GPUS=0 RUN=$t/run RESULTS=$t/results LOGS=$t
export ADAPLAN=$PWD/target/release/adaplan
[ -x "$ADAPLAN" ] || fail "$ADAPLAN missing (cargo build --release)"
t0=$SECONDS
sbatch --parsable --export=ALL --output="$t/train.out" scripts/slurm/pipeline.sbatch > "$t/jobid"
# every job leaves the queue: training, the array, the merge (or one fails and the rest cancel)
while [ $((SECONDS - t0)) -lt 900 ]; do
  sleep 3
  [ -z "$(squeue -h 2>/dev/null)" ] && [ -f "$t/train.out" ] && grep -q "merge job" "$t/train.out" && break
  [ -f "$t/train.out" ] && ! squeue -h -j "$(cat "$t/jobid")" 2>/dev/null | grep -q . \
    && ! grep -q "merge job" "$t/train.out" && fail "the training job ended without submitting the array"
done
sleep 2
[ -z "$(squeue -h)" ] || fail "jobs still queued after 900 s"
for f in table.md metrics.json episodes.json sweep.md sweep.json fig2_mean_length.svg; do
  [ -s "$RESULTS/$f" ] || fail "the merge wrote no $f"
done
ls "$RESULTS"/shards/eval-0-of-2.json "$RESULTS"/shards/eval-1-of-2.json \
  "$RESULTS"/shards/sweep-0-of-2.json "$RESULTS"/shards/sweep-1-of-2.json > /dev/null \
  || fail "shard partials missing"
slurm_s=$((SECONDS - t0))
"$ADAPLAN" eval planners -c "$CONFIG" --out "$RUN" --results "$t/local" > /dev/null 2>&1
"$ADAPLAN" sweep -c "$CONFIG" --out "$RUN" --results "$t/local" > /dev/null 2>&1
cmp -s "$RESULTS/episodes.json" "$t/local/episodes.json" || fail "episodes.json differs from the unsharded run"
python3 - "$RESULTS" "$t/local" <<'PY' || fail "metrics differ from the unsharded run"
import json, sys
def counts(path, keys):
    d = json.load(open(path))
    rows = [r for k in keys for r in (d[k] if k else d)]
    drop = lambda k: k.endswith("_s") or k.startswith("wall_") or "batched_nfe" in k
    return [{k: v for k, v in r.items() if not drop(k)} for r in rows]
a, b = sys.argv[1], sys.argv[2]
assert counts(f"{a}/metrics.json", ["planners"]) == counts(f"{b}/metrics.json", ["planners"]), "metrics.json"
assert json.load(open(f"{a}/metrics.json"))["paired"] == json.load(open(f"{b}/metrics.json"))["paired"], "paired"
assert counts(f"{a}/sweep.json", ["adaptive", "fixed"]) == counts(f"{b}/sweep.json", ["adaptive", "fixed"]), "sweep.json"
PY
echo "slurm test: ok (train, 2-task array and merge in ${slurm_s} s; merged = unsharded)"
