"""Small pieces every widget uses: the default core, layers updated in place, labels."""

from __future__ import annotations

import contextlib
import functools
import weakref
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
from qtpy.QtCore import Qt
from qtpy.QtWidgets import QFrame, QLabel, QSizePolicy, QWidget
from superqt.utils import ensure_main_thread

from napari_reflao._widgets._view import keeper_for

if TYPE_CHECKING:
    from collections.abc import Callable

    import napari

__all__ = [
    "connect_core",
    "default_core",
    "gui_slot",
    "phase_image",
    "place",
    "show_image",
    "status_label",
    "table",
    "wrap_path",
]

F = TypeVar("F", bound="Callable[..., Any]")

PLACES: dict[str, tuple[float, float]] = {
    "stack": (0.0, 0.0),  # three 192-px camera planes in a row
    "slm": (212.0, 0.0),  # two 128-px phase maps
    "prediction": (212.0, 292.0),
    "focus": (212.0, 584.0),  # two excitation foci, 32 px shown at 4x
    "two_photon": (360.0, 584.0),  # two two-photon frames, shown 128 px wide, under the foci
}
"""Where each group of layers sits in the canvas (world pixels, (row, col) of its corner), so
that the groups of different widgets tile instead of piling up at the origin."""


def place(group: str, row: float = 0.0, col: float = 0.0) -> tuple[float, float]:
    """The ``translate`` of a layer ``(row, col)`` pixels inside a group's area."""
    r, c = PLACES[group]
    return (r + row, c + col)


def default_core() -> Any:
    """The shared pymmcore-plus core (``CMMCorePlus.instance()``), created as a ``UniMMCore``.

    When napari-micromanager (or anything else) created the global core first, that core is
    returned, whatever its class: napari-reflao then works beside it.
    """
    from pymmcore_plus.experimental.unicore import UniMMCore

    return UniMMCore.instance()


def gui_slot(func: F) -> F:
    """Run a widget method on the GUI thread, and not at all once its Qt object is deleted.

    For slots connected to core or rig signals, which may be emitted from worker threads.
    """

    @functools.wraps(func)
    def call(self: QWidget, *args: Any) -> Any:
        try:
            self.objectName()
        except RuntimeError:  # wrapped C/C++ object has been deleted
            return None
        return func(self, *args)

    return cast("F", ensure_main_thread(call))


def _accepted_args(func: Any) -> int | None:
    """How many positional arguments ``func`` takes (``None``: any number)."""
    import inspect

    try:
        params = inspect.signature(func).parameters.values()
    except (TypeError, ValueError):
        return None
    kinds = inspect.Parameter
    if any(p.kind is kinds.VAR_POSITIONAL for p in params):
        return None
    return sum(p.kind in (kinds.POSITIONAL_ONLY, kinds.POSITIONAL_OR_KEYWORD) for p in params)


def _alive(widget: QWidget | None) -> bool:
    if widget is None:
        return False
    try:
        widget.objectName()
    except RuntimeError:  # wrapped C/C++ object has been deleted
        return False
    return True


def connect_core(widget: QWidget, signal: Any, slot: Any) -> None:
    """Connect a core or rig signal to a bound method of ``widget`` for as long as it lives.

    The signal holds a relay that keeps the widget only weakly and, once the widget is gone
    (its Python object collected or its Qt object deleted), disconnects itself at the next
    emission instead of calling it. Nothing runs while Qt destroys the widget: a Python slot
    on ``destroyed`` runs inside the C++ destructor, during the viewer's teardown, which
    crashed the process on close (issue 27).
    """
    owner = weakref.ref(widget)
    name = slot.__name__
    n_args = _accepted_args(slot)

    def relay(*args: Any) -> Any:
        w = owner()
        if not _alive(w):
            with contextlib.suppress(TypeError, ValueError, RuntimeError):
                signal.disconnect(relay)
            return None
        return getattr(w, name)(*(args if n_args is None else args[:n_args]))

    signal.connect(relay)


