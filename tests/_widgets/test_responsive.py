"""The event loop keeps turning while the widgets work: the first Predict loads torch and the
model on a worker thread, and its result is shown a layer or two per event-loop turn."""

from __future__ import annotations

from qtpy.QtCore import QTimer

from napari_reflao._widgets import CorrectionWidget
from napari_reflao._widgets._correction import FOCUS_LAYERS, PREDICTION_LAYERS


def test_the_first_prediction_leaves_the_event_loop_turning(viewer, sim_core, qtbot, wait_idle,
                                                            errors):
    w = CorrectionWidget(viewer, mmcore=sim_core)  # the shipped network2, not loaded yet
    viewer.window.add_dock_widget(w)
    assert w._corrector is None
    turns = [0]  # a zero-interval timer fires once per pass of the event loop
    ticker = QTimer()
    ticker.setInterval(0)
    ticker.timeout.connect(lambda: turns.__setitem__(0, turns[0] + 1))
    inserted: list[tuple[str, int]] = []
    viewer.layers.events.inserted.connect(
        lambda e: inserted.append((e.value.name, turns[0])))
    ticker.start()
    w.predict_button.clicked.emit(True)
    at_click = turns[0]
    wait_idle(w, 120_000)
    ticker.stop()
    assert not errors
    assert w._corrector is not None  # the model was loaded by this Predict
    names = [n for n, _ in inserted]
    for name in (*PREDICTION_LAYERS, FOCUS_LAYERS[0], "focus stack: at focus"):
        assert name in names
    counts = [t for _, t in inserted]
    # the event loop turned while the model loaded and the network ran (the worker) ...
    assert counts[0] > at_click + 10
    # ... and between the layers of the result: never all of them in one pass
    assert counts == sorted(counts)
    assert len(set(counts)) >= 5, inserted
