"""Microscope: choose and load a config, see the devices, set the simulated sample."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from magicgui.widgets import Container, Label
from qtpy.QtWidgets import QTableWidgetItem

from napari_reflao._forms import Param
from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import gui_slot, status_label, table, wrap_path
from napari_reflao._widgets._form import align_labels, from_property, property_widget, to_property
from napari_reflao._widgets._micromanager import show_in_config_boxes
from napari_reflao._widgets._tasks import show_failure
from napari_reflao.devices import DEFAULT_CONFIG, find_config

if TYPE_CHECKING:
    from collections.abc import Callable

    from magicgui.widgets.bases import ValueWidget, Widget

__all__ = ["MicroscopeWidget"]

# the bench properties the sample form shows (the bench gives their types and limits)
SAMPLE_PROPERTIES = {
    "Reflector": "Reflector", "AberrationScale": "Aberration scale",
    "AberrationSeed": "Aberration seed", "LayerDistance_um": "Layer distance (µm)",
    "MirrorZ_um": "Reflector z (µm)", "SymmetryBreaking": "Symmetry breaking",
    "Noise": "Camera noise",
}


class MicroscopeWidget(ReflaoWidget):
    """Load a Micro-Manager config (default the simulated rig) and show what it holds.

    The config is validated first (``file:line: problem`` errors), then loaded into the core
    on a worker thread; the device table and the summary follow ``systemConfigurationLoaded``,
    also when someone else (napari-micromanager) loads a config into the same core. With the
    simulated bench, the sample (reflector, aberration strength and seed, layer distance,
    reflector position, symmetry breaking, noise) is edited here through its properties.

    Its own option ``config`` (a keyword after ``mmcore``) is the config shown in the box at
    first (default: the simulated rig's, :func:`napari_reflao.devices.find_config`).
    """

    def _build(self, config: str | Path | None = None) -> None:
        found = str(find_config(str(config or DEFAULT_CONFIG)) or config or DEFAULT_CONFIG)
        self.params = self.form([Param(
            "config", Path, found, label="Config", widget={"mode": "r", "filter": "*.cfg"},
            help=f"Micro-Manager config file; the default is the all-simulated rig "
                 f"({DEFAULT_CONFIG}, looked up in the working directory and the package)")],
            "microscope")
        if config is not None:  # the caller's choice wins over the remembered one
            self.params.set("config", found)
        self.add(self.params)
        self.load_button, _ = self.buttons(("Load", self.load), reset=True)
        self.status = status_label()
        self.devices = table(["Label", "Type", "Device", "State"], stretch=2)
        self.devices.setMinimumHeight(150)
        self.sample_title = Label(value="<b>Sample (simulated bench)</b>")
        self.sample: Container[Widget] = Container(labels=True)
        """The bench's sample properties (:data:`SAMPLE_PROPERTIES`), rebuilt per config."""
        self.sample.margins = (0, 0, 0, 0)
        self._sample_controls: dict[str, ValueWidget[Any]] = {}
        self.add(self.status, self.devices, self.sample_title, self.sample)
        self.gui.native.layout().addStretch(1)

        self.connect_signal(self.rig.microscope_changed, self._refresh)
        self.connect_signal(self.core.events.propertyChanged, self._on_property)
        self._refresh()

    # ------------------------------------------------------------------ actions
    def load(self, path: str | Path | None = None) -> None:
        """Load ``path`` (default: the path in the box) on a worker thread."""
        if isinstance(path, (str, Path)):
            self.params.set("config", path)
        text = self.params.text("config")
        cfg = find_config(text) or Path(text).expanduser()
        self.status.setText(f"loading {wrap_path(cfg)} …")
        rig = self.rig

        def body(task: Any) -> Any:
            return rig.load_config(cfg)

        self.runner.start(
            f"Loading config {cfg.name}", body,
            on_done=lambda scope: self._loaded(cfg),
            on_error=self._load_failed,
        )

    def _loaded(self, cfg: Path) -> None:
        self._refresh()
        show_in_config_boxes(self.core, self.core.systemConfigurationFile() or cfg)

    def _load_failed(self, exc: BaseException) -> None:
        self.status.setText(f"<b>not loaded</b>: {wrap_path(exc)}")
        show_failure("Loading the config", exc)
        self._refresh()

    def _on_busy(self, busy: bool) -> None:
        self.load_button.enabled = not busy

    # ------------------------------------------------------------------ display
    @gui_slot
    def _refresh(self) -> None:
        core = self.core
        labels = [d for d in core.getLoadedDevices() if d != "Core"]
        self.devices.setRowCount(len(labels))
        for r, label in enumerate(labels):
            try:
                kind = core.getDeviceType(label).name.removesuffix("Device")
                device = core.getDeviceName(label)
                library = core.getDeviceLibrary(label)
                state = "ok"
                if hasattr(core, "getDeviceInitializationState"):
                    name = core.getDeviceInitializationState(label).name
                    state = {"InitializedSuccessfully": "ok",
                             "InitializationFailed": "failed"}.get(name, name)
            except Exception as e:  # a device that cannot answer still gets a row
                kind, device, library, state = "?", "?", "?", f"error: {e}"
            for c, text in enumerate((label, kind, device, state)):
                item = QTableWidgetItem(str(text))
                item.setToolTip(f"{label}: {library} : {device} ({state})")
                self.devices.setItem(r, c, item)
        scope = self.rig.microscope
        if scope is None:
            if self.runner.is_busy:
                return
            if not self.status.text().startswith("<b>not loaded"):
                self.status.setText(f"<b>no microscope</b>: {wrap_path(self.rig.problem)}")
        else:
            p, m, _ = scope.stack_shape
            cams = ", ".join(scope.cameras) + (" (multi-channel)" if scope.multi_channel else "")
            w, h = core.getSLMWidth(scope.slm), core.getSLMHeight(scope.slm)
            # the core's record: also a config loaded elsewhere (napari-micromanager, a script)
            loaded = core.systemConfigurationFile() or self.rig.config_path
            if loaded and not self.runner.is_busy:
                self.params.set("config", loaded)
            cfg = Path(loaded).name if loaded else "(config file unknown)"
            self.status.setText(
                f"<b>{cfg}</b><br>SLM <b>{scope.slm}</b> {w} \u00d7 {h} px (left: excitation, "
                f"right: detection)<br>cameras <b>{cams}</b>: stack {p} \u00d7 {m} \u00d7 {m} px"
                + (f"<br>simulated bench <b>{scope.bench}</b>" if scope.bench else "")
            )
        self._build_sample_controls()

    def _build_sample_controls(self) -> None:
        scope = self.rig.microscope
        bench = scope.bench if scope is not None else None
        self.sample.clear()
        self._sample_controls.clear()
        self.sample_title.visible = self.sample.visible = bench is not None
        if bench is None:
            return
        core = self.core
        for prop, text in SAMPLE_PROPERTIES.items():
            if core.hasProperty(bench, prop):
                w = property_widget(core, bench, prop, text)
                self.bind(w, f"Setting {bench}.{prop}",
                          cast("Callable[[Any], Any]",
                               lambda v, p=prop: core.setProperty(bench, p, to_property(v))),
                          cast("Callable[[], Any]",
                               lambda w=w, p=prop: from_property(w, core.getProperty(bench, p))))
                self._sample_controls[prop] = w
                self.sample.append(w)
        align_labels(self.sample)

    @gui_slot
    def _on_property(self, device: str, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is not None and device == scope.bench and prop in self._sample_controls:
            w = self._sample_controls[prop]
            self.show_value(w, from_property(w, value))
