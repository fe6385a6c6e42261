"""The rig profile: one versioned file of every instrument parameter, read back exactly."""

import json

import numpy as np
import pytest

from napari_reflao.optics import (
    ForwardModel,
    Imperfections,
    OpticalParams,
    RigProfile,
    draw_rig,
    parameter_names,
    profile_beside,
)
from napari_reflao.optics.pupil import Registration


def test_every_named_parameter_reads_back_what_was_set():
    prof = RigProfile.typical()
    names = [p.name for p in parameter_names(prof)]
    assert len(names) == len(set(names)) == 8 + 2 + 3 + 6 + 2 * 11
    values = {n: 0.01 * (i + 1) for i, n in enumerate(names)}
    values["exc_registration.scale"] = 1.02
    values["det_registration.scale"] = 0.99
    changed = prof.with_values(values)
    np.testing.assert_allclose(changed.values(names), [values[n] for n in names], atol=1e-12)
    waist = 1 / np.sqrt(values["beam_apodisation"])
    assert changed.imperfections.beam_waist == pytest.approx(waist)
    assert changed.params.camera_shifts_px[1] == (values["camera_shift_px[1].x"],
                                                  values["camera_shift_px[1].y"])
    assert changed.imperfections.det_static_rad[6] == values["det_static_rad[Z7]"]


def test_a_profile_survives_its_file_exactly(tmp_path):
    rig = draw_rig(7)
    rig = RigProfile(rig.params, rig.imperfections, rig.camera, name="bench 2",
                     sigma={"exc_slm_offset_mm": 1.5, "beam_apodisation": float("inf")},
                     unidentified=("beam_apodisation",), fit={"frames": 108})
    path = rig.save(tmp_path / "rig.rig.json")
    back = RigProfile.load(path)
    assert back == rig
    data = json.loads(path.read_text())
    assert data["format"] == "napari-reflao rig profile" and data["version"] == 2
    # the same rig renders the same stacks
    m1 = ForwardModel(rig.params.with_(pupil_size_px=64, camera_size_px=64), rig.imperfections, 11)
    m2 = ForwardModel(back.params.with_(pupil_size_px=64, camera_size_px=64), back.imperfections,
                      11)
    c = np.linspace(-0.3, 0.3, 11)
    np.testing.assert_array_equal(m1.intensity_stack(c, c), m2.intensity_stack(c, c))


@pytest.mark.parametrize("content, match", [
    ("[]", "a rig profile is a JSON object"),
    ('{"format": "x"}', "not a rig profile"),
    ('{"format": "napari-reflao rig profile", "version": 99}', "version 99"),
    ('{"format": "napari-reflao rig profile", "version": 1, "extra": 1}',
     "unknown rig profile keys: extra"),
    ('{"format": "napari-reflao rig profile", "version": 1, "params": {"na": 2}}',
     "na \\(2\\) must be smaller than n_immersion"),
    ('{"format": "napari-reflao rig profile", "version": 1, "imperfections": '
     '{"beam_waist": -1}}', "beam_waist must be a finite number > 0"),
    ('{"format": "napari-reflao rig profile", "version": 1, '
     '"params": {"camera_shifts_px": [[1, 2]]}}',
     "camera_shifts_px has 1 pairs for 3 camera planes"),
    ('{"format": "napari-reflao rig profile", "version": 1, "fit": {"two_photon_curvature": '
     '{"modes": [7, 8], "curvature_per_rad2": [1.5, -0.2]}}}',
     "the curvature of modes \\[8\\] is not a finite number > 0"),
    ('{"format": "napari-reflao rig profile", "version": 1, "fit": {"two_photon_curvature": '
     '{"modes": [7, 8], "curvature_per_rad2": [1.5]}}}', "2 modes but 1 curvatures"),
    ('{"format": "napari-reflao rig profile", "version": 1, "fit": {"two_photon_curvature": '
     '{"modes": [1], "curvature_per_rad2": [1.5]}}}', "Noll indices >= 2"),
    ("[" * 5000 + "]" * 5000, "nested deeper"),
    ("{", "not valid JSON"),
])
def test_a_bad_profile_file_is_refused_in_one_line_naming_it(tmp_path, content, match):
    f = tmp_path / "bad.rig.json"
    f.write_text(content)
    with pytest.raises(ValueError, match=match) as info:
        RigProfile.load(f)
    assert "bad.rig.json" in str(info.value) and "\n" not in str(info.value)


