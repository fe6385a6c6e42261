"""Microscope: choose and load a config, see the devices, set the simulated sample."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

from qtpy.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QGroupBox,
    QHeaderView,
    QLineEdit,
    QSpinBox,
    QTableWidget,
    QTableWidgetItem,
    QWidget,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    DEFAULT_CONFIG,
    button,
    find_config,
    float_box,
    gui_slot,
    header,
    int_box,
    path_row,
    status_label,
    wrap_path,
)
from napari_reflao._widgets._micromanager import show_in_config_boxes
from napari_reflao._widgets._tasks import show_failure

__all__ = ["MicroscopeWidget"]

# bench property -> (label, kind); kind: "choice", "float", "int", "flag"
_SAMPLE_PROPERTIES: dict[str, tuple[str, str]] = {
    "Reflector": ("Reflector", "choice"),
    "AberrationScale": ("Aberration scale", "float"),
    "AberrationSeed": ("Aberration seed", "int"),
    "LayerDistance_um": ("Layer distance (µm)", "float"),
    "MirrorZ_um": ("Reflector z (µm)", "float"),
    "SymmetryBreaking": ("Symmetry breaking", "choice"),
    "Noise": ("Camera noise", "flag"),
}


class MicroscopeWidget(ReflaoWidget):
    """Load a Micro-Manager config (default the simulated rig) and show what it holds.

    The config is validated first (``file:line: problem`` errors), then loaded into the core
    on a worker thread; the device table and the summary follow ``systemConfigurationLoaded``,
    also when someone else (napari-micromanager) loads a config into the same core. With the
    simulated bench, the sample (reflector, aberration strength and seed, layer distance,
    reflector position, symmetry breaking, noise) is edited here through its properties.

    Its own option ``config`` (a keyword after ``mmcore``) is the config shown in the box at
    first (default: the simulated rig's, :func:`~napari_reflao._widgets._common.find_config`).
    """

    def _build(self, config: str | Path | None = None) -> None:
        found = find_config(str(config)) if config is not None else find_config()
        self.config_edit = QLineEdit(str(found or config or DEFAULT_CONFIG))
        self.config_edit.setToolTip(
            "Micro-Manager config file; the default is the all-simulated rig "
            f"({DEFAULT_CONFIG}, looked up in the working directory and the package)"
        )
        self.load_button = button("Load", self.load)
        cfg_box = QGroupBox("Configuration")
        cfg_box.setLayout(path_row(self.config_edit, "Micro-Manager config", self.load_button,
                                   file_filter="Config (*.cfg);;All (*)"))

        self.status = status_label()
        self.devices = QTableWidget(0, 4)
        self.devices.setHorizontalHeaderLabels(["Label", "Type", "Device", "State"])
        header(self.devices, horizontal=False).setVisible(False)
        columns = header(self.devices)
        columns.setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        columns.setSectionResizeMode(2, QHeaderView.ResizeMode.Stretch)
        self.devices.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.devices.setMinimumHeight(150)

        self.sample_box = QGroupBox("Sample (simulated bench)")
        self._sample_form = QFormLayout(self.sample_box)
        self._sample_controls: dict[str, QWidget] = {}

        lay = self.box
        lay.addWidget(cfg_box)
        lay.addWidget(self.status)
        lay.addWidget(self.devices)
        lay.addWidget(self.sample_box)
        lay.addStretch(1)

        self.connect_signal(self.rig.microscope_changed, self._refresh)
        self.connect_signal(self.core.events.propertyChanged, self._on_property)
        self._refresh()

    # ------------------------------------------------------------------ actions
    def load(self, path: str | Path | None = None) -> None:
        """Load ``path`` (default: the path in the box) on a worker thread."""
        if isinstance(path, (str, Path)):
            self.config_edit.setText(str(path))
        text = self.config_edit.text().strip()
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
        self.load_button.setEnabled(not busy)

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
                self.config_edit.setText(str(loaded))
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
        form = self._sample_form
        while form.rowCount():
            form.removeRow(0)
        self._sample_controls.clear()
        self.sample_box.setVisible(bench is not None)
        if bench is None:
            return
        core = self.core
        for prop, (text, kind) in _SAMPLE_PROPERTIES.items():
            if not core.hasProperty(bench, prop):
                continue
            value = core.getProperty(bench, prop)
            w: QWidget
            if kind == "choice":
                w = QComboBox()
                w.addItems(list(core.getAllowedPropertyValues(bench, prop)))
                w.setCurrentText(str(value))
                w.currentTextChanged.connect(lambda v, p=prop: self._set_bench(p, v))
            elif kind == "flag":
                w = QCheckBox()
                w.setChecked(str(value) == "On")
                w.toggled.connect(lambda on, p=prop: self._set_bench(p, "On" if on else "Off"))
            else:
                lo = core.getPropertyLowerLimit(bench, prop)
                hi = core.getPropertyUpperLimit(bench, prop)
                spin: QDoubleSpinBox | QSpinBox
                if kind == "float":
                    step = 0.05 if prop == "AberrationScale" else 1.0
                    spin = float_box(float(lo), float(hi), float(value), decimals=3, step=step,
                                     tracking=False)
                else:
                    spin = int_box(int(lo), min(int(hi), 2**31 - 1), int(float(value)),
                                   tracking=False)
                spin.valueChanged.connect(lambda v, p=prop: self._set_bench(p, v))
                w = spin
            self._sample_controls[prop] = w
            form.addRow(text, w)

    def _set_bench(self, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        bench = scope.bench if scope is not None else None
        if bench is None:
            return
        self.on_devices(
            f"Setting {bench}.{prop} = {value!r}",
            lambda: self.core.setProperty(bench, prop, value),
            lambda: self._on_property(bench, prop, self.core.getProperty(bench, prop)),
        )

    @gui_slot
    def _on_property(self, device: str, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is None or device != scope.bench or prop not in self._sample_controls:
            return
        w = self._sample_controls[prop]
        w.blockSignals(True)
        with contextlib.suppress(ValueError):
            if isinstance(w, QComboBox):
                w.setCurrentText(str(value))
            elif isinstance(w, QCheckBox):
                w.setChecked(str(value) == "On")
            elif isinstance(w, QDoubleSpinBox):
                w.setValue(float(value))
            elif isinstance(w, QSpinBox):
                w.setValue(int(float(value)))
        w.blockSignals(False)
