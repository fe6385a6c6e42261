"""The shipped configs load in a plain script; bad configs are reported as file:line: problem."""

from __future__ import annotations

from pathlib import Path

import mm_test_adapters
import numpy as np
import pytest
from pymmcore_plus import DeviceInitializationState
from pymmcore_plus.experimental.unicore import UniMMCore

from napari_reflao.acquisition import Microscope
from napari_reflao.devices import (
    DEFAULT_CONFIG,
    ConfigError,
    announce_current_devices,
    find_config,
    load_config,
    validate_config,
)

CONFIGS = Path(__file__).parents[2] / "mm_config"


@pytest.fixture
def core():
    core = UniMMCore()
    yield core
    core.unloadAllDevices()


def test_the_sim_config_loads_in_a_plain_script_and_snaps_a_physical_stack(core) -> None:
    core.loadSystemConfiguration(str(CONFIGS / "reflao_sim.cfg"))
    for label in ("Bench", "SLM", "CamBefore", "CamFocus", "CamBehind"):
        state = core.getDeviceInitializationState(label)
        assert state == DeviceInitializationState.InitializedSuccessfully
    assert (core.getCameraDevice(), core.getSLMDevice()) == ("CamFocus", "SLM")
    core.setProperty("Bench", "Noise", "Off")
    scope = Microscope(core)
    assert scope.cameras == ("CamBefore", "CamFocus", "CamBehind")
    scope.display(None, None)
    stack = scope.snap_stack()
    assert stack.shape == (3, 192, 192) and stack.dtype == np.uint8
    assert stack.max() == 240  # auto-exposure: the brightest pixel of the stack
    before, focus, behind = stack.astype(float)
    y, x = np.unravel_index(np.argmax(focus), focus.shape)
    assert abs(y - 95.5) <= 2 and abs(x - 95.5) <= 2  # the focus lies on the optical axis
    assert focus.max() > 3 * before.max() and focus.max() > 3 * behind.max()  # +/-2 rad of Z4
    assert before.sum() > 0.5 * focus.sum()  # the same light, spread out


def test_the_demo_adapters_config_snaps_three_channels(core) -> None:
    core.setDeviceAdapterSearchPaths([mm_test_adapters.device_adapter_path()])
    core.loadSystemConfiguration(str(CONFIGS / "reflao_demo_adapters.cfg"))
    assert core.getCameraDevice() == "Cameras"
    assert core.getNumberOfCameraChannels() == 3
    scope = Microscope(core)
    assert scope.multi_channel and scope.stack_shape == (3, 192, 192)
    scope.display(np.zeros(28), np.zeros(28))
    stack = scope.snap_stack()
    assert stack.shape == (3, 192, 192) and stack.dtype == np.uint8
    assert [core.getCameraChannelName(i) for i in range(3)] == [
        "CamBefore",
        "CamFocus",
        "CamBehind",
    ]


def test_the_rig_template_names_the_missing_adapter_and_sdk(core) -> None:
    path = CONFIGS / "reflao_rig.cfg"
    with pytest.raises(ConfigError) as info:
        load_config(core, path)
    text = str(info.value)
    lines = path.read_text().splitlines()
    basler = next(
        i for i, ln in enumerate(lines, 1) if ln.startswith("Device,CamBefore,BaslerPylon")
    )
    slm = next(i for i, ln in enumerate(lines, 1) if "MeadowlarkSLM" in ln and "pyDevice" in ln)
    assert f"{path}:{basler}: device adapter 'BaslerPylon'" in text
    assert f"{path}:{slm}: device 'SLM': MeadowlarkSLM: the Meadowlark Blink SDK" in text
    assert "Install the Blink SDK" in text
    assert core.getLoadedDevices() == ("Core",)  # nothing half-loaded


def test_the_shipped_sim_and_demo_configs_validate_cleanly() -> None:
    core = UniMMCore()
    core.setDeviceAdapterSearchPaths([mm_test_adapters.device_adapter_path()])
    for name in ("reflao_sim.cfg", "reflao_demo_adapters.cfg"):
        assert validate_config(CONFIGS / name, core) == []


MALFORMED = """\
# a comment
Property,Core,Initialize,0
Devise,Cam,DemoCamera,DCam
#py pyDevice,Bench,napari_reflao.devices,SimulatedBenchDevice
#py pyDevice,SLM,napari_reflao.devicez,SimulatedSLM
#py pyDevice,Cam,napari_reflao.devices,SimulatedKamera
#py pyDevice,Cam2,napari_reflao.devices
Property,Core,Initialize,1
#py Property,Ghost,Exposure,10
Device,Stage,NoSuchAdapter,Stage
"""


