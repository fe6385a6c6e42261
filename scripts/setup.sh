#!/usr/bin/env bash
# Install napari-reflao (editable) and, with --test, what the test suite needs, into the current
# Python environment. Debian packages for the GUI tests (Xvfb) are installed when running as root.
set -euo pipefail
cd "$(dirname "$0")/.."
extra=""
if [ "${1:-}" = "--test" ]; then
  extra="[test]"
  if ! command -v xvfb-run >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq xvfb xauth libxcb-icccm4 \
        libxcb-keysyms1 libxcb-image0 libxcb-render-util0 libxcb-xinerama0 libxcb-xkb1 \
        libxkbcommon-x11-0 libxcb-cursor0 libxcb-shape0 libegl1 libgl1 libglib2.0-0 \
        libfontconfig1 libdbus-1-3 >/dev/null
    else
      echo "setup: xvfb-run not found; install Debian's xvfb to run the GUI tests" >&2
    fi
  fi
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
python -m pip install -q -c .ci/constraints.txt -e ".${extra}"
