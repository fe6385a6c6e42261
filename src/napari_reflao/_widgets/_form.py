"""magicgui forms: parameters from :mod:`napari_reflao._forms`, device properties, buttons.

A :class:`Form` is a magicgui ``FunctionGui`` of the parameters' signature, without a call
button (the widget's buttons read :meth:`Form.values`). ``persist=True`` (napari's convention)
remembers the values in magicgui's user cache folder -- as JSON, written at once and atomically,
rather than magicgui's pickle written from a timer thread; :meth:`Form.reset` goes back to the
defaults. A remembered file that cannot be read is set aside as ``<name>.bad`` (the form starts
with its defaults and a warning names the file).
"""

from __future__ import annotations

import contextlib
import inspect
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from magicgui.widgets import (
    CheckBox,
    ComboBox,
    Container,
    FloatSpinBox,
    FunctionGui,
    ProgressBar,
    PushButton,
    SpinBox,
)

from napari_reflao._forms import SET_AFTER
from napari_reflao._util import atomic_write_text, read_json

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

    from magicgui.widgets.bases import ValueWidget, Widget

    from napari_reflao._forms import Param

_MAX_SETTINGS_BYTES = 1 << 20  # a form's remembered values are a few hundred bytes

__all__ = [
    "Form", "align_labels", "busy_progress", "button", "from_property", "progress_bar",
    "property_widget", "reset_progress", "row", "set_progress", "to_property",
]


def _signature_function(params: Iterable[Param], key: str) -> Callable[..., dict[str, Any]]:
    """A function whose signature is the parameters' (magicgui builds the form from it)."""

    def form(**values: Any) -> dict[str, Any]:
        return values

    form.__signature__ = inspect.Signature([  # type: ignore[attr-defined]
        inspect.Parameter(p.name, inspect.Parameter.KEYWORD_ONLY, default=p.gui_default,
                          annotation=p.annotation)
        for p in params
    ])
    form.__module__ = "napari_reflao._widgets"
    form.__name__ = form.__qualname__ = key  # the file its values are remembered in
    return form


class Form(FunctionGui[..., dict[str, Any]]):
    """A magicgui form of ``params`` (:class:`~napari_reflao._forms.Param` s), in order.

    With ``persist`` the values are remembered in ``napari_reflao._widgets.<key>.json``.
    """

    def __init__(self, params: Iterable[Param], key: str, *, persist: bool = True) -> None:
        params = list(params)
        self.params = {p.name: p for p in params}
        """The parameters, by name."""
        super().__init__(
            _signature_function(params, key), call_button=False, persist=persist,
            param_options={p.name: p.options() for p in params}, name=key,
        )
        self.margins = (0, 0, 0, 0)
        for p in params:
            for option in SET_AFTER:
                if option in p.widget:
                    setattr(self[p.name], option, p.widget[option])
            native = self[p.name].native
            if p.off is not None and hasattr(native, "setSpecialValueText"):
                native.setSpecialValueText("off")  # the lowest value of the box

    def values(self) -> dict[str, Any]:
        """The values as a script passes them: ``None`` for an option off or an empty path."""
        out = {}
        for name, p in self.params.items():
            if p.annotation is Path:
                out[name] = Path(self.text(name)).expanduser() if self.text(name) else None
            else:
                out[name] = p.to_api(self[name].value)
        return out

    def text(self, name: str) -> str:
        """A field's text: for a path, as typed (magicgui reads an empty one as ``.``)."""
        w = self[name]
        line = getattr(w, "line_edit", None)
        return str(line.value if line is not None else w.value).strip()

    def set(self, name: str, value: Any) -> None:
        """Show ``value`` in a field (a path as given, without making it absolute)."""
        w = self[name]
        line = getattr(w, "line_edit", None)
        if line is not None:
            line.value = "" if value is None else str(value)
        else:
            w.value = value

    def reset(self) -> None:
        """Every value back to its default (and remembered so)."""
        with self.changed.blocked():
            for name, p in self.params.items():
                self.set(name, p.gui_default)
        self.changed.emit(self)

    # ------------------------------------------------------------------ remembered values
    @property
    def _json_path(self) -> Path:
        path: Path = self._dump_path
        return path.with_name(path.name + ".json")

    def _dump(self, path: str | Path | None = None) -> None:
        data = {n: self.text(n) if isinstance(self[n].value, Path) else self[n].value
                for n in self.params}
        data = {n: v for n, v in data.items() if isinstance(v, (bool, int, float, str, type(None)))}
        target = Path(path) if path is not None else self._json_path
        with contextlib.suppress(OSError):  # a read-only cache folder: nothing remembered
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(target, json.dumps(data))  # never a torn file for the next session

    def _load(self, path: str | Path | None = None, quiet: bool = False) -> None:
        """Show the remembered values (``quiet``: as the form is built, never raising).

        A file that is not the JSON object :meth:`_dump` writes (cut short, edited, nested
        without end) is ignored: the form keeps its defaults, the file is kept aside as
        ``<name>.bad`` (nothing is lost) and a warning names it, once.
        """
        source = Path(path) if path is not None else self._json_path
        try:
            data = read_json(source, what="remembered settings", max_bytes=_MAX_SETTINGS_BYTES)
            if not isinstance(data, dict):
                raise ValueError(f"remembered settings {source}: not a JSON object")
        except FileNotFoundError:
            if not quiet:
                raise
            return
        except (OSError, ValueError) as exc:
            if not quiet:
                raise
            self._set_aside(source, exc)
            return
        for name, value in data.items():
            p = self.params.get(name)  # a parameter, or a choice, may no longer be there
            if p is not None and (p.values is None or value in p.values):
                with contextlib.suppress(ValueError, TypeError, OverflowError):
                    self.set(name, value)

    @staticmethod
    def _set_aside(source: Path, exc: Exception) -> None:
        """Keep a bad settings file as ``<name>.bad`` and say once that it was ignored."""
        from napari.utils.notifications import show_warning

        kept = source.with_name(source.name + ".bad")
        try:
            os.replace(source, kept)
            where = f"the file is kept as {kept}"
        except OSError:  # a read-only cache folder: it stays where it is
            where = "the file is left as it is"
        reason = str(exc) if isinstance(exc, ValueError) else f"{source}: {exc}"
        show_warning(f"{reason}; the form starts with its defaults ({where})")


