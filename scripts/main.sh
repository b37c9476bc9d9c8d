#!/usr/bin/env bash
# The README's main job: set up, build, run the whole pipeline on a config
# (default configs/quick.toml; about 9-10 minutes from a fresh clone on 2 cores with the software
# adapter, more in a slow hour: README, "The two commands").
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
cargo build --release --quiet
./target/release/adaplan info
./target/release/adaplan run -c "${1:-configs/quick.toml}"
