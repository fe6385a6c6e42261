"""The Correction widget's model: a shipped one from a list, or a folder from a dialog."""

from __future__ import annotations

import shutil

from napari_reflao._widgets import CorrectionWidget
from napari_reflao._widgets._models import OTHER_FOLDER
from napari_reflao.network.spec import DEFAULT_MODELS, SHIPPED_MODELS


def test_the_shipped_models_are_listed_and_one_is_chosen_by_name(core, qtbot):
    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    values = list(w.model_choice.choices)
    assert values == [*SHIPPED_MODELS, OTHER_FOLDER]
    assert not w.params.model.visible  # nothing to type a typo into
    assert w.model_choice.value == DEFAULT_MODELS["mirror"] == w.params.model.value
    w.model_choice.value = "network2-range"
    assert w.params.model.value == "network2-range"
    w.model_choice.value = "network3"  # a guide-star network in mirror mode: said at once
    assert w.params.model.value == "network3"
    assert "Warning" in w.status.text() and "guide-star" in w.status.text()


def test_other_folder_opens_a_dialog_and_the_folder_becomes_the_model(
        core, tiny_models, qtbot, monkeypatch, tmp_path):
    asked = []

    def dialog(parent, start):
        asked.append(start)
        return str(tiny_models["network2"])

    monkeypatch.setattr("napari_reflao._widgets._models.choose_folder", dialog)
    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    w.model_choice.value = OTHER_FOLDER
    assert len(asked) == 1
    assert w.params.model.value == str(tiny_models["network2"])
    assert w.model_choice.value == str(tiny_models["network2"])  # listed, and shown
    assert "Warning" not in w.status.text()

    # a guide-star network picked in mirror mode: taken, with the warning
    monkeypatch.setattr("napari_reflao._widgets._models.choose_folder",
                        lambda parent, start: str(tiny_models["network3"]))
    w.model_choice.value = OTHER_FOLDER
    assert w.params.model.value == str(tiny_models["network3"])
    assert "Warning" in w.status.text() and "network3" in w.status.text()

    # a folder without a model: refused, the model stays
    empty = tmp_path / "not-a-model"
    empty.mkdir()
    monkeypatch.setattr("napari_reflao._widgets._models.choose_folder",
                        lambda parent, start: str(empty))
    w.model_choice.value = OTHER_FOLDER
    assert w.params.model.value == str(tiny_models["network3"])
    assert w.model_choice.value == str(tiny_models["network3"])
    assert "not a model folder" in w.status.text()

    # cancelled: nothing changes
    monkeypatch.setattr("napari_reflao._widgets._models.choose_folder", lambda parent, start: "")
    w.model_choice.value = OTHER_FOLDER
    assert w.params.model.value == str(tiny_models["network3"])
    assert w.model_choice.value == str(tiny_models["network3"])


def test_a_model_set_by_a_script_shows_in_the_list(core, tiny_models, qtbot, tmp_path):
    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    copy = tmp_path / "mine"
    shutil.copytree(tiny_models["network2"], copy)
    w.params.model.value = str(copy)  # a script, or the Training widget
    assert w.model_choice.value == str(copy)
    assert str(copy) in w.model_choice.choices


def test_a_shipped_models_folder_shows_as_its_name(core, qtbot):
    from importlib import resources
    from pathlib import Path

    w = CorrectionWidget(mmcore=core)
    qtbot.addWidget(w)
    folder = Path(str(resources.files("napari_reflao"))) / "models" / "network3"
    w.params.model.value = str(folder)
    assert w.model_choice.value == "network3"
    assert str(folder) not in w.model_choice.choices  # not listed twice
