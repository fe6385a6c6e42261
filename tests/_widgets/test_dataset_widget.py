from __future__ import annotations

import numpy as np

from napari_reflao._widgets import DatasetWidget
from napari_reflao.datasets import open_store


def _form(w, path, n, backend="devices", kind="coupled"):
    w.params.kind.value = kind
    w.params.n_samples.value = n
    w.params.chunk_size.value = 2
    w.params.backend.value = backend
    w.params.path.value = path


def test_a_tiny_dataset_is_acquired_on_the_simulated_rig(sim_core, qtbot, tmp_path, wait_idle,
                                                         errors):
    w = DatasetWidget(mmcore=sim_core)
    qtbot.addWidget(w)
    exc = np.zeros(28)
    exc[4] = 0.5
    w.rig.display(exc, None)
    _form(w, tmp_path / "d.zarr", 4)
    with qtbot.waitSignal(w.rig.dataset_ready, timeout=30_000):
        w.generate()
    wait_idle(w)
    store = open_store(tmp_path / "d.zarr")
    assert len(store) == 4 and store.is_complete and store.kind == "coupled"
    assert store.attrs["backend"] == "devices" and store.attrs["config_sha256"]
    assert w.progress.value == 4 and "4 / 4 samples" in w.status.text()
    np.testing.assert_allclose(w.rig.exc_rad, exc)  # the SLM shows what it showed before
    assert not errors


def test_a_cancelled_dataset_resumes_to_completion(core, qtbot, tmp_path, wait_idle):
    w = DatasetWidget(mmcore=core)  # direct simulation needs no microscope
    qtbot.addWidget(w)
    _form(w, tmp_path / "d.zarr", 40, backend="direct", kind="independent")
    w.generate()
    qtbot.waitUntil(lambda: w.progress.value >= 2, timeout=30_000)
    w.cancel_button.clicked.emit(True)
    wait_idle(w)
    kept = len(open_store(tmp_path / "d.zarr"))
    assert 2 <= kept < 40 and "Resume" in w.status.text()
    w.params.n_samples.value = 6  # fewer than the store's 40: resume finishes the store
    w.resume_button.clicked.emit(True)
    wait_idle(w)
    store = open_store(tmp_path / "d.zarr")
    assert store.is_complete and len(store) == 40 == w.params.n_samples.value
    assert store.attrs["history"][-1]["event"] == "resumed"


def test_an_existing_store_is_not_overwritten_silently(core, qtbot, tmp_path, wait_idle, errors):
    w = DatasetWidget(mmcore=core)
    qtbot.addWidget(w)
    _form(w, tmp_path / "d.zarr", 2, backend="direct")
    w.generate()
    wait_idle(w)
    w.generate()
    wait_idle(w)
    assert errors and "exists" in errors[-1]


def test_an_existing_store_is_explained_with_the_widgets_own_controls(core, qtbot, tmp_path,
                                                                      wait_idle, errors):
    w = DatasetWidget(mmcore=core)
    qtbot.addWidget(w)
    _form(w, tmp_path / "d.zarr", 4, backend="direct")
    w.generate()
    wait_idle(w)
    assert not errors
    w.generate()  # again, overwrite not ticked
    wait_idle(w)
    assert len(errors) == 1
    assert "tick 'overwrite an existing store'" in errors[0]  # the checkbox, as it reads
    assert "press Resume" in errors[0]
    assert "overwrite=True" not in errors[0] and "--overwrite" not in errors[0]
    assert "not generated" in w.status.text()


def test_resume_says_why_it_raised_a_lowered_sample_count(core, qtbot, tmp_path, wait_idle):
    w = DatasetWidget(mmcore=core)
    qtbot.addWidget(w)
    _form(w, tmp_path / "d.zarr", 4, backend="direct")
    w.generate()
    wait_idle(w)
    w.params.n_samples.value = 2
    w.generate(resume=True)
    assert "raised from 2 to the 4" in w.status.text() and "does not shrink" in w.status.text()
    wait_idle(w)
    assert len(open_store(tmp_path / "d.zarr")) == 4
