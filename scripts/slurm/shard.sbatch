#!/usr/bin/env bash
#SBATCH --job-name=adaplan-shard
#SBATCH --output=slurm-%x-%A_%a.out
# One task of the evaluation array: shard SLURM_ARRAY_TASK_ID of SLURM_ARRAY_TASK_COUNT of the
# planners' episodes and of the sweep's, written as partials under RESULTS/shards/. Submitted by
# pipeline.sbatch with CONFIG, RUN, RESULTS and ADAPLAN exported; a failed task is rerun alone:
#   sbatch --export=ALL,CONFIG=...,RUN=...,RESULTS=... --array=3 scripts/slurm/shard.sbatch
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
: "${CONFIG:?}" "${RUN:?}" "${RESULTS:?}" "${SLURM_ARRAY_TASK_ID:?run as an array task}"
ADAPLAN=${ADAPLAN:-target/release/adaplan}
shard="$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"
"$ADAPLAN" eval planners -c "$CONFIG" --out "$RUN" --results "$RESULTS" --shard "$shard"
"$ADAPLAN" sweep -c "$CONFIG" --out "$RUN" --results "$RESULTS" --shard "$shard"
