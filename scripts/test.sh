#!/usr/bin/env bash
# Set up and run the full test suite (GUI tests under a virtual X server).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
export PYMM_LOG_FILE=0
if command -v xvfb-run >/dev/null 2>&1; then
  exec xvfb-run -a -s "-screen 0 1600x1000x24" python -m pytest "$@"
else
  exec python -m pytest "$@"
fi
