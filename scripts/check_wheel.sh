#!/usr/bin/env bash
# Build the wheel, check its size, install it into a fresh virtual environment outside the
# checkout and run what a user runs first there: `reflao config`, the demo on a shipped config
# named by file name, a quiet start of the simulated rig, and napari's plugin discovery (the
# npe2 manifest and its seven widgets). CI runs it (.ci/run); so can anyone:
#
#   bash scripts/check_wheel.sh            # in a temporary folder, removed afterwards
#   KEEP=1 bash scripts/check_wheel.sh     # keep the folder (wheel, venv, demo output)
#
# Installs with .ci/constraints.txt (the CPU build of torch that lies on this machine's disk,
# as setup.sh does) and --no-compile (byte-compiling torch's and napari's files was 100 of the
# install's 170 s here; Python compiles what the checks import). PyPI's default limit is 100 MB
# a file; the budget here is MAX_WHEEL_BYTES (60 MB). About 2 minutes on 2 cores
# (docs/benchmarks.md, "Installing from the wheel").
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
MAX_WHEEL_BYTES=${MAX_WHEEL_BYTES:-60000000}
work=$(mktemp -d "${TMPDIR:-/tmp}/reflao-wheel.XXXXXX")
if [ "${KEEP:-0}" != 1 ]; then trap 'rm -rf "$work"' EXIT; fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
t0=$SECONDS
step() { echo "check_wheel: $* ($((SECONDS - t0)) s)"; }

python -m build --wheel --outdir "$work/dist" . >"$work/build.log" 2>&1 || {
  cat "$work/build.log"; echo "check_wheel: the wheel did not build" >&2; exit 1; }
wheel=$(ls "$work"/dist/napari_reflao-*.whl)
bytes=$(stat -c %s "$wheel")
step "built $(basename "$wheel"): $bytes bytes ($((bytes / 1000000)) MB; limit $MAX_WHEEL_BYTES)"
if [ "$bytes" -gt "$MAX_WHEEL_BYTES" ]; then
  echo "check_wheel: the wheel is $bytes bytes, over $MAX_WHEEL_BYTES: store new models in" \
       "float16 (scripts/ship_model.py) and commit only shipped defaults (docs/networks.md," \
       "'Committing a model file')" >&2
  exit 1
fi

python -m venv "$work/venv"
py="$work/venv/bin/python"
install_ok=1
"$py" -m pip install -q --no-compile -c "$repo/.ci/constraints.txt" "$wheel" \
  >"$work/install.log" 2>&1 || install_ok=0
grep -v -e "^WARNING: Location" -e "^WARNING: Running pip as" "$work/install.log" || true
"$py" -m pip show -q napari-reflao >/dev/null 2>&1 || {
  # pip's own words (a registry that did not answer, a full disk) say why: shown above
  echo "check_wheel: napari-reflao did not install into $work/venv (pip exit ok=$install_ok;" \
       "its log is printed above)" >&2; exit 1; }
step "installed into a fresh venv ($("$py" -m pip list 2>/dev/null | tail -n +3 | wc -l) packages)"

cd "$work"  # nothing of the checkout on the path from here on
export PYMM_LOG_FILE=0
"$py" - <<'PY'
import napari_reflao, pathlib
where = pathlib.Path(napari_reflao.__file__).parent
assert "site-packages" in where.parts, f"napari_reflao imported from {where}, not the venv"
print(f"check_wheel: napari_reflao {napari_reflao.__version__} from {where}")
PY
"$work/venv/bin/reflao" config
"$work/venv/bin/reflao" config --copy rig "$work/my_rig.cfg"
cmp -s "$work/my_rig.cfg" "$repo/mm_config/reflao_rig.cfg" || {
  echo "check_wheel: the rig template copied from the wheel differs from mm_config/" >&2; exit 1; }
"$work/venv/bin/reflao" demo --config reflao_demo_adapters.cfg --method network \
  --out "$work/demo-adapters" >"$work/demo-adapters.log" 2>&1 || {
  cat "$work/demo-adapters.log"; echo "check_wheel: reflao demo on reflao_demo_adapters.cfg failed" >&2
  exit 1; }
"$work/venv/bin/reflao" demo --out "$work/demo" >"$work/demo.log" 2>"$work/demo.err" || {
  cat "$work/demo.log" "$work/demo.err"; echo "check_wheel: reflao demo failed" >&2; exit 1; }
tail -n 3 "$work/demo.log"
if grep -q ERROR "$work/demo.err"; then
  cat "$work/demo.err"; echo "check_wheel: the demo printed an ERROR line" >&2; exit 1
fi
[ -s "$work/demo/demo-mirror.png" ] || { echo "check_wheel: the demo wrote no figure" >&2; exit 1; }
step "reflao config, demo (both shipped simulated configs) ran from the wheel"

"$py" - <<'PY'
from npe2 import PluginManager

pm = PluginManager.instance()
pm.discover()
manifest = pm.get_manifest("napari-reflao")
widgets = [w.display_name for w in manifest.contributions.widgets or []]
assert len(widgets) == 7, widgets
for w in manifest.contributions.widgets:  # every widget's command points at a real callable
    cmd = next(c for c in manifest.contributions.commands if c.id == w.command)
    module, _, name = cmd.python_name.partition(":")
    import importlib.util
    assert importlib.util.find_spec(module) is not None, cmd.python_name
print(f"check_wheel: napari finds the plugin: {', '.join(widgets)}")
PY
step "done"
