"""GUI test fixtures: a fresh simulated rig per test, offline icons, captured notifications,
remembered form values kept apart per test."""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from collections.abc import Iterator

ROOT = Path(__file__).resolve().parents[2]
SIM_CFG = ROOT / "mm_config" / "reflao_sim.cfg"


@pytest.fixture
def widget_classes() -> tuple[type, ...]:
    """Every dock widget of the plugin, in the manifest's order."""
    from napari_reflao._widgets import (
        CalibrationWidget,
        CorrectionWidget,
        DatasetWidget,
        FocusStackWidget,
        MicroscopeWidget,
        SLMWidget,
        TrainingWidget,
    )

    return (MicroscopeWidget, FocusStackWidget, SLMWidget, DatasetWidget, TrainingWidget,
            CorrectionWidget, CalibrationWidget)


@pytest.fixture(autouse=True)
def _offline_icons(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """superqt's icon lookups (pyconify) go to the network; serve a local SVG instead."""
    svg_dir = tmp_path / "icons"
    svg_dir.mkdir()
    counter = 0

    def svg_path(*_key: str, color: str | None = None, **_kw: object) -> Path:
        nonlocal counter
        f = svg_dir / f"icon_{counter}.svg"
        counter += 1
        f.write_text(
            '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 24 24">'
            f'<rect width="24" height="24" fill="{color or "currentColor"}"/></svg>'
        )
        return f

    monkeypatch.setattr("superqt.iconify.svg_path", svg_path, raising=False)
    monkeypatch.setattr("pyconify.svg_path", svg_path, raising=False)


@pytest.fixture(autouse=True)
def remembered(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The folder the forms remember their values in (magicgui's user cache), one per test.

    Without it a value set in one test would be the next test's default (``persist=True``).
    """
    folder = tmp_path / "magicgui-cache"
    monkeypatch.setattr("magicgui._util.user_cache_dir", lambda *_a, **_k: folder)
    return folder


@pytest.fixture
def core(monkeypatch: pytest.MonkeyPatch, qtbot: object) -> Iterator[object]:
    """A fresh UniMMCore, installed as the global core for this test only (not loaded)."""
    from pymmcore_plus.experimental.unicore import UniMMCore

    c = UniMMCore()
    monkeypatch.setattr("pymmcore_plus.core._mmcore_plus._instance", weakref.ref(c))
    yield c
    _wait_for_workers(qtbot)  # nothing may still be snapping when the devices go
    try:
        c.waitForSystem()
    except Exception:
        pass
    c.unloadAllDevices()


@pytest.fixture
def sim_core(core: object) -> object:
    """The fresh core with the simulated rig loaded (through the rig, as the widget does)."""
    from napari_reflao.rig import rig_for

    rig_for(core).load_config(SIM_CFG)
    return core


@pytest.fixture
def errors(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Messages of the error notifications shown during the test."""
    from napari.utils.notifications import Notification, NotificationSeverity, notification_manager

    seen: list[str] = []
    original = notification_manager.dispatch

    def dispatch(notification: Notification) -> None:
        if notification.severity >= NotificationSeverity.ERROR:
            seen.append(str(notification.message))
        original(notification)

    monkeypatch.setattr(notification_manager, "dispatch", dispatch)
    return seen


@pytest.fixture
def sim_cfg() -> Path:
    return SIM_CFG


@pytest.fixture
def wait_idle(qtbot: object) -> object:
    """``wait_idle(widget)``: wait until its background task ended and its result was shown."""

    def wait(widget: object, timeout_ms: int = 30_000) -> None:
        qtbot.waitUntil(lambda: not widget.runner.is_busy, timeout=timeout_ms)

    return wait


def _wait_for_workers(qtbot: object) -> None:
    """Let every worker thread end and its last signals arrive before napari counts leaks."""
    from superqt.utils._qthreading import WorkerBase

    qtbot.waitUntil(lambda: not WorkerBase._worker_set, timeout=30_000)
    qtbot.wait(10)


@pytest.fixture
def make_viewer(make_napari_viewer: object, qtbot: object) -> Iterator[object]:
    """napari's ``make_napari_viewer``, waiting for our workers before its leak check."""
    yield make_napari_viewer
    _wait_for_workers(qtbot)


@pytest.fixture
def viewer(make_viewer: object) -> object:
    return make_viewer()


@pytest.fixture(autouse=True)
def _no_worker_left(qtbot: object) -> Iterator[None]:
    yield
    _wait_for_workers(qtbot)


@pytest.fixture(scope="session")
def tiny_stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny datasets (direct simulation): a coupled one (network2) and a detection one."""
    from napari_reflao.datasets import generate_dataset

    root = tmp_path_factory.mktemp("stores")
    out = {}
    for kind, n in (("coupled", 12), ("detection", 12)):
        out[kind] = root / f"{kind}.zarr"
        generate_dataset(out[kind], kind=kind, n_samples=n, chunk_size=4, seed=3)
    return out


TINY_ARCH = {"dense": 64}  # the paper CNN with a narrow dense layer: seconds on 2 cores


@pytest.fixture(scope="session")
def tiny_models(tiny_stores: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
                ) -> dict[str, Path]:
    """One-epoch models on the tiny stores: network2 (mirror) and network3 (guide star)."""
    from napari_reflao.training import StoreSource, TrainConfig, TrainingDone, train

    root = tmp_path_factory.mktemp("models")
    out = {}
    for preset, kind in (("network2", "coupled"), ("network3", "detection")):
        cfg = TrainConfig(preset=preset, arch_options=TINY_ARCH, epochs=1, batch_size=4,
                          patience=None)
        done = next(e for e in train(cfg, StoreSource(tiny_stores[kind]), root / preset)
                    if isinstance(e, TrainingDone))
        out[preset] = Path(done.model_path)
    return out
