"""The rig (napari_reflao.rig): the widgets' shared, Qt-free state keeps no SLM state of its own."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from napari_reflao.rig import DevicesBusyError, LockedAcquisition, NoMicroscopeError, rig_for

SIM_CFG = Path(__file__).resolve().parents[1] / "mm_config" / "reflao_sim.cfg"


@pytest.fixture
def rig():
    from pymmcore_plus.experimental.unicore import UniMMCore

    core = UniMMCore()
    rig = rig_for(core)
    rig.load_config(SIM_CFG)
    yield rig
    core.unloadAllDevices()


def test_a_display_through_the_microscope_reaches_the_rig_and_its_signal(rig):
    seen = []
    rig.slm_changed.connect(lambda exc, det: seen.append((exc, det)))
    exc = np.zeros(28)
    exc[4] = 0.5
    rig.microscope.display(exc, None)  # a script, not the rig
    assert len(seen) == 1
    np.testing.assert_array_equal(seen[0][0], exc)
    np.testing.assert_array_equal(rig.exc_rad, exc)
    assert not rig.det_rad.any()
    assert not any(isinstance(v, np.ndarray) for v in vars(rig).values())  # no copy kept


def test_none_is_a_flat_half_through_the_rig_too(rig):
    c = np.zeros(28)
    c[6] = 0.3
    rig.display(c, c)
    rig.display(None, rig.det_rad)  # keep a half by passing what it shows
    assert not rig.exc_rad.any()
    np.testing.assert_array_equal(rig.det_rad, c)


def test_a_rebuilt_microscope_is_relayed_and_the_old_one_is_not(rig):
    old = rig.microscope
    rig.load_config(SIM_CFG)
    assert rig.microscope is not old
    seen = []
    rig.slm_changed.connect(lambda exc, det: seen.append(exc))
    c = np.zeros(28)
    c[3] = 1.0
    rig.microscope.display(c, None)
    assert len(seen) == 1
    old.slm_changed.emit(np.ones(28), np.ones(28))  # the dropped microscope no longer counts
    assert len(seen) == 1


def test_a_config_loaded_through_the_rig_builds_one_microscope_without_qt(rig):
    # pymmcore-plus also announces the load from its callback thread; waiting for the rig's
    # lock there deadlocked a script (no Qt event loop to queue it on)
    import time

    seen = []
    rig.microscope_changed.connect(lambda: seen.append(rig.microscope))
    scope = rig.load_config(SIM_CFG)
    time.sleep(0.5)  # a late second notice would rebuild again
    assert seen == [scope] and rig.microscope is scope
    assert scope.config_path == str(SIM_CFG.resolve())


def test_a_gui_control_waits_only_briefly_for_devices_a_task_holds(rig):
    import threading

    held, release = threading.Event(), threading.Event()

    def task():
        with rig.lock:
            held.set()
            release.wait(10)

    t = threading.Thread(target=task)
    t.start()
    try:
        held.wait(10)
        with pytest.raises(DevicesBusyError, match="in use by a running task"), rig.hold(0.05):
            pass
    finally:
        release.set()
        t.join()
    with rig.hold(0.05):  # free again
        pass


def test_without_a_config_the_rig_says_what_to_do():
    from pymmcore_plus.experimental.unicore import UniMMCore

    rig = rig_for(UniMMCore())
    assert rig.microscope is None and not rig.exc_rad.any()
    with pytest.raises(NoMicroscopeError, match="load a config"):
        rig.display(None, None)
    with pytest.raises(NoMicroscopeError, match="load a config"):
        LockedAcquisition(rig)



def test_after_the_devices_were_unloaded_the_rig_has_no_microscope_even_before_the_notice(rig):
    # core.unloadAllDevices() says so late, from the core's callback thread: until that notice
    # rebuilds the rig, the microscope of the last config must not be handed out (CI stop 35)
    core = rig.core
    core.events.systemConfigurationLoaded.disconnect(rig._on_config_loaded)
    try:
        core.unloadAllDevices()
        assert rig.microscope is None and "devices were unloaded" in rig.problem
        with pytest.raises(NoMicroscopeError, match="devices were unloaded"):
            rig.display(None, None)
    finally:
        core.events.systemConfigurationLoaded.connect(rig._on_config_loaded)


def _lock_is_free(rig, wait_s: float = 0.0) -> bool:
    """Whether another thread can take the rig's lock within ``wait_s`` (re-entrant in this one).

    A wait: a late second config notice may rebuild the microscope under the lock meanwhile.
    """
    out = []

    def try_lock() -> None:
        out.append(rig.lock.acquire(timeout=wait_s))
        if out[0]:
            rig.lock.release()

    t = threading.Thread(target=try_lock)
    t.start()
    t.join()
    return out[0]


def test_a_locked_acquisition_holds_the_lock_per_chunk_and_counts_its_snaps(rig):
    snaps, free = [], []
    scope = rig.microscope
    acq = LockedAcquisition(rig, on_snap=snaps.append)
    assert acq.stack_shape == scope.stack_shape and acq.describe() == scope.describe()

    exc = np.zeros(28)
    exc[4] = 0.5
    pairs = [(exc, None), (-exc, None)]
    for stack in acq.acquire(pairs):
        assert stack.shape == acq.stack_shape and stack.dtype == np.uint8
        free.append(_lock_is_free(rig))
    free.append(_lock_is_free(rig, wait_s=5))
    assert free == [False, False, True]  # held while the chunk runs, free after it
    assert snaps == [1, 2] and acq.snaps == 2
    np.testing.assert_array_equal(scope.exc_rad, -exc)  # the record follows once per chunk
    acq.display(exc, None)
    assert acq.snap_stack().shape == acq.stack_shape and snaps[-1] == 3
    np.testing.assert_array_equal(scope.exc_rad, exc)


def test_a_locked_acquisition_stops_between_samples_when_check_raises(rig):
    class Cancelled(Exception):
        pass

    calls = []

    def check() -> None:
        calls.append(None)
        if len(calls) > 2:
            raise Cancelled

    acq = LockedAcquisition(rig, check=check)
    got = []
    with pytest.raises(Cancelled):
        got.extend(acq.acquire([(np.zeros(28), None)] * 5))
    assert len(got) == 2 and acq.snaps == 2  # checked before the chunk and after each sample
    with pytest.raises(Cancelled):
        acq.display(None, None)
    assert _lock_is_free(rig, wait_s=5)  # the lock was let go


def test_every_action_is_one_step_and_undo_goes_back_one_action(rig):
    seen = []
    rig.history_changed.connect(lambda: seen.append(rig.history))
    exc = np.zeros(28)
    exc[4] = 0.5
    rig.display(exc, None, step="SLM: Apply")
    flat_exc = rig.exc_rad
    with rig.step("Correct") as scope:  # one action, several displays
        scope.display(2 * exc, None)
        scope.display(3 * exc, exc)
    assert rig.history == ("SLM: Apply", "Correct")
    assert rig.undo() == "Correct"
    np.testing.assert_array_equal(rig.exc_rad, flat_exc)
    assert not rig.det_rad.any()
    assert seen == [("SLM: Apply",), ("SLM: Apply", "Correct"), ("SLM: Apply",)]
    rig.load_config(SIM_CFG)  # a new config: a new rig state, nothing of the old one to undo
    assert rig.history == () and rig.undo() is None


def test_a_failed_action_leaves_the_slm_as_it_was(rig):
    exc = np.zeros(28)
    exc[5] = 0.7
    rig.display(exc, None)
    frame = np.array(rig.core.getSLMImage(rig.microscope.slm))
    with pytest.raises(RuntimeError, match="a failure"), rig.step("Apply") as scope:
        scope.display(None, exc)
        raise RuntimeError("a failure after the display")
    np.testing.assert_array_equal(rig.core.getSLMImage(rig.microscope.slm), frame)
    np.testing.assert_array_equal(rig.exc_rad, exc)
    assert rig.history == ("display",)


def test_the_calibration_is_kept_per_config_and_comes_back_with_it(tmp_path):
    from pymmcore_plus.experimental.unicore import UniMMCore

    def fresh_rig():
        rig = rig_for(UniMMCore())
        rig.calibration_dir = tmp_path / "calibration"
        rig.load_config(SIM_CFG)
        return rig

    rig = fresh_rig()
    assert rig.calibration_note == "" and rig.correspondence is None
    with rig.step("Centre the exc half") as scope:  # what a centring leaves
        scope.core.setProperty(scope.slm, "ExcCentreX_px", 473.5)
        scope.core.setProperty(scope.slm, "ExcCentreY_px", 552.0)
        scope.display(None, None)
    matrix = np.diag([(-1.0) ** (j % 2) for j in range(28)])
    rig.set_correspondence(matrix)
    rig.core.unloadAllDevices()

    again = fresh_rig()  # a restart: a new core, the same config
    slm = again.microscope.slm
    assert float(again.core.getProperty(slm, "ExcCentreX_px")) == 473.5
    assert float(again.core.getProperty(slm, "ExcCentreY_px")) == 552.0
    assert again.microscope.layout.exc.centre_x_px == 473.5  # drawn with it
    np.testing.assert_array_equal(again.correspondence, matrix)
    assert "restored" in again.calibration_note and "matrix" in again.calibration_note
    assert again.undo() is None  # restoring is no step to undo
    again.core.unloadAllDevices()

    script = rig_for(UniMMCore())  # a script's rig saves and restores nothing
    script.load_config(SIM_CFG)
    assert float(script.core.getProperty(script.microscope.slm, "ExcCentreX_px")) == 480.0
    assert script.correspondence is None
    script.core.unloadAllDevices()


def test_a_damaged_saved_calibration_is_named_and_the_config_loads_without_it(tmp_path):
    from pymmcore_plus.experimental.unicore import UniMMCore

    from napari_reflao.rig import calibration_file

    folder = tmp_path / "calibration"
    folder.mkdir()
    calibration_file(folder, SIM_CFG).write_text("{not json")
    rig = rig_for(UniMMCore())
    rig.calibration_dir = folder
    rig.load_config(SIM_CFG)
    assert "could not be used" in rig.calibration_note and "calibrate again" in rig.calibration_note
    assert float(rig.core.getProperty(rig.microscope.slm, "ExcCentreX_px")) == 480.0
    rig.core.unloadAllDevices()
