"""Microscope: choose and load a config, see the devices, set the simulated sample."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qtpy.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLineEdit,
    QPushButton,
    QSpinBox,
    QTableWidget,
    QTableWidgetItem,
    QWidget,
)

from napari_reflao._widgets._base import ReflaoWidget
from napari_reflao._widgets._common import (
    DEFAULT_CONFIG,
    find_config,
    gui_slot,
    header,
    status_label,
    wrap_path,
)

if TYPE_CHECKING:
    import napari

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
    """

    def __init__(
        self,
        napari_viewer: napari.viewer.Viewer | None = None,
        *,
        mmcore: Any = None,
        parent: QWidget | None = None,
        config: str | Path | None = None,
    ) -> None:
        super().__init__(napari_viewer, mmcore=mmcore, parent=parent)
        found = find_config(str(config)) if config is not None else find_config()
        self.config_edit = QLineEdit(str(found or config or DEFAULT_CONFIG))
        self.config_edit.setToolTip(
            "Micro-Manager config file; the default is the all-simulated rig "
            f"({DEFAULT_CONFIG}, looked up in the working directory and the package)"
        )
        browse = QPushButton("…")
        browse.setToolTip("choose a config file")
        browse.clicked.connect(self._browse)
        self.load_button = QPushButton("Load")
        self.load_button.clicked.connect(self.load)
        row = QHBoxLayout()
        row.addWidget(self.config_edit, 1)
        row.addWidget(browse)
        row.addWidget(self.load_button)
        cfg_box = QGroupBox("Configuration")
        cfg_box.setLayout(row)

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
    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self, "Micro-Manager config", self.config_edit.text(), "Config (*.cfg);;All (*)"
        )
        if path:
            self.config_edit.setText(path)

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
            on_done=lambda scope: self._refresh(),
            on_error=self._load_failed,
        )

    def _load_failed(self, exc: BaseException) -> None:
        from napari.utils.notifications import show_error

        from napari_reflao._widgets._tasks import describe_error

        self.status.setText(f"<b>not loaded</b>: {wrap_path(exc)}")
        show_error(f"Loading the config failed: {describe_error(exc)}")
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
            cfg = Path(self.rig.config_path).name if self.rig.config_path else "(loaded elsewhere)"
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
                    spin = QDoubleSpinBox()
                    spin.setDecimals(3)
                    spin.setSingleStep(0.05 if prop == "AberrationScale" else 1.0)
                    spin.setRange(float(lo), float(hi))
                    spin.setValue(float(value))
                else:
                    spin = QSpinBox()
                    spin.setRange(int(lo), min(int(hi), 2**31 - 1))
                    spin.setValue(int(float(value)))
                spin.setKeyboardTracking(False)
                spin.valueChanged.connect(lambda v, p=prop: self._set_bench(p, v))
                w = spin
            self._sample_controls[prop] = w
            form.addRow(text, w)

    def _set_bench(self, prop: str, value: Any) -> None:
        scope = self.rig.microscope
        if scope is None or scope.bench is None:
            return
        try:
            with self.rig.lock:
                self.core.setProperty(scope.bench, prop, value)
        except Exception as e:
            from napari.utils.notifications import show_error

            from napari_reflao._widgets._tasks import describe_error

            show_error(f"Setting {scope.bench}.{prop} = {value!r} failed: {describe_error(e)}")
            self._on_property(scope.bench, prop, self.core.getProperty(scope.bench, prop))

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
