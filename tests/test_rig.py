"""The rig (napari_reflao.rig): the widgets' shared, Qt-free state keeps no SLM state of its own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_reflao.rig import DevicesBusyError, NoMicroscopeError, rig_for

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
