"""The simulated UniMMCore devices: an SLM, three cameras and the bench they share."""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pytest
from pymmcore_plus import DeviceInitializationState
from pymmcore_plus.experimental.unicore import UniMMCore

from napari_reflao.devices import (
    GEOMETRY_PROPERTIES,
    MeadowlarkSLM,
    SimulatedSLM,
    bench_of,
)
from napari_reflao.optics import parity_vector
from napari_reflao.slm import PatternRenderer, check_frame

SIM_CFG = Path(__file__).parents[2] / "mm_config" / "reflao_sim.cfg"
CAMERAS = ("CamBefore", "CamFocus", "CamBehind")


@pytest.fixture
def core():
    core = UniMMCore()
    core.loadSystemConfiguration(str(SIM_CFG))
    core.setProperty("Bench", "StackSize_px", 64)  # small optics: fast tests
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Noise", "Off")
    core.setProperty("SLM", "SettleTime_ms", 0.0)
    yield core
    core.unloadAllDevices()


def snap(core: UniMMCore, camera: str) -> np.ndarray:
    core.setCameraDevice(camera)
    core.snapImage()
    return core.getImage()


def centre(img: np.ndarray, m: int = 64) -> np.ndarray:
    h, w = img.shape
    return img[(h - m) // 2 : (h + m) // 2, (w - m) // 2 : (w + m) // 2]


def show(core: UniMMCore, frame: np.ndarray) -> None:
    core.setSLMImage("SLM", frame)
    core.displaySLMImage("SLM")
    core.waitForDevice("SLM")


def test_the_slm_is_1920_by_1152_uint8_split_into_excitation_and_detection(core) -> None:
    assert (core.getSLMWidth("SLM"), core.getSLMHeight("SLM")) == (1920, 1152)
    assert core.getSLMBytesPerPixel("SLM") == 1
    layout = PatternRenderer().layout
    for name, (half, fld) in GEOMETRY_PROPERTIES.items():
        assert float(core.getProperty("SLM", name)) == float(getattr(layout.geometry(half), fld))


def test_cameras_are_640_by_480_and_8_bit(core) -> None:
    for cam in CAMERAS:
        core.setCameraDevice(cam)
        assert (core.getImageWidth(), core.getImageHeight(), core.getImageBitDepth()) == (
            640,
            480,
            8,
        )
        assert snap(core, cam).dtype == np.uint8


def test_a_camera_shows_its_plane_of_what_the_slm_displays(core) -> None:
    flat = [centre(snap(core, cam)) for cam in CAMERAS]
    peak = np.unravel_index(np.argmax(flat[1]), flat[1].shape)
    assert abs(peak[0] - 31.5) <= 2 and abs(peak[1] - 31.5) <= 2  # focus on the optical axis
    assert flat[1].max() > flat[0].max() and flat[1].max() > flat[2].max()  # defocused planes
    exc = np.zeros(28)
    exc[6] = 1.0  # coma on the excitation half
    show(core, PatternRenderer(n_modes=8).frame(exc[:8], None))
    coma = centre(snap(core, "CamFocus"))
    assert np.abs(coma.astype(int) - flat[1]).max() > 50
    frame = core.getSLMImage("SLM")
    np.testing.assert_array_equal(bench_of(core).frame, frame)  # the bench shows those pixels


def test_the_rest_of_the_sensor_is_dark(core) -> None:
    core.setProperty("Bench", "Noise", "On")
    img = snap(core, "CamFocus")
    assert img[:100].mean() < 4 and img[:100].std() > 0.2


def test_slm_busy_until_the_liquid_crystal_has_settled(core) -> None:
    core.setProperty("SLM", "SettleTime_ms", 200.0)
    core.setSLMImage("SLM", np.full((1152, 1920), 17, np.uint8))
    core.displaySLMImage("SLM")
    assert core.deviceBusy("SLM")
    assert 0 < float(core.getProperty("SLM", "SettleRemaining_ms")) <= 200
    assert not bench_of(core).is_settled()
    core.waitForDevice("SLM")
    assert not core.deviceBusy("SLM")
    assert float(core.getProperty("SLM", "SettleRemaining_ms")) == 0
    assert bench_of(core).is_settled()
    assert bench_of(core).settle_ms == 200.0


def test_redisplaying_the_same_frame_starts_no_new_settle(core) -> None:
    core.setProperty("SLM", "SettleTime_ms", 300.0)
    show(core, np.full((1152, 1920), 9, np.uint8))
    version = bench_of(core).frame_version
    core.displaySLMImage("SLM")
    assert not core.deviceBusy("SLM")
    assert bench_of(core).frame_version == version


def test_slm_frames_of_the_wrong_shape_or_dtype_are_refused(core) -> None:
    with pytest.raises(ValueError, match="shape"):
        core.setSLMImage("SLM", np.zeros((1080, 1920), np.uint8))
    slm = SimulatedSLM()  # the device itself refuses what the core would cast
    with pytest.raises(ValueError, match="uint8"):
        slm.set_image(np.zeros((1152, 1920), np.float32))
    with pytest.raises(ValueError, match=r"expected \(1152, 1920\)"):
        check_frame(np.zeros((1152, 960), np.uint8), (1152, 1920))


def test_property_setters_emit_core_events(core) -> None:
    seen: list[tuple] = []
    core.events.propertyChanged.connect(lambda *a: seen.append(a))
    exposures: list[tuple] = []
    core.events.exposureChanged.connect(lambda *a: exposures.append(a))
    core.setProperty("Bench", "MirrorZ_um", 1.5)
    core.setProperty("Bench", "Reflector", "Guide star")
    core.setProperty("SLM", "ExcCentreX_px", "470")
    core.setProperty("SLM", "DetFlipX", 1)
    core.setProperty("CamBehind", "FocalPlaneOffset_rad", 3.0)
    core.setProperty("CamBehind", "Gain", 2)
    core.setExposure("CamFocus", 20.0)
    assert ("Bench", "MirrorZ_um", "1.5") in seen
    assert ("Bench", "Reflector", "Guide star") in seen
    assert ("SLM", "ExcCentreX_px", "470.0") in seen
    assert ("SLM", "DetFlipX", "1") in seen
    assert ("CamBehind", "FocalPlaneOffset_rad", "3.0") in seen
    assert ("CamBehind", "Gain", "2.0") in seen
    assert ("CamFocus", 20.0) in exposures
    assert bench_of(core).sample.reflector == "point"


def test_bench_properties_reach_the_simulation(core) -> None:
    b = bench_of(core)
    core.setProperty("Bench", "AberrationScale", 0.05)
    core.setProperty("Bench", "AberrationSeed", 3)
    core.setProperty("Bench", "LayerDistance_um", 500.0)
    assert b.sample.layer_rad is not None and b.sample.layer_distance_um == 500.0
    core.setProperty("Bench", "SymmetryBreaking", "None")
    assert b.imperfections.is_ideal
    with pytest.raises(ValueError, match="not allowed"):
        core.setProperty("Bench", "Reflector", "Sponge")
    with pytest.raises(ValueError, match=r"PupilSize_px|even"):
        core.setProperty("Bench", "PupilSize_px", 65)
    assert b.params.pupil_size_px == 64  # a refused value changes nothing


def test_a_pupil_plane_aberration_on_a_mirror_shows_only_its_even_modes(core) -> None:
    # both passes see the pupil phase; the mirror inverts the pupil, so odd-m modes cancel
    b = bench_of(core)
    core.setProperty("Bench", "Noise", "Off")
    core.setProperty("Bench", "SymmetryBreaking", "None")
    clean = snap(core, "CamFocus").astype(float)
    core.setProperty("Bench", "AberrationScale", 0.1)
    core.setProperty("Bench", "AberrationParity", "Odd")
    layer = b.sample.layer_rad
    assert layer is not None and np.all(layer[parity_vector(28) > 0] == 0)
    odd = snap(core, "CamFocus").astype(float)
    core.setProperty("Bench", "AberrationParity", "Even")
    layer = b.sample.layer_rad
    assert np.all(layer[parity_vector(28) < 0] == 0) and np.linalg.norm(layer) > 0.5
    even = snap(core, "CamFocus").astype(float)
    assert np.abs(odd - clean).max() <= 2  # invisible, up to rounding
    assert np.abs(even - clean).max() > 50
    with pytest.raises(ValueError, match="not allowed"):
        core.setProperty("Bench", "AberrationParity", "Both")


def test_mirror_z_defocuses_the_image(core) -> None:
    focus = centre(snap(core, "CamFocus")).astype(int)
    core.setProperty("Bench", "MirrorZ_um", 2.0)
    assert np.abs(centre(snap(core, "CamFocus")).astype(int) - focus).max() > 50


def test_focal_plane_offset_picks_the_camera_plane(core) -> None:
    before = centre(snap(core, "CamBefore"))
    core.setProperty("CamFocus", "FocalPlaneOffset_rad", -2.0)
    np.testing.assert_array_equal(centre(snap(core, "CamFocus")), before)
    core.setProperty("CamFocus", "FocalPlaneOffset_rad", -1.0)
    assert -1.0 in bench_of(core).defocus_planes_rad


def test_manual_exposure_and_gain_scale_counts(core) -> None:
    core.setProperty("Bench", "ExposureMode", "Manual")
    core.setProperty("Bench", "Brightness_counts_per_ms", 5.0)
    core.setProperty("Bench", "MirrorZ_um", 1.0)  # a broader spot: more pixels to compare
    core.setExposure("CamFocus", 20.0)
    one = centre(snap(core, "CamFocus")).astype(float)
    core.setExposure("CamFocus", 40.0)
    two = centre(snap(core, "CamFocus")).astype(float)
    core.setProperty("CamFocus", "Gain", 2.0)
    four = centre(snap(core, "CamFocus")).astype(float)
    lit = (one >= 3) & (one < 60)
    assert lit.sum() > 30
    np.testing.assert_allclose(two[lit], 2 * one[lit], atol=1.0)  # 8-bit rounding
    np.testing.assert_allclose(four[lit], 4 * one[lit], atol=2.5)


def test_camera_roi_crops_the_sensor(core) -> None:
    full = snap(core, "CamFocus")
    core.setROI("CamFocus", 200, 100, 240, 280)
    roi = snap(core, "CamFocus")
    assert roi.shape == (280, 240)
    np.testing.assert_array_equal(roi, full[100:380, 200:440])


def test_a_simulated_camera_fault_raises_naming_the_camera(core) -> None:
    core.setProperty("CamBehind", "SimulatedFault", "Timeout")
    with pytest.raises(TimeoutError, match="CamBehind"):
        snap(core, "CamBehind")


def test_a_camera_without_a_bench_says_what_to_load() -> None:
    core = UniMMCore()
    core.loadDevice("Cam", "napari_reflao.devices", "SimulatedCamera")
    core.initializeDevice("Cam")
    core.setCameraDevice("Cam")
    with pytest.raises(RuntimeError, match="SimulatedBenchDevice"):
        core.snapImage()
    core.unloadAllDevices()


def test_two_cores_have_two_benches() -> None:
    a, b = UniMMCore(), UniMMCore()
    try:
        a.loadSystemConfiguration(str(SIM_CFG))
        b.loadSystemConfiguration(str(SIM_CFG))
        assert bench_of(a) is not bench_of(b)
    finally:
        a.unloadAllDevices()
        b.unloadAllDevices()


# ------------------------------------------------------------------------ Meadowlark
def test_meadowlark_without_the_sdk_names_what_to_install() -> None:
    with pytest.raises(RuntimeError, match=r"Blink SDK .*not found.*Install the Blink SDK"):
        MeadowlarkSLM().initialize()
    assert "Blink" in (MeadowlarkSLM.check_environment() or "")


def test_meadowlark_init_failure_is_only_logged_by_the_core() -> None:
    core = UniMMCore()  # pymmcore-plus 0.18.1 logs initialisation errors; check the state
    core.loadDevice("SLM", "napari_reflao.devices", "MeadowlarkSLM")
    core.initializeDevice("SLM")
    assert (
        core.getDeviceInitializationState("SLM") == DeviceInitializationState.InitializationFailed
    )
    core.unloadAllDevices()


class _FakeBlink:
    """Stands in for Blink_C_wrapper: records the calls."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.Get_last_error_message = lambda: b"ok"

    def Create_SDK(self, bits, n_boards, ok, *rest):
        n_boards._obj.value, ok._obj.value = 1, 0
        self.calls.append(("Create_SDK", bits.value))

    def Get_image_width(self, board):
        return 1920

    def Get_image_height(self, board):
        return 1152

    def Load_LUT_file(self, board, path):
        self.calls.append(("Load_LUT_file", path))

    def Write_image(self, board, ptr, size, *rest):
        data = np.ctypeslib.as_array(ptr, shape=(size.value,))
        self.calls.append(("Write_image", size.value, int(data[0]), int(data[-1])))
        return 0

    def ImageWriteComplete(self, board, timeout):
        self.calls.append(("ImageWriteComplete",))

    def Delete_SDK(self):
        self.calls.append(("Delete_SDK",))


def test_meadowlark_writes_each_new_frame_through_the_sdk(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from napari_reflao.devices import _meadowlark

    fake = _FakeBlink()
    monkeypatch.setattr(_meadowlark, "find_blink_sdk", lambda path="": "Blink_C_wrapper")
    monkeypatch.setattr(ctypes, "CDLL", lambda path: fake)
    lut = tmp_path / "slm_at920.lut"
    lut.write_text("0 0\n")
    slm = MeadowlarkSLM()
    slm.set_property_value("LUTFile", str(lut))
    slm.initialize()
    frame = np.zeros((1152, 1920), np.uint8)
    frame[0, 0], frame[-1, -1] = 7, 9
    slm.set_image(frame)
    slm.display_image()
    slm.display_image()  # the same frame again: nothing sent
    slm.shutdown()
    assert fake.calls == [
        ("Create_SDK", 8),
        ("Load_LUT_file", str(lut).encode()),
        ("Write_image", 1920 * 1152, 7, 9),
        ("ImageWriteComplete",),
        ("Delete_SDK",),
    ]


def test_a_sample_the_grid_cannot_sample_is_refused_by_the_setter(core) -> None:
    with pytest.raises(ValueError, match="increase pupil_size_px"):
        core.setProperty("Bench", "AberrationScale", 1.0)  # the full recipe needs N = 256
    assert bench_of(core).sample.layer_rad is None
    assert float(core.getProperty("Bench", "AberrationScale")) == 0.0
