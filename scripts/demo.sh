#!/usr/bin/env bash
# Set up napari-reflao and run the main job on the simulated microscope.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
reflao stack --out out/stack "$@"
