"""The acquisition API: what the devices show equals direct simulation; settle and faults."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from napari_reflao.acquisition import CameraError, Microscope, from_config
from napari_reflao.devices import bench_of
from napari_reflao.optics import CameraModel
from napari_reflao.slm import PatternRenderer

SIM_CFG = Path(__file__).parents[1] / "mm_config" / "reflao_sim.cfg"
J = 15


@pytest.fixture
def scope():
    scope = from_config(SIM_CFG)
    core = scope.core
    core.setProperty("Bench", "StackSize_px", 64)  # small optics: fast tests
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("Bench", "Noise", "Off")
    core.setProperty("SLM", "SettleTime_ms", 2.0)
    yield scope
    scope.close()


def coefficients(seed: int, rms: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    exc, det = np.zeros(J), np.zeros(J)
    exc[1:] = rng.normal(size=J - 1) * rms
    det[1:] = rng.normal(size=J - 1) * rms
    return exc, det


def direct_stack(scope: Microscope, exc: np.ndarray, det: np.ndarray) -> np.ndarray:
    bench = bench_of(scope.core)
    model = bench.reference_model(n_modes=J)
    intensity = model.intensity_stack(exc, det, bench.sample)
    return model.render(intensity, CameraModel.noiseless())


@pytest.mark.parametrize("reflector", ["Mirror", "Guide star"])
def test_the_devices_show_what_direct_simulation_computes(scope, reflector: str) -> None:
    scope.core.setProperty("Bench", "Reflector", reflector)
    for seed in (1, 2):
        exc, det = coefficients(seed)
        scope.display(exc, det)
        stack = scope.snap_stack()
        want = direct_stack(scope, exc, det)
        assert stack.shape == want.shape == (3, 64, 64) and stack.dtype == np.uint8
        # the SLM frame is 8-bit: its phase is quantised to 2 pi / 256
        assert np.abs(stack.astype(int) - want).max() <= 2
        assert np.abs(stack.astype(int) - want).mean() < 0.1


def test_a_stack_snapped_right_after_display_sees_the_settled_pattern(scope) -> None:
    core = scope.core
    core.setProperty("SLM", "SettleTime_ms", 150.0)
    exc, det = coefficients(3)
    scope.display(exc, det)  # returns once settled
    right_after = scope.snap_stack()
    time.sleep(0.05)
    np.testing.assert_array_equal(scope.snap_stack(), right_after)
    np.testing.assert_allclose(right_after, direct_stack(scope, exc, det), atol=2)
    # without the wait, a snap inside the settle window sees a blend of old and new (a long
    # window, so a loaded machine cannot let it pass before the snap)
    core.setProperty("SLM", "SettleTime_ms", 2000.0)
    exc2, det2 = coefficients(4)
    core.setSLMImage("SLM", scope.frame(exc2, det2))
    core.displaySLMImage("SLM")
    core.setCameraDevice("CamFocus")
    core.snapImage()
    blended = scope.crop(core.getImage(), "CamFocus")
    assert core.deviceBusy("SLM")
    scope.wait_for_slm()
    settled = scope.snap_stack()[1]
    assert np.abs(blended.astype(int) - settled).max() > 10


def test_the_pattern_is_drawn_with_the_slm_calibration(scope) -> None:
    exc, det = (c[:6] for c in coefficients(5))
    reference = PatternRenderer(scope.layout, n_modes=6).frame(exc, det)
    frame = scope.frame(exc, det)
    off = np.abs(frame.astype(int) - reference) % 255  # 255: one level across the wrap
    assert off.max() <= 1 and (off > 0).mean() < 1e-3
    scope.core.setProperty("SLM", "ExcCentreX_px", 500.0)
    assert scope.layout.exc.centre_x_px == 500.0
    moved = PatternRenderer(scope.layout, n_modes=6).frame(exc, det)
    assert (np.abs(scope.frame(exc, det).astype(int) - moved) % 255).max() <= 1


def test_frames_drawn_from_several_threads_equal_the_reference_renderer() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from napari_reflao.slm import FastPatternRenderer, SLMGeometry, SLMLayout

    layout = SLMLayout(det=SLMGeometry(centre_x_px=470.0, grey_2pi=212, rotation_deg=3.0))
    fast, reference = FastPatternRenderer(layout, J), PatternRenderer(layout, n_modes=J)
    pairs = [coefficients(seed, rms=0.8) for seed in range(12)]
    pairs += [(pairs[0][0], None), (None, pairs[1][1])]  # one half only: the other stays flat
    with ThreadPoolExecutor(4) as pool:  # the renderer's own worker is shared by all of them
        frames = list(pool.map(lambda p: fast.frame(*p), pairs))
    for (exc, det), frame in zip(pairs, frames, strict=True):
        want = reference.frame(exc, det).astype(int)
        off = np.abs(frame.astype(int) - want)
        wrap = np.where(np.arange(1920) < 960, 256, 212)  # the 2 pi level of each half
        off = np.minimum(off, wrap - off)  # one level across a wrap is one level
        assert off.max() <= 1 and (off > 0).mean() < 1e-3
        assert frame[:, 960:].max() < 212  # detection half wraps at its own 2 pi level


def test_a_half_shown_again_is_copied_and_equals_a_fresh_drawing() -> None:
    from napari_reflao.slm import FastPatternRenderer

    fast = FastPatternRenderer(None, J)
    (e1, d1), (e2, d2), (e3, _) = (coefficients(s, rms=0.8) for s in (21, 22, 23))
    first = fast.frame(e1, d1)
    drawn: list[str] = []
    original = fast._draw_half

    def counting(frame, half, coef):
        drawn.append(half)
        original(frame, half, coef)

    fast._draw_half = counting  # type: ignore[method-assign]
    first[:] = 0  # a caller's frame is its own: changing it does not touch what is kept
    again = fast.frame(e2, d1)  # new excitation, the same detection half
    assert drawn == ["exc"]
    np.testing.assert_array_equal(again, FastPatternRenderer(None, J).frame(e2, d1))
    fast.frame(e1, d2)  # e1 is one of the two kept excitation halves
    assert drawn == ["exc", "det"]
    fast.frame(e3, d2)
    fast.frame(e1, d1)  # e1 has been pushed out by e2 and e3; d1 is kept (d2, d1)
    assert drawn == ["exc", "det", "exc", "exc"]


def test_a_miscalibrated_slm_changes_what_the_cameras_see(scope) -> None:
    exc, det = coefficients(6, rms=0.6)
    scope.display(exc, det)
    calibrated = scope.snap_stack()
    scope.core.setProperty("SLM", "ExcCentreX_px", 530.0)  # the bench's pupil stays put
    scope.display(exc, det)
    assert np.abs(scope.snap_stack().astype(int) - calibrated).max() > 10


def test_stacks_at_several_mirror_positions(scope) -> None:
    stacks = scope.snap_stacks([-1.0, 0.0, 1.0])
    assert stacks.shape == (3, 3, 64, 64)
    assert float(scope.core.getProperty("Bench", "MirrorZ_um")) == 0.0  # restored
    assert stacks[1, 1].max() > stacks[0, 1].max()  # in focus at z = 0
    np.testing.assert_array_equal(stacks[1], scope.snap_stack())


def test_a_camera_that_times_out_raises_naming_it(scope) -> None:
    scope.core.setProperty("CamBehind", "SimulatedFault", "Timeout")
    with pytest.raises(CameraError, match=r"CamBehind.*timed out") as info:
        scope.snap_stack()
    assert info.value.camera == "CamBehind"
    assert scope.core.getCameraDevice() == "CamFocus"  # the current camera is restored


def test_frames_of_the_wrong_shape_or_dtype_are_refused(scope) -> None:
    with pytest.raises(ValueError, match="uint8"):
        scope.display_frame(np.zeros((1152, 1920), np.float64))
    with pytest.raises(ValueError, match="shape"):
        scope.display_frame(np.zeros((1080, 1920), np.uint8))


def test_a_tiny_mda_delivers_every_plane_of_every_event(scope) -> None:
    pairs = [coefficients(7), coefficients(8)]
    frames: list[tuple[np.ndarray, dict, str]] = []

    class Collect:
        def frameReady(self, img, event, meta) -> None:
            frames.append((img.copy(), dict(event.index), meta["camera_device"]))
            assert event.slm_image is None and "exc_rad" in event.metadata["reflao"]

    scope.run_mda(pairs, output=Collect())
    assert [(f[1], f[2]) for f in frames] == [
        ({"t": t, "cam": c}, cam)
        for t in range(2)
        for c, cam in enumerate(("CamBefore", "CamFocus", "CamBehind"))
    ]
    for t, (exc, det) in enumerate(pairs):
        got = np.stack([scope.crop(img, cam) for img, index, cam in frames if index["t"] == t])
        scope.display(exc, det)
        np.testing.assert_array_equal(got, scope.snap_stack())


def test_mda_events_carry_slm_images_and_z(scope) -> None:
    events = list(scope.mda_events([coefficients(9)], z_offsets_um=[-0.5, 0.5]))
    assert [e.index for e in events] == [{"t": 0, "z": 0}, {"t": 0, "z": 1}]
    assert events[0].slm_image.device == "SLM"
    assert np.asarray(events[0].slm_image).shape == (1152, 1920)
    assert tuple(events[1].properties[0]) == ("Bench", "MirrorZ_um", 0.5)


def test_an_mda_writes_through_a_pymmcore_plus_writer(scope, tmp_path: Path) -> None:
    import zarr

    out = tmp_path / "stacks.ome.zarr"
    scope.run_mda([coefficients(10)], output=str(out))
    arrays = [a for _, a in zarr.open_group(str(out), mode="r").arrays()]
    assert arrays and arrays[0].shape[-2:] == (480, 640)
    assert arrays[0].shape[0] == 3  # one event, three planes


def test_a_camera_fault_stops_an_mda_with_the_camera_named(scope) -> None:
    scope.core.setProperty("CamBefore", "SimulatedFault", "Error")
    with pytest.raises(CameraError, match="CamBefore"):
        scope.run_mda([coefficients(11)], output=None)


def test_describe_is_plain_data(scope) -> None:
    d = scope.describe()
    json.dumps(d)
    assert d["stack_shape"] == [3, 64, 64] and d["cameras"][1] == "CamFocus"
    assert d["config"] == str(SIM_CFG.resolve())


def test_acquire_yields_the_stacks_of_display_and_snap(scope) -> None:
    pairs = [coefficients(12), coefficients(13), coefficients(14)]
    stacks = list(scope.acquire(pairs))
    assert len(stacks) == 3
    for (exc, det), stack in zip(pairs, stacks, strict=True):
        scope.display(exc, det)
        np.testing.assert_array_equal(stack, scope.snap_stack())
    assert list(scope.acquire([])) == []


def test_a_script_with_a_microscope_exits_cleanly(tmp_path):
    # MMCore's notification thread, still delivering at interpreter exit, aborted about one
    # run in four with "FATAL: exception not rethrown" (exit code 134) before the fix
    import subprocess
    import sys

    script = tmp_path / "script.py"
    script.write_text(
        "import sys\n"
        "from napari_reflao.acquisition import Microscope\n"
        "from napari_reflao.demo import default_config_path\n"
        "scope = Microscope.from_config(default_config_path())\n"
        "scope.core.setProperty(scope.bench, 'AberrationSeed', 5)\n"
        "if sys.argv[1] == 'close':\n"
        "    scope.close()\n"
    )
    env = dict(os.environ, PYMM_LOG_FILE="0")
    for how in ("close", "keep") * 4:
        r = subprocess.run([sys.executable, str(script), how], capture_output=True, text=True,
                           env=env, timeout=120)
        assert r.returncode == 0 and "FATAL" not in r.stderr, (how, r.returncode, r.stderr[-500:])


def test_a_camera_timing_out_mid_dataset_keeps_what_was_written_and_resumes(scope, tmp_path):
    from napari_reflao.datasets import generate_dataset, open_store

    path = tmp_path / "dev.zarr"
    kw = {"kind": "coupled", "n_samples": 12, "chunk_size": 4, "n_modes": J, "scale": 0.1,
          "seed": 3, "acquisition": scope}

    def fail_after_first_chunk(done: int, total: int) -> None:
        if done >= 4:
            scope.core.setProperty("CamFocus", "SimulatedFault", "Timeout")

    with pytest.raises(CameraError, match=r"CamFocus.*timed out"):
        generate_dataset(path, progress=fail_after_first_chunk, **kw)
    # the first chunk is reported once the second is acquired (writes overlap acquisition), so
    # the fault hits the third chunk: both chunks acquired before it are kept
    assert len(open_store(path)) == 8
    scope.core.setProperty("CamFocus", "SimulatedFault", "None")
    generate_dataset(path, resume=True, **kw)
    images, _ = open_store(path).read()
    ref = tmp_path / "ref.zarr"
    generate_dataset(ref, **kw)  # noise off: the resumed store equals one made in one go
    np.testing.assert_array_equal(images, open_store(ref).read()[0])


# ------------------------------------------------------------------ the record of the SLM
QUANTUM = 2 * np.pi / 256  # one grey level of phase


def padded(c: np.ndarray, n: int = 28) -> np.ndarray:
    out = np.zeros(n)
    out[: c.size] = c
    return out


def test_a_new_microscope_flattens_the_slm_so_its_record_starts_true(scope) -> None:
    assert np.array_equal(scope.exc_rad, np.zeros(28))
    assert np.array_equal(scope.det_rad, np.zeros(28))
    scope.display(*coefficients(30))  # a pattern left by an earlier script...
    again = Microscope(scope.core)  # ...is not what a new microscope claims: it shows flat
    assert not bench_of(scope.core).frame.any()
    assert not again.exc_rad.any() and not again.det_rad.any()


def test_the_record_is_what_was_displayed(scope) -> None:
    exc, det = coefficients(31)
    exc[0] = 5.0  # piston: no degree of freedom, recorded as 0
    scope.display(exc, det)
    want_exc = padded(exc)
    want_exc[0] = 0.0
    np.testing.assert_array_equal(scope.exc_rad, want_exc)
    np.testing.assert_array_equal(scope.det_rad, padded(det))
    scope.exc_rad[3] = 9.0  # a copy: the record is not changed through it
    np.testing.assert_array_equal(scope.exc_rad, want_exc)
    longer = np.r_[0.0, np.full(33, 0.01)]  # more modes than the record had: it grows
    scope.display(None, longer)
    assert scope.exc_rad.shape == scope.det_rad.shape == (34,)
    np.testing.assert_array_equal(scope.det_rad, longer)


def test_none_is_a_flat_half_and_a_half_is_kept_by_passing_it_back(scope) -> None:
    exc, det = coefficients(32)
    scope.display(exc, det)
    scope.display(None, det)
    assert not scope.exc_rad.any()
    assert not bench_of(scope.core).frame[:, :960].any()  # the excitation half shows flat
    _, det2 = coefficients(33)
    scope.display(exc, det)
    shown = bench_of(scope.core).frame[:, :960].copy()
    scope.display(scope.exc_rad, det2)  # keep the excitation half, change the detection half
    np.testing.assert_array_equal(scope.exc_rad, padded(exc))
    np.testing.assert_array_equal(bench_of(scope.core).frame[:, :960], shown)


def test_slm_changed_fires_after_each_display_with_copies(scope) -> None:
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    scope.slm_changed.connect(lambda e, d: seen.append((e, d)))
    exc, det = coefficients(34)
    scope.display(exc, det)
    assert len(seen) == 1
    np.testing.assert_array_equal(seen[0][0], padded(exc))
    np.testing.assert_array_equal(seen[0][1], padded(det))
    seen[0][0][:] = 7.0  # a listener changing what it got does not change the record
    np.testing.assert_array_equal(scope.exc_rad, padded(exc))


def test_a_display_the_slm_refuses_keeps_the_record(scope, monkeypatch) -> None:
    exc, det = coefficients(35)
    scope.display(exc, det)
    seen: list[object] = []
    scope.slm_changed.connect(lambda *a: seen.append(a))
    with pytest.raises(ValueError, match="uint8"):
        scope.display_frame(np.zeros((1152, 1920), np.float64))
    with pytest.raises(ValueError, match="exc_rad contains NaN"):
        scope.display(np.array([0.0, np.nan]), None)

    def refuse(*args: object) -> None:
        raise RuntimeError("SLM write failed")

    monkeypatch.setattr(scope.core, "displaySLMImage", refuse)  # the device refuses
    with pytest.raises(RuntimeError, match="write failed"):
        scope.display(*coefficients(36))
    with pytest.raises(RuntimeError, match="write failed"):
        next(scope.acquire([coefficients(37)]))
    np.testing.assert_array_equal(scope.exc_rad, padded(exc))
    np.testing.assert_array_equal(scope.det_rad, padded(det))
    assert seen == []


def test_a_raw_frame_is_recorded_as_the_coefficients_fitted_to_it(scope) -> None:
    exc, det = coefficients(38, rms=0.8)
    seen: list[object] = []
    scope.slm_changed.connect(lambda *a: seen.append(a))
    scope.display_frame(scope.frame(exc, det))
    assert len(seen) == 1 and scope.exc_rad.shape == (28,)
    assert np.abs(scope.exc_rad - padded(exc)).max() < QUANTUM
    assert np.abs(scope.det_rad - padded(det)).max() < QUANTUM
    assert scope.exc_rad[0] == scope.det_rad[0] == 0.0


def test_acquire_records_the_last_pair_shown_once_at_the_end(scope) -> None:
    pairs = [coefficients(39), coefficients(40), coefficients(41)]
    seen: list[object] = []
    scope.slm_changed.connect(lambda *a: seen.append(a))
    stacks = scope.acquire(pairs)
    next(stacks)
    assert seen == []  # one signal per batch, not one per pair
    for _ in stacks:
        pass
    assert len(seen) == 1
    np.testing.assert_array_equal(scope.exc_rad, padded(pairs[-1][0]))
    np.testing.assert_array_equal(scope.det_rad, padded(pairs[-1][1]))
    stacks = scope.acquire(pairs)
    next(stacks)
    stacks.close()  # a batch stopped early: the SLM shows its first pair
    np.testing.assert_array_equal(scope.exc_rad, padded(pairs[0][0]))


def test_an_mda_leaves_the_record_at_its_last_event(scope) -> None:
    pairs = [coefficients(42), (None, coefficients(43)[1])]
    scope.run_mda(pairs, output=None)
    assert not scope.exc_rad.any()  # None: a flat half
    np.testing.assert_array_equal(scope.det_rad, padded(pairs[-1][1]))


def test_every_path_to_the_slm_refuses_a_bad_frame_with_the_same_words(scope) -> None:
    from napari_reflao.devices import SimulatedSLM
    from napari_reflao.slm import phase_from_frame

    # the device itself: the core casts a float frame to uint8 before the device sees it
    paths = [scope.display_frame, SimulatedSLM().set_image, bench_of(scope.core).display,
             lambda f: phase_from_frame(f, "exc", scope.layout)]
    for bad, words in ((np.zeros((1152, 1920), np.float32), "must be uint8 grey levels"),
                       (np.zeros((1080, 1920), np.uint8), r"shape \(1080, 1920\), expected")):
        messages = set()
        for path in paths:
            with pytest.raises(ValueError, match=words) as info:
                path(bad)
            messages.add(str(info.value))
        assert len(messages) == 1, messages


# ---------------------------------------------------------------- two-photon detector, counts
def test_the_two_photon_detector_is_found_and_is_not_a_stack_camera(scope) -> None:
    assert scope.two_photon == "TwoPhoton"
    assert "TwoPhoton" not in scope.cameras and scope.n_planes == 3
    assert scope.describe()["two_photon"] == "TwoPhoton"
    assert Microscope(scope.core, two_photon=False).two_photon is None
    with pytest.raises(ValueError, match="not a loaded camera"):
        Microscope(scope.core, two_photon="PMT")
    with pytest.raises(ValueError, match="two-photon detector; it cannot also be"):
        Microscope(scope.core, cameras=["CamFocus", "TwoPhoton"])
    with pytest.raises(ValueError, match="no two-photon detector"):
        Microscope(scope.core, two_photon=False).snap_two_photon()


def test_snap_two_photon_images_the_beads_under_the_displayed_excitation(scope) -> None:
    scope.core.setProperty("Bench", "Reflector", "Beads on mirror")
    scope.core.setProperty("TwoPhoton", "Brightness_photons_per_ms", 1000.0)
    scope.display(None, None)
    flat = scope.snap_two_photon()
    assert flat.shape == (128, 128) and flat.dtype == np.uint16
    exc = np.zeros(J)
    exc[10] = 1.0  # spherical aberration
    scope.display(exc, None)
    aberrated = scope.snap_two_photon()
    model = bench_of(scope.core).reference_model(n_modes=J)
    from napari_reflao.optics import two_photon_signal

    want = two_photon_signal(model, exc, bench_of(scope.core).sample) / two_photon_signal(
        model, None, bench_of(scope.core).sample)
    assert aberrated.sum(dtype=float) / flat.sum(dtype=float) == pytest.approx(want, rel=3e-3)


def test_every_display_stack_frame_and_move_is_counted(scope) -> None:
    from napari_reflao.acquisition import FrameCounts

    start = scope.counts
    scope.display(*coefficients(50))
    scope.snap_stack()
    scope.snap_stacks([-1.0, 1.0])  # two stacks, two moves and one back
    list(scope.acquire([coefficients(51), coefficients(52)]))
    scope.core.setProperty("Bench", "Reflector", "Beads on mirror")
    scope.snap_two_photon()
    used = scope.counts - start
    assert used == FrameCounts(camera_frames=15, stacks=5, two_photon_frames=1, slm_displays=3,
                               z_moves=3)
    assert used.frames == 16
    with pytest.raises(ValueError, match="not an earlier reading"):
        start - scope.counts


def test_the_rig_time_adds_the_stated_times_of_what_was_done(scope) -> None:
    from napari_reflao.acquisition import FrameCounts, RigTiming

    scope.core.setExposure("TwoPhoton", 250.0)
    scope.core.setExposure("CamBefore", 3.0)
    timing = scope.timing
    assert timing == RigTiming(settle_ms=2.0, camera_exposure_ms=3.0, two_photon_frame_ms=250.0,
                               z_move_ms=20.0)
    counts = FrameCounts(camera_frames=9, stacks=3, two_photon_frames=30, slm_displays=33,
                         z_moves=4)
    # 33 x 2 + 3 x 3 + 30 x 250 + 4 x 20 ms
    assert scope.rig_time_s(counts) == pytest.approx((66 + 9 + 7500 + 80) / 1e3)
    assert Microscope(scope.core, two_photon_frame_ms=80.0).timing.two_photon_frame_ms == 80.0
    d = counts.to_dict(timing)
    assert d["frames"] == 39 and d["rig_time_s"] == pytest.approx(counts.rig_time_s(timing))
    json.dumps(d)
    for bad in ({"slm_displays": -1}, {"stacks": 1.5}):
        with pytest.raises(ValueError):
            FrameCounts(**bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------- steps: failure restores, undo


def shown_now(scope: Microscope) -> tuple[np.ndarray, dict[str, str]]:
    """The frame the SLM device displays (read back from it) and its calibration properties."""
    from napari_reflao.devices import GEOMETRY_PROPERTIES

    frame = np.array(scope.core.getSLMImage(scope.slm), copy=True)
    return frame, {p: scope.core.getProperty(scope.slm, p) for p in GEOMETRY_PROPERTIES}


def assert_shows(scope: Microscope, expected: tuple[np.ndarray, dict[str, str]],
                 exc: np.ndarray, det: np.ndarray) -> None:
    frame, geometry = shown_now(scope)
    np.testing.assert_array_equal(frame, expected[0])
    assert geometry == expected[1]
    np.testing.assert_array_equal(scope.exc_rad, padded(exc))
    np.testing.assert_array_equal(scope.det_rad, padded(det))


class Cancelled(Exception):
    pass


def test_a_step_that_fails_shows_exactly_what_the_slm_showed_before(scope) -> None:
    exc, det = coefficients(60)
    scope.display(exc, det)
    before = shown_now(scope)
    with pytest.raises(Cancelled), scope.transaction("Centre"):
        scope.core.setProperty(scope.slm, "ExcCentreX_px", 470.0)  # a scan moves the pupil
        scope.display(*coefficients(61))
        scope.display(None, None)
        raise Cancelled  # a cancel half-way
    assert_shows(scope, before, exc, det)
    assert scope.history == ("display",)  # the failed step left nothing to undo


def test_a_cancelled_batch_or_calibration_restores_both_halves_and_the_pupil(scope) -> None:
    from napari_reflao.correction import centre_slm_half

    exc, det = coefficients(62)
    scope.display(exc, det)
    before = shown_now(scope)

    def cancel_at(n: int):
        def progress(done: int, total: int) -> None:
            if done >= n:
                raise Cancelled
        return progress

    with pytest.raises(Cancelled), scope.transaction("Centre"):
        centre_slm_half(scope, "exc", steps=3, rounds=1, progress=cancel_at(3))
    assert_shows(scope, before, exc, det)
    stacks = scope.acquire([coefficients(63), coefficients(64), coefficients(65)])
    next(stacks)
    scope.core.setProperty("CamFocus", "SimulatedFault", "Error")  # a camera fails mid-batch
    with pytest.raises(CameraError):
        next(stacks)
    assert_shows(scope, before, exc, det)


def test_undo_goes_back_one_step_whatever_the_step_displayed(scope) -> None:
    a, b = coefficients(66), coefficients(67)
    flat = shown_now(scope)
    scope.display(*a)
    shows_a = shown_now(scope)
    with scope.transaction("Correct"):  # one action, many displays and a new pupil centre
        scope.display(*b)
        scope.core.setProperty(scope.slm, "DetCentreY_px", 570.0)
        scope.display(b[0], None)
        scope.display(None, b[1])
    with scope.transaction("nothing"):  # a step that changed nothing is no step
        pass
    assert scope.history == ("display", "Correct")
    assert scope.undo() == "Correct"
    assert_shows(scope, shows_a, *a)
    assert scope.undo() == "display"
    assert_shows(scope, flat, np.zeros(J), np.zeros(J))
    assert scope.undo() is None and scope.history == ()


def test_a_failure_inside_an_inner_step_restores_its_own_start(scope) -> None:
    a, b = coefficients(68), coefficients(69)
    with scope.transaction("outer"):
        scope.display(*a)
        shows_a = shown_now(scope)
        with pytest.raises(Cancelled), scope.transaction("inner"):
            scope.display(*b)
            raise Cancelled
        assert_shows(scope, shows_a, *a)
    assert scope.history == ("outer",)


def test_a_watcher_sees_every_frame_and_can_stop_a_step_in_the_middle(scope) -> None:
    exc, det = coefficients(70)
    scope.display(exc, det)
    before = shown_now(scope)
    seen: list[int] = []

    def watch(counts) -> None:
        seen.append(counts.frames)
        if counts.slm_displays - start.slm_displays >= 2:
            raise Cancelled

    start = scope.counts
    with pytest.raises(Cancelled), scope.watching(watch), scope.transaction("Correct"):
        scope.display(*coefficients(71))
        scope.snap_stack()
        scope.display(*coefficients(72))  # the watcher stops the step here
        scope.snap_stack()
    assert seen == [start.frames, *(start.frames + k for k in (1, 2, 3)), start.frames + 3]
    assert_shows(scope, before, exc, det)
    scope.display(None, None)  # no watcher outside the block
    assert len(seen) == 5


# ------------------------------------------------------------------ the system correction
def test_every_frame_shows_the_system_correction_beneath_the_record(scope) -> None:
    exc, det = coefficients(51)
    system = np.zeros(11)
    system[4:] = np.linspace(-0.3, 0.3, 7)
    scope.display(exc, det)
    scope.set_system_correction(system)
    total = padded(exc) + padded(system)
    from napari_reflao.slm import FastPatternRenderer

    reference = FastPatternRenderer(scope.layout, 28).frame(total, padded(det))
    shown = np.asarray(scope.core.getSLMImage(scope.slm))
    assert np.array_equal(shown, reference)  # shown again at once, over the new correction
    np.testing.assert_array_equal(scope.exc_rad, padded(exc))  # the record: above it
    np.testing.assert_array_equal(scope.system_exc_rad, padded(system))
    assert np.array_equal(scope.frame(exc, det), reference)
    # acquire draws the same frames as display
    pairs = [coefficients(52), coefficients(53)]
    stacks = list(scope.acquire(pairs))
    for (e, d), s in zip(pairs, stacks, strict=True):
        scope.display(e, d)
        np.testing.assert_array_equal(s, scope.snap_stack())
    assert scope.describe()["system_exc_rad"][4:11] == pytest.approx(system[4:].tolist())
    np.testing.assert_allclose(scope.exc_shown(exc), total)  # what the light meets
    np.testing.assert_allclose(scope.exc_shown(None), padded(system))


def test_undo_takes_a_system_correction_back(scope) -> None:
    exc, det = coefficients(54)
    scope.display(exc, det)
    before = np.asarray(scope.core.getSLMImage(scope.slm)).copy()
    system = np.zeros(28)
    system[6] = 0.4
    scope.set_system_correction(system)
    assert scope.history[-1] == "system correction"
    assert not np.array_equal(np.asarray(scope.core.getSLMImage(scope.slm)), before)
    scope.undo()
    assert not scope.system_exc_rad.any()
    assert np.array_equal(np.asarray(scope.core.getSLMImage(scope.slm)), before)
    with pytest.raises(ValueError, match="system correction"):
        scope.set_system_correction(np.array([0.0, np.nan]))
    assert not scope.system_exc_rad.any()


def test_a_raw_frame_records_what_it_shows_above_the_system_correction(scope) -> None:
    system = np.zeros(28)
    system[5] = 0.5
    scope.set_system_correction(system)
    exc, det = coefficients(55, rms=0.5)
    frame = scope.frame(exc, det)  # drawn over the system correction, then shown as is
    scope.display_frame(frame)
    assert np.array_equal(np.asarray(scope.core.getSLMImage(scope.slm)), frame)
    assert np.abs(scope.exc_rad - padded(exc)).max() < QUANTUM  # the system part taken off