def align_labels(container: Container[Any]) -> None:
    """Line up the fields of a labelled Container (and those inside it) in the labels' font.

    magicgui measures the labels in the application's default font, not the window style's:
    longer labels then push their fields out of line.
    """
    rows = [r for r in (w._labeled_widget() for w in container) if r is not None]
    for r in rows:
        r._label_widget.native.ensurePolished()
    if rows and container.labels:
        width = max(r._label_widget.native.sizeHint().width() for r in rows)
        for r in rows:
            r.label_width = width
    for w in container:
        if isinstance(w, Container):
            align_labels(w)


def progress_bar(text: str = "%v / %m") -> ProgressBar:
    """A magicgui progress bar that reads ``text`` (Qt's ``%v``: value, ``%m``: maximum).

    Blank until :func:`set_progress` first moves it (an idle bar reading "0%" says nothing),
    and again after :func:`reset_progress`.
    """
    bar = ProgressBar(value=0, min=0, max=1)
    bar.native.setProperty("reflao_format", text)
    bar.native.setFormat("")
    return bar


def set_progress(bar: ProgressBar, done: int, total: int | None = None) -> None:
    """Move a progress bar to ``done`` (of ``total``, when given; counts of the task's steps).

    A blank (idle) bar takes its :func:`progress_bar` text again; a text set on a moving bar
    (``"%v / %m updates"``) is kept.
    """
    if total is not None:
        bar.max = max(int(total), 1)
    text = bar.native.property("reflao_format")
    if text is not None and not bar.native.format():
        bar.native.setFormat(text)
    bar.value = min(int(done), bar.max)


def busy_progress(bar: ProgressBar, text: str = "") -> None:
    """A progress bar that moves without saying how far (the total is not known yet)."""
    bar.native.setFormat(text)
    bar.native.setRange(0, 0)


def reset_progress(bar: ProgressBar) -> None:
    """A progress bar back to idle: empty and blank."""
    bar.native.setRange(0, 1)
    bar.value = 0
    bar.native.setFormat("")


def button(text: str, slot: Callable[[], Any], tooltip: str = "") -> PushButton:
    """A magicgui push button that calls ``slot()`` when clicked."""
    b = PushButton(text=text, tooltip=tooltip or None)
    b.changed.connect(lambda *_: slot())
    return b


def row(*widgets: Widget) -> Container[Widget]:
    """The widgets side by side, without labels or margins."""
    c = Container(widgets=list(widgets), layout="horizontal", labels=False)
    c.margins = (0, 0, 0, 0)
    return c


def from_property(widget: ValueWidget[Any], text: Any) -> Any:
    """A device property's value (its text) as :func:`property_widget`'s widget shows it."""
    current = widget.value
    if isinstance(current, bool):
        return str(text) == "On"
    return type(current)(float(text)) if isinstance(current, (int, float)) else str(text)


def to_property(value: Any) -> Any:
    """A :func:`property_widget` value as the device takes it (a check box: ``On`` / ``Off``)."""
    return ("On" if value else "Off") if isinstance(value, bool) else value


def property_widget(core: Any, device: str, prop: str, label: str) -> ValueWidget[Any]:
    """A magicgui widget for a device property: its type, allowed values and limits.

    The device is the one source: a property with allowed values is a combo box (``On`` /
    ``Off`` a check box), a numeric one a spin box on the property's limits. The widget shows
    the property's value (:func:`from_property`, :func:`to_property`).
    """
    value = core.getProperty(device, prop)
    allowed = list(core.getAllowedPropertyValues(device, prop))
    if sorted(allowed) == ["Off", "On"]:
        return CheckBox(value=str(value) == "On", text=label, name=prop)
    if allowed:
        return ComboBox(value=str(value), choices=allowed, label=label, name=prop)
    lo, hi = -1e9, 1e9
    if core.hasPropertyLimits(device, prop):
        lo, hi = core.getPropertyLowerLimit(device, prop), core.getPropertyUpperLimit(device, prop)
    w: SpinBox | FloatSpinBox
    if core.getPropertyType(device, prop).name == "Integer":
        w = SpinBox(value=int(float(value)), min=int(lo), max=min(int(hi), 2**31 - 1),
                    label=label, name=prop)
    else:
        w = FloatSpinBox(value=float(value), min=float(lo), max=float(hi), label=label,
                         step=0.05 if hi - lo <= 10 else 1.0, name=prop)
        w.native.setDecimals(3)
    w.native.setKeyboardTracking(False)  # a device is set once the typing is done
    return w
