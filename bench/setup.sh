#!/usr/bin/env bash
# Makes bench/.venv with highway-env 1.12.1 (the version the simulator ports), for
# bench/highway_env_speed.py and shared/tools/make_traces.py.
set -euo pipefail
cd "$(dirname "$0")"
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -c "import highway_env" 2>/dev/null || .venv/bin/pip install -q highway-env==1.12.1
