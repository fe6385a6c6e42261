#!/usr/bin/env bash
# Regenerate the GUI screenshots in docs/images/ (docs/gui.md): the screenshot test drives every
# widget on the simulated rig and writes its PNGs where REFLAO_SCREENSHOT_DIR points.
# With the shipped models installed (src/napari_reflao/models/) the Correction and Calibration
# pictures use them; otherwise one-epoch test networks (whose predictions are noise).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYMM_LOG_FILE=0 REFLAO_SCREENSHOT_DIR="$PWD/docs/images"
exec xvfb-run -a -s "-screen 0 1600x1000x24" \
  python -m pytest tests/_widgets/test_screenshots.py -q -p no:cacheprovider "$@"
