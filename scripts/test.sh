#!/usr/bin/env bash
# The README's test command: every unit, kernel (on the software adapter when there is no GPU)
# and integration test, then the GPU check's dry run (scripts/test-gpu-check.sh) and the SLURM
# integration test on a one-node cluster (scripts/slurm/test-local.sh; installs slurm-wlm and
# munge where missing).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo test --release --no-fail-fast 2>&1
bash scripts/test-gpu-check.sh
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  echo "test: installing slurm-wlm munge" >&2
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq slurm-wlm munge >/dev/null
fi
bash scripts/slurm/test-local.sh
