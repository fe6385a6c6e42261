"""The model chooser: the shipped models by name, a folder picked with a dialog, nothing typed.

A typed name had the user guess (a typo gave "no model at networkX"); the combo lists what is
there: every shipped model (:data:`~napari_reflao.network.spec.SHIPPED_MODELS`) with the mode
it was trained for, the folders chosen or trained in this session, and *Other folder…*, which
opens a folder dialog. The form's text field stays the value (remembered, read by the
actions, set by a script or the Training widget); the combo shows it and writes it.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from magicgui.widgets import ComboBox

if TYPE_CHECKING:
    from collections.abc import Callable

    from magicgui.widgets.bases import ValueWidget

__all__ = ["OTHER_FOLDER", "ModelChooser", "choose_folder", "model_preset", "preset_mode",
           "shipped_choices"]

OTHER_FOLDER = "\x00other folder"
"""The combo value that opens the folder dialog (no model path can be this)."""
MODE_NAMES = {"mirror": "mirror", "guide_star": "guide-star"}


def model_preset(path: str | Path) -> str | None:
    """The preset (``network1`` ...) a model folder records in its ``model.json``, if any."""
    meta = Path(path) / "model.json"
    try:
        preset = json.loads(meta.read_text()).get("preset")
    except (OSError, ValueError, AttributeError):
        return None
    return preset if isinstance(preset, str) else None


def preset_mode(preset: str | None) -> str | None:
    """The mode a preset is trained for: network 1/2 mirror, network 3 guide star, else None."""
    return {"network1": "mirror", "network2": "mirror", "network3": "guide_star"}.get(
        preset or "")


def shipped_choices() -> list[tuple[str, str]]:
    """``(label, name)`` of every shipped model, the label naming the mode it is for."""
    from napari_reflao.network.spec import DEFAULT_MODELS, SHIPPED_MODELS

    out = []
    for name in SHIPPED_MODELS:
        preset = name.split("-")[0]
        mode = preset_mode(preset)
        what = "" if mode is None else MODE_NAMES[mode]
        if name.endswith("-range"):
            what += ", range of strengths"
        if name in DEFAULT_MODELS.values():
            what += ", default"
        out.append((f"{name} ({what})" if what else name, name))
    return out


def choose_folder(parent: Any, start: str) -> str:
    """A folder dialog (Qt's); ``""`` when cancelled. Tests replace this function."""
    from qtpy.QtWidgets import QFileDialog

    return str(QFileDialog.getExistingDirectory(parent, "Choose a model folder", start) or "")


def _model_folder(value: str) -> Path:
    """The folder of a shipped name or a path, found without importing torch (GUI thread).

    ``napari_reflao.network.resolve_model_path`` does the same, but its module loads torch:
    seconds of a frozen GUI the first time.
    """
    from importlib import resources

    from napari_reflao.network.spec import SHIPPED_MODELS

    p = Path(value)
    if p.exists() or value not in SHIPPED_MODELS:
        return p
    return Path(str(resources.files("napari_reflao"))) / "models" / value


def _label(path: str) -> str:
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


class ModelChooser(ComboBox):  # type: ignore[misc]
    """A combo over ``field`` (the form's text field of the model, hidden by the widget).

    Parameters
    ----------
    field
        The form's ``model`` text field: the value the actions read.
    parent
        The Qt widget the dialog belongs to.
    said
        Called with a one-line message for the status line (a folder refused or a mode that
        does not fit).
    mode
        Returns the form's mode (``"mirror"`` / ``"guide_star"``).
    """

    def __init__(self, field: ValueWidget[Any], parent: Any, said: Callable[[str], None],
                 mode: Callable[[], str]) -> None:
        self._field, self._parent, self._said, self._mode = field, parent, said, mode
        self._folders: list[str] = []
        self._syncing = False
        super().__init__(choices=self._choices, label="Model", gui_only=True,
                         tooltip="a shipped model (the mode it was trained for in brackets), "
                                 "or a model folder: Other folder… opens a folder dialog")
        from qtpy.QtWidgets import QComboBox

        box = self.native  # as narrow as the other fields: the dock is narrow
        box.setSizeAdjustPolicy(QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
        box.setMinimumContentsLength(14)
        self._follow()
        field.changed.connect(lambda *_: self._follow())
        self.changed.connect(self._picked)

    def _choices(self, _widget: Any = None) -> list[tuple[str, str]]:
        return [*shipped_choices(), *((_label(f), f) for f in self._folders),
                ("Other folder…", OTHER_FOLDER)]

    def _follow(self) -> None:
        """Show the field's value (a folder not yet listed joins the list)."""
        value = str(self._field.value).strip()
        names = [v for _, v in shipped_choices()]
        with contextlib.suppress(OSError):  # a shipped model's folder shows as its name
            here = Path(value).resolve() if value and value not in names else None
            value = next((n for n in names if here == _model_folder(n).resolve()), value)
        if value and value not in names and value not in self._folders:
            self._folders.append(value)
        self._syncing = True
        try:
            self.reset_choices()
            if value in (*names, *self._folders):
                self.value = value
        finally:
            self._syncing = False

    def _picked(self, value: str) -> None:
        if self._syncing:
            return
        if value != OTHER_FOLDER:
            self._field.value = value
            self._check(value)
            return
        current = str(self._field.value)
        start = current if Path(current).is_dir() else str(Path.cwd())
        folder = choose_folder(self._parent, start)
        if folder and not (Path(folder) / "model.json").is_file():
            self._said(f"{folder} is not a model folder (it has no model.json): kept "
                       f"{_label(current) if current else 'the model'}")
            folder = ""
        if folder:
            self._field.value = folder  # -> _follow lists and shows it
            self._check(folder)
        else:
            self._follow()  # cancelled: back to the model in use

    def _check(self, value: str) -> None:
        """The mode the chosen model was trained for, against the form's mode."""
        preset = model_preset(_model_folder(value))
        fits, mode = preset_mode(preset), self._mode()
        if fits is not None and fits != mode:
            self._said(f"<b>Warning</b>: {_label(value)} is a {preset} network, trained for "
                       f"{MODE_NAMES[fits]} stacks; the mode is {MODE_NAMES[mode]}: switch "
                       "Mode, or choose another model")
        else:
            self._said(f"model: {_label(value)}" + (f" ({preset})" if preset else ""))