def test_the_measured_two_photon_curvature_survives_the_file_and_is_read_per_mode(tmp_path):
    prof = RigProfile.typical()
    assert prof.two_photon_curvature is None  # nobody measured it
    measured = prof.with_two_photon_curvature((7, 8, 20), [1.21, 1.19, 0.9], bias_rad=0.7,
                                              frames=7)
    assert measured.two_photon_curvature == {7: 1.21, 8: 1.19, 20: 0.9}
    back = RigProfile.load(measured.save(tmp_path / "c.rig.json"))
    assert back == measured and back.two_photon_curvature == {7: 1.21, 8: 1.19, 20: 0.9}
    assert back.fit["two_photon_curvature"]["frames"] == 7
    # what a system correction's model sees keeps it (the searches read it from there)
    assert measured.as_corrected().two_photon_curvature == measured.two_photon_curvature
    with pytest.raises(ValueError, match="not a finite number > 0"):
        prof.with_two_photon_curvature((7,), [0.0], bias_rad=0.7, frames=3)


def test_drawn_rigs_are_reproducible_and_stay_in_their_documented_ranges():
    assert draw_rig(3) == draw_rig(3)
    assert draw_rig(3) != draw_rig(4)
    base = RigProfile.typical()
    for seed in range(20):
        rig = draw_rig(seed)
        for p in parameter_names(rig):
            assert abs(rig.value(p.name) - base.value(p.name)) <= 2 * p.spread + 1e-12, p.name
        assert rig.imperfections.exc_slm_offset_mm >= 0
        assert rig.value("beam_apodisation") >= 0


def test_typical_profile_is_the_simulators_rig():
    prof = RigProfile.typical()
    assert prof.imperfections == Imperfections.typical()
    assert prof.params == OpticalParams()


def test_a_configs_profile_lies_beside_it(tmp_path):
    assert profile_beside(tmp_path / "reflao_rig.cfg") == tmp_path / "reflao_rig.rig.json"


def test_the_return_static_aberration_is_what_a_mirror_sees_and_moves_only_the_camera_arm():
    rig = RigProfile.typical().with_values({"exc_static_rad[Z7]": 0.2, "exc_static_rad[Z5]": 0.1,
                                            "det_static_rad[Z7]": 0.05})
    assert rig.value("return_static_rad[Z7]") == pytest.approx(-0.2 + 0.05)  # odd: (-1)^m = -1
    assert rig.value("return_static_rad[Z5]") == pytest.approx(0.1)
    moved = rig.with_values({"return_static_rad[Z7]": 0.3})
    assert moved.value("exc_static_rad[Z7]") == pytest.approx(0.2)
    assert moved.value("det_static_rad[Z7]") == pytest.approx(0.5)
    names = [p.name for p in parameter_names(rig, static="return")]
    assert "return_static_rad[Z5]" in names and "exc_static_rad[Z5]" not in names


def _pupil_phase_rms(rig: RigProfile, exc_rad: np.ndarray) -> float:
    """RMS (radians) over the pupil of the excitation field's phase, piston, tip, tilt removed."""
    model = ForwardModel(rig.params.with_(pupil_size_px=96, camera_size_px=32),
                         rig.imperfections, exc_rad.size)
    field = np.asarray(model.excitation_pupil(exc_rad))[0]
    inside = np.abs(field) > 0.5 * np.abs(field).max()
    phase = np.angle(field[inside] * np.exp(-1j * np.angle(field[inside].sum())))
    r = np.asarray(model.pupil_coords)
    x, y = np.meshgrid(r, r)
    design = np.column_stack([np.ones(phase.size), x[inside], y[inside]])
    left = phase - design @ np.linalg.lstsq(design, phase, rcond=None)[0]
    return float(np.sqrt(np.mean(left**2)))


