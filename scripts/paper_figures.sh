#!/usr/bin/env bash
# Regenerate every figure of docs/paper.md into docs/images/paper/ (JSONs and step timings in
# benchmarks/results/paper/), from the shipped models and fixed seeds. Resumable: a step whose
# outputs exist is skipped; --force redoes it.
#   bash scripts/paper_figures.sh [--force] [--only STEP ...] [--out docs/images/paper]
#        [--models network1 network2 network3] [--rerun-benchmarks] [--list]
# Steps: reflected-focus matrix predictions histograms hybrid robustness separation
# (benchmarks/paper_figures.py --help says more).
set -euo pipefail
cd "$(dirname "$0")/.."
exec python benchmarks/paper_figures.py "$@"
