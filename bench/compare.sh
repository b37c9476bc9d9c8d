#!/usr/bin/env bash
# highway-env and this port, one environment on one core each, same presets and policy,
# back to back (so under the same machine load). Usage: bash bench/compare.sh [PY_STEPS] [RS_STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
bash bench/setup.sh
bench/.venv/bin/python bench/highway_env_speed.py --preset paper --preset highway-v0 --steps "${1:-8}"
bench/.venv/bin/python bench/highway_env_speed.py --preset highway-fast-v0 --steps "$(( ${1:-8} * 25 ))"
cargo run -q --release -- sim bench --envs 1 --threads 1 --steps "${2:-1000}" \
    --preset paper --preset highway-v0 --preset highway-fast-v0
