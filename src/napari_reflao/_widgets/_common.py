"""Small pieces every widget uses: the default core, config lookup, layers updated in place.

Also the controls every form repeats: number boxes, buttons, path rows, forms.
"""

from __future__ import annotations

import functools
import os
import weakref
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
from qtpy.QtCore import Qt
from qtpy.QtWidgets import (
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QFrame,
    QHBoxLayout,
    QLabel,
    QLayout,
    QLineEdit,
    QPushButton,
    QSizePolicy,
    QSpinBox,
    QWidget,
)
from superqt.utils import ensure_main_thread

from napari_reflao._widgets._view import keeper_for

if TYPE_CHECKING:
    from collections.abc import Callable

    import napari

__all__ = [
    "DEFAULT_CONFIG",
    "button",
    "connect_core",
    "default_core",
    "find_config",
    "float_box",
    "form",
    "gui_slot",
    "hbox",
    "int_box",
    "path_row",
    "phase_image",
    "place",
    "show_image",
    "status_label",
    "wrap_path",
]

DEFAULT_CONFIG = "mm_config/reflao_sim.cfg"
"""The simulated rig's config, relative to the working directory or the package (see
:func:`find_config`)."""

F = TypeVar("F", bound="Callable[..., Any]")

PLACES: dict[str, tuple[float, float]] = {
    "stack": (0.0, 0.0),  # three 192-px camera planes in a row
    "slm": (212.0, 0.0),  # two 128-px phase maps
    "prediction": (212.0, 292.0),
    "focus": (212.0, 584.0),  # two excitation foci, 32 px shown at 4x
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


def find_config(name: str = DEFAULT_CONFIG) -> Path | None:
    """Where a config file lies (``None``: nowhere).

    Looked up as given, under the working directory, in the package (wheels ship
    ``mm_config/reflao_sim.cfg`` there), and in the source checkout of an editable install.
    ``$NAPARI_REFLAO_CONFIG`` overrides the default name.
    """
    if name == DEFAULT_CONFIG:
        name = os.environ.get("NAPARI_REFLAO_CONFIG", name)
    p = Path(name).expanduser()
    if p.is_absolute():
        return p if p.is_file() else None
    package = Path(__file__).resolve().parents[1]  # .../napari_reflao
    candidates = [
        Path.cwd() / p,
        package / p,  # wheels ship mm_config/ inside the package
        package.parents[1] / p,  # src layout: <checkout>/src/napari_reflao
    ]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    return None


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


def _disconnect(signal: Any, ref: weakref.WeakMethod[Any], *_: Any) -> None:
    slot = ref()
    if slot is None:  # psygnal already dropped its weak connection
        return
    try:
        signal.disconnect(slot)
    except (TypeError, ValueError, RuntimeError):  # already disconnected
        pass


def connect_core(widget: QWidget, signal: Any, slot: Any) -> None:
    """Connect a core or rig signal to a bound method of ``widget`` until it is destroyed.

    pymmcore-widgets' pattern: the widget never outlives its connections to the core.
    """
    signal.connect(slot)
    widget.destroyed.connect(functools.partial(_disconnect, signal, weakref.WeakMethod(slot)))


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
    with keeper.ours():  # napari fits the view to the first layer of an empty viewer itself
        layer = viewer.add_image(data, name=name, **kwargs)
    keeper.reveal(layer)  # a layer out of sight: fit the view to every layer
    return layer


_PHASE_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _pupil_basis(n_modes: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Zernike modes Z1..ZJ (float32, piston zeroed) on the pupil grid, and its disk mask."""
    key = (n_modes, size)
    if key not in _PHASE_GRIDS:
        from napari_reflao.optics import pupil_disk, zernike_basis

        basis = zernike_basis(n_modes, size).astype(np.float32)
        basis[0] = 0.0
        _PHASE_GRIDS[key] = (basis, pupil_disk(size))
    return _PHASE_GRIDS[key]


def phase_image(coefficients: Any, size: int = 128) -> np.ndarray:
    """Wrapped pupil phase ``[0, 2 pi)`` of Zernike coefficients (radians, Noll Z1..ZJ).

    float32 ``size x size`` on the pixel-centred pupil grid; ``NaN`` outside the pupil, which
    napari draws transparent.
    """
    c = np.asarray(coefficients, dtype=np.float32).ravel()
    basis, disk = _pupil_basis(max(c.size, 1), size)
    phi = np.mod(np.tensordot(c, basis[: c.size], axes=(0, 0)), 2 * np.pi).astype(np.float32)
    phi[~disk] = np.nan
    return phi


def wrap_path(path: object) -> str:
    """A path for a rich-text label: HTML-escaped, breakable after each separator."""
    import html

    return html.escape(str(path)).replace("/", "/\u200b").replace("\\", "\\\u200b")


def header(table: Any, horizontal: bool = True) -> Any:
    """A table's horizontal (or vertical) header (Qt types it as optional)."""
    h = table.horizontalHeader() if horizontal else table.verticalHeader()
    assert h is not None
    return h


def status_label(text: str = "") -> QLabel:
    """A word-wrapping, selectable label for status lines."""
    label = QLabel(text)
    label.setWordWrap(True)
    label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
    label.setSizePolicy(QSizePolicy.Policy.Ignored, QSizePolicy.Policy.MinimumExpanding)
    label.setFrameShape(QFrame.Shape.NoFrame)
    return label


def int_box(
    lo: int, hi: int, value: int, *, step: int = 1, suffix: str = "", off: str = "",
    tooltip: str = "", tracking: bool = True,
) -> QSpinBox:
    """An integer box on ``[lo, hi]`` showing ``value``.

    ``off``: the text shown at ``lo`` (e.g. "off" for a patience of 0); ``tracking=False``:
    ``valueChanged`` only once the typing is done (for a box that drives a device).
    """
    return _number_box(QSpinBox(), lo, hi, value, step, suffix, off, tooltip, tracking)


def float_box(
    lo: float, hi: float, value: float, *, decimals: int = 2, step: float = 1.0,
    suffix: str = "", off: str = "", tooltip: str = "", tracking: bool = True,
) -> QDoubleSpinBox:
    """A number box on ``[lo, hi]`` with ``decimals`` showing ``value`` (see :func:`int_box`)."""
    box = QDoubleSpinBox()
    box.setDecimals(decimals)  # first: the range and the value are rounded to it
    return _number_box(box, lo, hi, value, step, suffix, off, tooltip, tracking)


_Box = TypeVar("_Box", QSpinBox, QDoubleSpinBox)


def _number_box(
    box: _Box, lo: Any, hi: Any, value: Any, step: Any, suffix: str, off: str, tooltip: str,
    tracking: bool,
) -> _Box:
    box.setRange(lo, hi)
    box.setSingleStep(step)
    box.setValue(value)
    if suffix:
        box.setSuffix(suffix)
    if off:
        box.setSpecialValueText(off)
    if tooltip:
        box.setToolTip(tooltip)
    box.setKeyboardTracking(tracking)
    return box


def button(text: str, slot: Callable[[], Any], tooltip: str = "") -> QPushButton:
    """A push button that calls ``slot()`` when clicked."""
    b = QPushButton(text)
    if tooltip:
        b.setToolTip(tooltip)
    b.clicked.connect(lambda *_: slot())
    return b


def hbox(*widgets: QWidget) -> QHBoxLayout:
    """The widgets side by side."""
    layout = QHBoxLayout()
    for w in widgets:
        layout.addWidget(w)
    return layout


def form(*rows: tuple[str, QWidget | QLayout]) -> QFormLayout:
    """A form of ``(label, field)`` rows (a field is a widget or a layout)."""
    layout = QFormLayout()
    for label, field in rows:
        layout.addRow(label, field)
    return layout


def path_row(
    edit: QLineEdit, title: str, *extra: QWidget, file_filter: str | None = None,
    on_chosen: Callable[[str], None] | None = None,
) -> QHBoxLayout:
    """A path box with a "…" button that puts the choice of a folder dialog in the box.

    With ``file_filter`` (e.g. ``"Config (*.cfg);;All (*)"``) the dialog picks a file; ``extra``
    widgets follow the button; ``on_chosen(path)`` is called after a choice (not after typing).
    """

    def choose() -> None:
        if file_filter is None:
            path = QFileDialog.getExistingDirectory(edit, title, edit.text())
        else:
            path, _ = QFileDialog.getOpenFileName(edit, title, edit.text(), file_filter)
        if path:
            edit.setText(path)
            if on_chosen is not None:
                on_chosen(path)

    row = hbox(button("…", choose, "choose a file" if file_filter else "choose a folder"), *extra)
    row.insertWidget(0, edit, 1)
    return row
