from __future__ import annotations

from pathlib import Path

import npe2
import numpy as np
import pytest

import napari_reflao

WIDGETS = ["Microscope", "Focus stack", "SLM", "Dataset", "Training", "Correction", "Calibration"]


def test_the_manifest_names_every_widget_and_sample():
    path = Path(napari_reflao.__file__).parent / "napari.yaml"
    manifest = npe2.PluginManifest.from_file(path)
    assert manifest.name == "napari-reflao"
    assert [w.display_name for w in manifest.contributions.widgets] == WIDGETS
    assert {s.key for s in manifest.contributions.sample_data} == {
        "focus_stack_aberrated", "focus_stack_unaberrated"}
    for command in manifest.contributions.commands:  # every python_name resolves
        module, _, attr = command.python_name.partition(":")
        assert callable(getattr(__import__(module, fromlist=[attr]), attr))


def test_the_entry_point_names_the_manifest():
    import tomllib

    root = Path(napari_reflao.__file__).resolve().parents[2]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    assert project["entry-points"]["napari.manifest"] == {
        "napari-reflao": "napari_reflao:napari.yaml"}


@pytest.fixture
def plugin():
    """npe2 knows the plugin (through its entry point, or from the file when the installed
    metadata belongs to another checkout)."""
    pm = npe2.PluginManager.instance()
    pm.discover()
    if "napari-reflao" not in {m.name for m in pm.iter_manifests()}:
        pm.register(npe2.PluginManifest.from_file(Path(napari_reflao.__file__).parent /
                                                  "napari.yaml"))
    return pm


def test_widgets_open_from_the_plugins_menu(make_viewer, core, plugin):
    viewer = make_viewer()
    _dock, widget = viewer.window.add_plugin_dock_widget("napari-reflao", "Microscope")
    assert type(widget).__name__ == "MicroscopeWidget" and widget.viewer is not None
    assert widget.core is core  # the shared core


def test_the_sample_stacks_show_the_aberration(make_viewer, plugin):
    viewer = make_viewer()
    viewer.open_sample("napari-reflao", "focus_stack_aberrated")
    viewer.open_sample("napari-reflao", "focus_stack_unaberrated")
    assert [layer.name for layer in viewer.layers] == ["aberrated stack", "unaberrated stack"]
    # one (3, M, M) focus stack per layer, as the Correction widget predicts from
    stacks = [viewer.layers[n].data for n in ("aberrated stack", "unaberrated stack")]
    assert all(s.shape == (3, 192, 192) and s.dtype == np.uint8 for s in stacks)
    ab, flat = (s[1] for s in stacks)  # at focus
    # an aberrated focus spreads the light: the in-focus plane is far less sharp
    assert _sharpness(ab) < 0.5 * _sharpness(flat)


def _sharpness(plane):
    q = np.clip(plane.astype(float) - np.median(plane), 0, None)
    return (q**2).sum() / q.sum() ** 2