def show_image(
    viewer: napari.Viewer | None, name: str, data: np.ndarray, **kwargs: Any
) -> Any:
    """Put ``data`` into the image layer ``name``, in place; add the layer if it is missing.

    ``kwargs`` (colormap, contrast limits, translate, scale...) are used when the layer is
    created; ``contrast_limits`` and ``metadata`` are also applied to an existing layer. A new
    layer out of sight fits the view to every layer (:mod:`~napari_reflao._widgets._view`).
    """
    if viewer is None:
        return None
    if name in viewer.layers:
        layer = viewer.layers[name]
        if getattr(layer, "data", None) is not None and np.ndim(layer.data) == np.ndim(data):
            layer.data = data
            if "contrast_limits" in kwargs:
                layer.contrast_limits = kwargs["contrast_limits"]
            if "metadata" in kwargs:
                layer.metadata.update(kwargs["metadata"])
            return layer
        viewer.layers.remove(layer)
    keeper = keeper_for(viewer)
    selection = viewer.layers.selection
    chosen, active = set(selection), selection.active
    with keeper.ours():  # napari fits the view to the first layer of an empty viewer itself
        layer = viewer.add_image(data, name=name, **kwargs)
    layer.metadata[PLUGIN_LAYER] = True
    users = [i for i, other in enumerate(viewer.layers) if not is_plugin_layer(other)]
    if users:  # below the user's own layers, which stay on top as they were
        viewer.layers.move(viewer.layers.index(layer), min(users))
        if any(not is_plugin_layer(x) for x in chosen):  # the user's selection stays
            selection.clear()
            selection.update(chosen)
            selection.active = active
    keeper.reveal(layer)  # a layer out of sight: fit the view to every layer
    return layer


PLUGIN_LAYER = "napari_reflao.layer"
"""The metadata key that marks a layer napari-reflao made (:func:`show_image`)."""


def is_plugin_layer(layer: Any) -> bool:
    """Whether napari-reflao made ``layer`` (its results); every other layer is the user's."""
    return bool(getattr(layer, "metadata", {}).get(PLUGIN_LAYER))


def phase_image(coefficients: Any, size: int = 128) -> np.ndarray:
    """Wrapped pupil phase ``[0, 2 pi)`` of Zernike coefficients (radians, Noll Z1..ZJ).

    float32 ``size x size`` on the pixel-centred pupil grid; ``NaN`` outside the pupil, which
    napari draws transparent. Piston is no degree of freedom: left out.
    """
    from napari_reflao.optics import phase_map, pupil_disk

    c = np.array(coefficients, dtype=float).ravel()
    c[:1] = 0.0
    phi: np.ndarray = np.mod(phase_map(c if c.size else np.zeros(1), size), 2 * np.pi).astype(
        np.float32
    )
    phi[~pupil_disk(size)] = np.nan
    return phi


def wrap_path(path: object) -> str:
    """A path for a rich-text label: HTML-escaped, breakable after each separator."""
    import html

    return html.escape(str(path)).replace("/", "/\u200b").replace("\\", "\\\u200b")


def table(columns: list[str], rows: list[str] | None = None, stretch: int | None = None) -> Any:
    """A read-only table view of ``columns`` and ``rows`` (``None``: no row header).

    Column ``stretch`` takes the spare width and the others fit their contents (``None``:
    all share it).
    """
    from qtpy.QtWidgets import QHeaderView, QTableWidget

    t = QTableWidget(len(rows or ()), len(columns))
    t.setHorizontalHeaderLabels(columns)
    t.setVerticalHeaderLabels(rows or [])
    t.verticalHeader().setVisible(rows is not None)  # type: ignore[union-attr]
    t.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
    top, mode = t.horizontalHeader(), QHeaderView.ResizeMode
    top.setSectionResizeMode(mode.Stretch if stretch is None else mode.ResizeToContents)  # type: ignore[union-attr]
    if stretch is not None:
        top.setSectionResizeMode(stretch, mode.Stretch)  # type: ignore[union-attr]
    return t


def status_label(text: str = "") -> QLabel:
    """A word-wrapping, selectable label for status lines."""
    label = QLabel(text)
    label.setWordWrap(True)
    label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
    label.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.MinimumExpanding)
    label.setFrameShape(QFrame.Shape.NoFrame)
    return label
