#!/usr/bin/env bash
#SBATCH --job-name=adaplan-train
#SBATCH --output=slurm-%x-%j.out
# One sbatch line runs a whole experiment on a SLURM cluster (docs/cluster.md):
#   sbatch --export=ALL,CONFIG=configs/paper.toml,SHARDS=8 scripts/slurm/pipeline.sbatch
# This job trains every stage of CONFIG (expert, dataset, diffusion, ensemble) into RUN, then
# submits the evaluation as a job array of SHARDS tasks (shard.sbatch, GPUS GPUs each) and a merge
# job that runs when every task has succeeded (merge.sbatch), writing RESULTS.
# Variables: CONFIG (required), SHARDS (4), GPUS per task (1; 0 on a cluster without GPUs),
# RUN (runs/<name>), RESULTS (results/<name>), ADAPLAN (target/release/adaplan), LOGS (the
# folder of the array's and the merge's job logs, default: the submit folder).
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
: "${CONFIG:?set CONFIG: sbatch --export=ALL,CONFIG=configs/paper.toml scripts/slurm/pipeline.sbatch}"
SHARDS=${SHARDS:-4} GPUS=${GPUS:-1}
ADAPLAN=${ADAPLAN:-target/release/adaplan}
# the config's name, as adaplan names its folders
name=$(sed -n 's/^name *= *"\([^"]*\)".*/\1/p' "$CONFIG" | head -1)
name=${name:-$(basename "$CONFIG" .toml)}
RUN=${RUN:-runs/$name} RESULTS=${RESULTS:-results/$name}
for stage in "train expert" "data gen" "train diffusion" "train ensemble" "train bc"; do
  # shellcheck disable=SC2086
  "$ADAPLAN" $stage -c "$CONFIG" --out "$RUN"
done
export CONFIG RUN RESULTS ADAPLAN
LOGS=${LOGS:-.}
gres=()
[ "$GPUS" -gt 0 ] && gres=(--gres="gpu:$GPUS")
array=$(sbatch --parsable --export=ALL --array="0-$((SHARDS - 1))" "${gres[@]}" \
  --output="$LOGS/slurm-%x-%A_%a.out" scripts/slurm/shard.sbatch)
merge=$(sbatch --parsable --export=ALL --dependency="afterok:$array" \
  --output="$LOGS/slurm-%x-%j.out" scripts/slurm/merge.sbatch)
echo "adaplan: evaluation array $array ($SHARDS shards), merge job $merge -> $RESULTS"
