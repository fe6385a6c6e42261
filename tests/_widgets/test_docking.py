"""The seven widgets opened from the Plugins menu share one tabbed dock that fits the screen,
under whole tab labels, and every layer they add is in view without a manual reset."""

from __future__ import annotations

from pathlib import Path

import npe2
import pytest
from qtpy.QtWidgets import QDockWidget, QTabBar

import napari_reflao
from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._view import in_view

MANIFEST = npe2.PluginManifest.from_file(Path(napari_reflao.__file__).parent / "napari.yaml")
MENU = [w.display_name for w in MANIFEST.contributions.widgets]


@pytest.fixture
def plugin():
    """npe2 knows the plugin (its entry point, or the manifest file of this checkout)."""
    pm = npe2.PluginManager.instance()
    pm.discover()
    if "napari-reflao" not in {m.name for m in pm.iter_manifests()}:
        pm.register(MANIFEST)
    return pm


def open_widget(viewer, name: str, how: str):
    """Open a widget as Plugins > napari-reflao > ``name`` does (its app-model action), or
    through ``add_plugin_dock_widget``; both dock it on the right without ``tabify``."""
    if how == "menu":
        from napari._app_model import get_app_model

        command = next(w.command for w in MANIFEST.contributions.widgets
                       if w.display_name == name)
        get_app_model().commands.execute_command(command).result()
    else:
        viewer.window.add_plugin_dock_widget("napari-reflao", name)
    return viewer.window.dock_widgets[f"{name} (napari-reflao)"]


def our_docks(window) -> list[QDockWidget]:
    return [d for d in window.findChildren(QDockWidget) if isinstance(d.widget(), ReflaoWidget)]


def assert_layers_in_view(viewer, qtbot, when: str) -> None:
    qtbot.wait(50)  # the canvas takes its new size
    out = [layer.name for layer in viewer.layers if not in_view(viewer, layer)]
    assert not out, f"{when}: {out} outside the canvas view"


@pytest.mark.parametrize("how", ["menu", "add_plugin_dock_widget"])
def test_the_seven_widgets_share_one_tabbed_dock_that_fits_the_screen(make_viewer, core, plugin,
                                                                     qtbot, how):
    viewer = make_viewer(show=True)
    window = viewer.window._qt_window
    screen_px = window.screen().availableGeometry().height()  # 1000 under the test's Xvfb
    for name in MENU:
        open_widget(viewer, name, how)
        qtbot.wait(10)
        assert window.height() <= screen_px, f"{name}: window {window.height()} px tall"
        assert window.minimumSizeHint().height() <= screen_px, name
    docks = our_docks(window)
    assert len(docks) == 7
    area = window.dockWidgetArea(docks[0])
    for dock in docks:  # one dock area, one group of tabs
        assert window.dockWidgetArea(dock) == area and not dock.isFloating()
        assert set(window.tabifiedDockWidgets(dock)) == set(docks) - {dock}
    qtbot.wait(50)
    bars = [b for b in window.findChildren(QTabBar)
            if b.isVisible() and {b.tabText(i) for i in range(b.count())} & set(MENU)]
    assert len(bars) == 1
    bar = bars[0]
    assert [bar.tabText(i) for i in range(bar.count())] == MENU  # without " (napari-reflao)"
    metrics = bar.fontMetrics()
    for i in range(bar.count()):  # each label drawn whole: "SLM", not "S…"
        assert bar.tabRect(i).width() >= metrics.horizontalAdvance(bar.tabText(i)), bar.tabText(i)
    # napari still knows each dock by its menu name
    assert set(viewer.window.dock_widgets) >= {f"{n} (napari-reflao)" for n in MENU}


@pytest.mark.slow
def test_new_layers_are_in_view_without_a_reset(make_viewer, core, plugin, qtbot, wait_idle,
                                                sim_cfg, tiny_models, errors):
    viewer = make_viewer(show=True)
    for name in MENU:  # the SLM widget shows its phase layers at once, then docks
        open_widget(viewer, name, "menu")
        assert_layers_in_view(viewer, qtbot, f"{name} opened")
    assert {"SLM: excitation phase", "SLM: detection phase"} <= {x.name for x in viewer.layers}
    widgets = {type(d.widget()).__name__: d.widget() for d in our_docks(viewer.window._qt_window)}
    scope = widgets["MicroscopeWidget"]
    scope.load(sim_cfg)
    wait_idle(scope)
    core.setProperty("Bench", "AberrationScale", 0.25)
    stack = widgets["FocusStackWidget"]
    stack.snap()
    wait_idle(stack)
    assert_layers_in_view(viewer, qtbot, "snapped")
    corr = widgets["CorrectionWidget"]
    corr.params.model.value = str(tiny_models["network2"])
    corr.predict()
    wait_idle(corr)
    corr.apply()
    wait_idle(corr)
    names = {x.name for x in viewer.layers}
    assert {"excitation focus: before", "excitation focus: after",
            "prediction: excitation phase", "focus stack: at focus"} <= names
    assert_layers_in_view(viewer, qtbot, "predicted and applied")
    # once the user zooms in, the view is theirs: layers updated in place leave it alone
    camera = viewer.scene.camera
    camera.zoom *= 3
    zoom, centre = camera.zoom, tuple(camera.center)
    stack.snap()
    wait_idle(stack)
    qtbot.wait(50)
    assert camera.zoom == zoom and tuple(camera.center) == centre
    assert not errors


DOCK_MIN_WIDTH_PX = 340
"""docs/gui.md: the dock of the seven narrows to the widest widget's minimum, 330 px measured
(Correction's, under the test's Xvfb at 1600 x 1000)."""
DOCK_OPEN_WIDTH_PX = 500
"""docs/gui.md: the seven open at 488 px measured, the width of their whole tab labels."""


def test_the_dock_opens_as_wide_as_its_tabs_and_narrows_to_its_widest_widget(
        make_viewer, core, plugin, qtbot):
    from qtpy.QtCore import Qt

    viewer = make_viewer(show=True)
    window = viewer.window._qt_window
    window.resize(1560, 960)
    for name in MENU:
        open_widget(viewer, name, "menu")
        qtbot.wait(10)
    qtbot.wait(100)
    docks = our_docks(window)
    widest = max(d.widget().minimumSizeHint().width() for d in docks)
    dock = next(d for d in docks if not d.visibleRegion().isEmpty())  # the current tab
    bar = next(b for b in window.findChildren(QTabBar)
               if b.isVisible() and {b.tabText(i) for i in range(b.count())} & set(MENU))
    opened = dock.width()
    window.resizeDocks([dock], [1], Qt.Orientation.Horizontal)  # the user narrows it
    qtbot.wait(50)
    print(f"widest widget {widest} px, tab labels {bar.sizeHint().width()} px, opened at "
          f"{opened} px, narrowed to {dock.width()} px")
    # opened as wide as the seven whole tab labels (the canvas has room) ...
    assert bar.sizeHint().width() <= opened <= DOCK_OPEN_WIDTH_PX
    # ... and narrowed down to the widest widget's minimum, the tab bar then scrolls
    assert widest <= dock.width() <= DOCK_MIN_WIDTH_PX
    for d in docks:  # every widget fits the narrowed dock: nothing is cut
        assert d.widget().minimumSizeHint().width() <= dock.width()
