#!/usr/bin/env bash
# The README's test command: every unit, kernel (on the software adapter when there is no GPU)
# and integration test, then the GPU check's dry run (scripts/test-gpu-check.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo test --release --no-fail-fast 2>&1
bash scripts/test-gpu-check.sh
