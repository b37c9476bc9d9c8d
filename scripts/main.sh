#!/usr/bin/env bash
# The README's main job: set up, build, run the pipeline on a config (default: configs/quick.toml).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --quiet
./target/release/adaplan info --selftest
