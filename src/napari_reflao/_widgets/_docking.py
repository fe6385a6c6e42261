"""Where a napari-reflao dock widget sits: in tabs with its siblings, under a readable label.

napari docks a widget opened from the Plugins menu on the right, below the widgets already
there (``viewer.window.add_dock_widget(widget, name="Focus stack (napari-reflao)")``, no
``tabify``), and a manifest has no say in where: seven widgets stacked ask for a window over
3200 px tall. So each widget joins the tabs of a napari-reflao widget already docked in the same
area the moment it is docked (``QDockWidget.dockLocationChanged``, emitted inside
``QMainWindow.addDockWidget``, before the window grows). Its tab loses the menu's
``" (napari-reflao)"`` suffix, the tab bar shows whole labels (scrolling rather than cutting
them to "S…"), and the dock widens to show every label where the canvas stays at least as wide.
Only the first docking does this: a widget that napari tabifies itself (``tabify=True``) ends
where napari puts it, one dragged elsewhere later stays there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from qtpy.QtCore import Qt, QTimer
from qtpy.QtWidgets import QDockWidget, QMainWindow, QTabBar

if TYPE_CHECKING:
    from qtpy.QtWidgets import QWidget

__all__ = ["MENU_SUFFIX", "follow_dock", "readable_tabs"]

MENU_SUFFIX = " (napari-reflao)"
"""What napari appends to a widget's name in the Plugins menu and its dock title."""

_OURS = "napari_reflao_dock"  # dynamic property: None (not ours), False (not yet docked), True


def follow_dock(widget: QWidget) -> None:
    """Watch the dock ``widget`` was just put into (call on its ``ParentChange`` event)."""
    dock = widget.parentWidget()
    if not isinstance(dock, QDockWidget) or dock.property(_OURS) is not None:
        return
    dock.setProperty(_OURS, False)
    dock.dockLocationChanged.connect(lambda area: _docked(dock, area))


def _docked(dock: QDockWidget, area: Qt.DockWidgetArea) -> None:
    main = dock.parentWidget()
    if not isinstance(main, QMainWindow) or area == Qt.DockWidgetArea.NoDockWidgetArea:
        return
    if not dock.property(_OURS):  # first docked: join the siblings' tabs
        dock.setProperty(_OURS, True)
        title = dock.windowTitle()
        if title.endswith(MENU_SUFFIX):
            dock.setWindowTitle(title.removesuffix(MENU_SUFFIX))
        siblings = [d for d in _our_docks(main) if d is not dock and not d.isFloating()
                    and not d.isHidden() and main.dockWidgetArea(d) == area]
        tabbed = main.tabifiedDockWidgets(dock)
        if siblings and not any(d in tabbed for d in siblings):
            main.tabifyDockWidget(siblings[0], dock)
            dock.show()
            dock.raise_()
    readable_tabs(main)
    QTimer.singleShot(0, lambda: readable_tabs(main, widen=dock))  # once the tab bar exists


def _our_docks(main: QMainWindow) -> list[QDockWidget]:
    return [d for d in main.findChildren(QDockWidget) if d.property(_OURS)]


def readable_tabs(main: QMainWindow, widen: QDockWidget | None = None) -> None:
    """Whole labels on the tab bars that hold napari-reflao docks (scroll buttons if need be).

    With ``widen``, that dock widens until every label of its tab bar shows, provided the
    canvas (the central widget) stays at least as wide as the dock.
    """
    try:
        _readable_tabs(main, widen)
    except RuntimeError:  # the window or the dock was deleted meanwhile
        pass


def _readable_tabs(main: QMainWindow, widen: QDockWidget | None) -> None:
    titles = {d.windowTitle() for d in _our_docks(main)}
    for bar in main.findChildren(QTabBar, options=Qt.FindChildOption.FindDirectChildrenOnly):
        texts = {bar.tabText(i) for i in range(bar.count())}
        if not texts & titles:
            continue
        bar.setElideMode(Qt.TextElideMode.ElideNone)
        bar.setUsesScrollButtons(True)
        if widen is None or widen.windowTitle() not in texts or not bar.isVisible():
            continue
        need = bar.sizeHint().width() + 4
        central = main.centralWidget()
        grow = need - widen.width()
        if grow > 0 and central is not None and central.width() - grow >= need:
            main.resizeDocks([widen], [need], Qt.Orientation.Horizontal)
