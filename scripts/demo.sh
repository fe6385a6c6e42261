#!/usr/bin/env bash
# Set up napari-reflao and run the main job: the simulated end-to-end AO experiment
# (acquire through the Micro-Manager devices, predict with the shipped network, correct,
# validate by two-photon physics). Extra arguments go to `reflao demo` (e.g. --guide-star).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
reflao demo --out out/demo "$@"