def test_the_system_correction_cancels_the_excitation_aberration_through_the_halfs_registration():
    typical = RigProfile.typical()
    assert typical.system_correction_rad.size == 0  # nothing measured, nothing shown
    gen = np.random.default_rng(7203)
    e = np.zeros(15)
    e[4:15] = gen.normal(size=11) * 0.4 / np.sqrt(11)
    flat = RigProfile(OpticalParams(), Imperfections(exc_static_rad=tuple(e)))
    # aligned: the pattern is the negative, and it leaves a flat pupil
    np.testing.assert_allclose(flat.system_correction_rad[4:15], -e[4:15], atol=3e-3)
    assert _pupil_phase_rms(flat, np.zeros(15)) > 0.35
    assert _pupil_phase_rms(flat, flat.system_correction_rad) < 0.01
    # a rotated half: Z_j(R rho) is a mix of the same radial order, so the pattern is not the
    # negative, yet it cancels the aberration exactly
    turned = RigProfile(OpticalParams(), Imperfections(
        exc_registration=Registration(rotation_deg=25.0), exc_static_rad=tuple(e)))
    assert np.abs(turned.system_correction_rad[4:15] + e[4:15]).max() > 0.05
    assert _pupil_phase_rms(turned, turned.system_correction_rad) < 0.01
    assert _pupil_phase_rms(turned, -np.asarray(e)) > 0.1
    # a shifted, scaled half: what Z5..Z15 of the SLM cannot hold is left (the scale moves
    # spherical into defocus), less than the negative leaves
    moved = RigProfile(OpticalParams(), Imperfections(
        exc_registration=Registration(shift_x=0.05, scale=1.03), exc_static_rad=tuple(e)))
    left = _pupil_phase_rms(moved, moved.system_correction_rad)
    assert left < 0.2 * _pupil_phase_rms(moved, np.zeros(15))
    assert left < 0.75 * _pupil_phase_rms(moved, -np.asarray(e))
    rig = draw_rig(7201)
    seen = rig.as_corrected()
    assert seen.imperfections.exc_static_rad == ()
    assert seen.imperfections.det_static_rad == rig.imperfections.det_static_rad
    assert seen.params == rig.params


def test_a_pattern_found_is_recorded_in_the_pupils_frame_and_shown_as_found(tmp_path):
    typical = RigProfile.typical()  # its excitation half is shifted, scaled and turned
    modes = tuple(range(5, 16))
    pattern = np.zeros(28)
    pattern[4:15] = np.linspace(-0.2, 0.2, 11)
    measured = typical.with_excitation_pattern(pattern, np.full(28, 0.01), modes=modes,
                                               record={"frames": 73})
    np.testing.assert_allclose(measured.system_correction_rad[4:15], pattern[4:15], atol=1e-12)
    k = typical.excitation_map(modes)
    np.testing.assert_allclose(k @ np.asarray(measured.imperfections.exc_static_rad)[4:15],
                               -pattern[4:15], atol=1e-12)
    assert measured.sigma["exc_static_rad[Z9]"] == 0.01
    rec = measured.fit["excitation"]
    assert rec["frames"] == 73 and rec["frame"] == "pupil" and rec["modes"] == list(modes)
    np.testing.assert_allclose(rec["pattern_rad"], pattern[4:15])
    # what a mirror sees is unchanged: the camera arm takes the rest
    for j in modes:
        assert measured.value(f"return_static_rad[Z{j}]") == pytest.approx(
            typical.value(f"return_static_rad[Z{j}]"), abs=1e-12)
    assert RigProfile.load(measured.save(tmp_path / "m.rig.json")) == measured
    # a version-1 file held the pattern's negative: read, it shows the same pattern, and its
    # aberration is the pupil's
    old = measured.to_plain()
    old["version"] = 1
    old["imperfections"]["exc_static_rad"] = [0.0] * 4 + list(-pattern[4:15])
    del old["fit"]["excitation"]["frame"]
    for j in modes:
        old["sigma"][f"exc_static_rad[Z{j}]"] = 0.01
    (tmp_path / "v1.rig.json").write_text(json.dumps(old))
    back = RigProfile.load(tmp_path / "v1.rig.json")
    np.testing.assert_allclose(back.system_correction_rad[4:15], pattern[4:15], atol=1e-12)
    np.testing.assert_allclose(back.imperfections.exc_static_rad,
                               measured.imperfections.exc_static_rad, atol=1e-12)
    assert back.fit["excitation"]["frame"] == "pupil"
    assert back.sigma["exc_static_rad[Z9]"] == pytest.approx(0.01, rel=0.1)
    as_written = RigProfile.from_plain({**old, "version": 2})  # the file's numbers, unread
    for j in modes:  # what a mirror sees, as the file had it
        assert back.value(f"return_static_rad[Z{j}]") == pytest.approx(
            as_written.value(f"return_static_rad[Z{j}]"), abs=1e-12)
    # a version-1 truth (no search's record) was always the pupil's frame: read as it was
    truth = draw_rig(7202).to_plain()
    truth["version"] = 1
    assert RigProfile.from_plain(truth) == draw_rig(7202)
    with pytest.raises(ValueError, match="pattern_rad"):
        typical.with_excitation_pattern(np.array([0.0, np.nan]), modes=(2,))
    with pytest.raises(ValueError, match="finite"):
        typical.with_excitation_static(np.array([0.0, np.inf]))
