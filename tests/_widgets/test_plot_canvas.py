"""The widgets' plots: a repaint that runs while Qt deletes the canvas prints no traceback."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao._widgets._plots import BarCanvas


def test_a_repaint_of_a_canvas_qt_deleted_is_skipped_and_other_errors_still_raise(
        qtbot, monkeypatch):
    canvas = BarCanvas()
    qtbot.addWidget(canvas)
    canvas.show_coefficients({"excitation": np.linspace(0, 1, 8)})
    qtbot.waitUntil(lambda: not canvas._draw_pending)  # its queued repaint done before patching

    def gone(self):
        raise RuntimeError("wrapped C/C++ object of type BarCanvas has been deleted")

    monkeypatch.setattr(type(canvas).__mro__[2], "update", gone)  # FigureCanvasQTAgg's Qt base
    canvas.draw()  # the repaint request of a deleted widget: nothing to paint, no error

    def broken(self):
        raise RuntimeError("something else")

    monkeypatch.setattr(type(canvas).__mro__[2], "update", broken)
    with pytest.raises(RuntimeError, match="something else"):
        canvas.draw()
