#!/usr/bin/env bash
#SBATCH --job-name=adaplan-merge
#SBATCH --output=slurm-%x-%j.out
# The array's partials (RESULTS/shards/) into the report one unsharded run writes (RESULTS/).
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
: "${RESULTS:?}"
"${ADAPLAN:-target/release/adaplan}" merge "$RESULTS" --results "$RESULTS"