def test_a_malformed_config_reports_file_line_and_problem(core, tmp_path: Path) -> None:
    path = tmp_path / "bad.cfg"
    path.write_text(MALFORMED)
    with pytest.raises(ConfigError) as info:
        load_config(core, path)
    problems = {p.line: p.message for p in info.value.problems}
    assert set(problems) == {3, 5, 6, 7, 9, 10}
    assert "unknown command 'Devise'" in problems[3]
    assert "'napari_reflao.devicez' cannot be imported" in problems[5]
    assert "'SimulatedKamera' not found" in problems[6] and "SimulatedCamera" in problems[6]
    assert "takes 3 comma-separated arguments, got 2" in problems[7]
    assert "device 'Ghost', which no earlier line defines" in problems[9]
    assert "device adapter 'NoSuchAdapter'" in problems[10]
    assert str(info.value).splitlines()[0].startswith(f"{path}:3: ")
    assert core.getLoadedDevices() == ("Core",)


def test_an_error_while_loading_names_the_line(core, tmp_path: Path) -> None:
    path = tmp_path / "bad_value.cfg"
    path.write_text(
        "#py pyDevice,Bench,napari_reflao.devices,SimulatedBenchDevice\n"
        "Property,Core,Initialize,1\n"
        "#py Property,Bench,Reflector,Sponge\n"
    )
    with pytest.raises(ConfigError, match=rf"{path}:3: .*Sponge.*not allowed"):
        load_config(core, path)


def test_a_device_that_fails_to_initialise_is_reported(
    core, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from napari_reflao.devices import MeadowlarkSLM

    path = tmp_path / "no_sdk.cfg"
    path.write_text(
        "#py pyDevice,SLM,napari_reflao.devices,MeadowlarkSLM\nProperty,Core,Initialize,1\n"
    )
    # skip the pre-check (which would catch it) to see the initialisation path
    monkeypatch.setattr(MeadowlarkSLM, "check_environment", classmethod(lambda cls, p=None: None))
    with pytest.raises(ConfigError, match=rf"{path}:1: device 'SLM' failed to initialise: .*SDK"):
        load_config(core, path)


def test_a_load_announces_the_python_devices_it_made_current(core) -> None:
    # UniMMCore announces a Python camera as propertyChanged("Core", "Camera", ""): whoever
    # follows that event (napari-micromanager's exposure box) would track no camera
    seen: list[tuple[str, str, str]] = []
    core.events.propertyChanged.connect(lambda dev, prop, value: seen.append((dev, prop, value)))
    load_config(core, CONFIGS / "reflao_sim.cfg")
    last = {prop: value for dev, prop, value in seen if dev == "Core"}
    assert last["Camera"] == "CamFocus" and last["SLM"] == "SLM"
    # a C++ camera announces itself: nothing to add
    plain = UniMMCore()
    plain.setDeviceAdapterSearchPaths([mm_test_adapters.device_adapter_path()])
    plain.loadSystemConfiguration(str(CONFIGS / "reflao_demo_adapters.cfg"))
    assert "Camera" not in announce_current_devices(plain)
    plain.unloadAllDevices()


def test_the_default_config_is_found_from_anywhere(tmp_path: Path, monkeypatch) -> None:
    sim = (CONFIGS / "reflao_sim.cfg").resolve()
    monkeypatch.delenv("NAPARI_REFLAO_CONFIG", raising=False)
    monkeypatch.chdir(CONFIGS.parent)
    assert find_config() == find_config(DEFAULT_CONFIG) == sim
    monkeypatch.chdir(tmp_path)  # not under the working directory: the package's (a wheel's)
    found = find_config()  # or the source checkout's copy
    assert found is not None and found.read_bytes() == sim.read_bytes()
    assert find_config("no/such.cfg") is None
    assert find_config(tmp_path / "absent.cfg") is None
    own = tmp_path / "mm_config" / "reflao_sim.cfg"
    own.parent.mkdir()
    own.write_text("# a rig of our own\n")
    assert find_config() == own.resolve()  # the working directory comes first


def test_the_environment_names_another_default_config(tmp_path: Path, monkeypatch) -> None:
    cfg = tmp_path / "rig.cfg"
    cfg.write_text("# the lab's rig\n")
    monkeypatch.setenv("NAPARI_REFLAO_CONFIG", str(cfg))
    assert find_config() == cfg
    assert find_config("mm_config/reflao_demo_adapters.cfg") is not None  # a name is kept
