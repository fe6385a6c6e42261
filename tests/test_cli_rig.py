"""``reflao calibrate rig``, ``reflao rig`` and ``reflao correct --rig`` (issue 26)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from napari_reflao.cli import main
from napari_reflao.optics import OpticalParams, RigProfile

SIM = Path(__file__).parents[1] / "mm_config" / "reflao_sim.cfg"
FIT = ["det_registration.shift_x", "camera_shift_px[1].x", "camera_shift_px[1].y",
       "return_static_rad[Z5]", "defocus_planes_rad[2]"]


def _drawn_rig_config(tmp_path: Path) -> tuple[Path, RigProfile]:
    """A copy of the simulated rig's config whose bench is a rig unlike typical."""
    truth = replace(RigProfile.typical().with_values({
        "det_registration.shift_x": 0.035, "camera_shift_px[1].x": 1.6,
        "camera_shift_px[1].y": -0.9, "return_static_rad[Z5]": 0.25,
        "defocus_planes_rad[2]": 2.15}), params=OpticalParams().with_(
        camera_shifts_px=((0.0, 0.0), (1.6, -0.9), (0.0, 0.0)),
        defocus_planes_rad=(-2.0, 0.0, 2.15)))
    truth_path = truth.save(tmp_path / "truth.json")
    cfg = tmp_path / "my_rig.cfg"
    cfg.write_text(SIM.read_text() + f"\n#py Property,Bench,RigProfile,{truth_path}\n")
    return cfg, truth


def test_calibrate_rig_writes_the_profile_beside_the_config_and_correct_finds_it(
        tmp_path, capsys):
    cfg, truth = _drawn_rig_config(tmp_path)
    argv = ["calibrate", "rig", "--config", str(cfg), "--pattern-modes", "4", "5", "6", "7",
            "--fit", *FIT, "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    profile = tmp_path / "my_rig.rig.json"
    assert out["profile"] == str(profile) and profile.is_file()
    assert out["frames"] == 1 + 4 * 4 + 4 + 6  # 21 designed, 6 held out
    assert out["heldout_reduced_chi2"] < 1.2 < out["start_heldout_reduced_chi2"]
    fitted = RigProfile.load(profile)
    for row in out["parameters"]:
        err = fitted.value(row["name"]) - truth.value(row["name"])
        assert abs(err) < 4 * row["sigma"], (row, err)
    # correct models the rig the profile describes, found beside the config
    assert main(["correct", "--config", str(cfg), "--sample-scale", "0.1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rig_profile"] == str(profile)
    assert main(["correct", "--config", str(cfg), "--rig", "none", "--sample-scale", "0.1",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rig_profile"] is None


def test_calibrate_rig_prints_its_table_with_units(tmp_path, capsys):
    cfg, _ = _drawn_rig_config(tmp_path)
    target = tmp_path / "elsewhere.rig.json"
    assert main(["calibrate", "rig", "--config", str(cfg), "--pattern-modes", "4", "5",
                 "--fit", "camera_shift_px[1].x", "camera_shift_px[1].y",
                 "--profile", str(target)]) == 0
    text = capsys.readouterr().out
    assert f"written       {target}" in text
    assert "camera_shift_px[1].x" in text and " px" in text
    assert "reduced chi-square" in text and "held-out" in text
    assert "grid bias     taken out of 2 parameters: the fit's 64 px pupil against the " \
           "profile's 128 px" in text


def test_rig_options_are_refused_where_they_mean_nothing(tmp_path, capsys):
    assert main(["calibrate", "centre", "--fit", "camera_shift_px[1].x"]) == 2
    assert "options of `reflao calibrate rig`" in capsys.readouterr().err
    bad = tmp_path / "bad.rig.json"
    bad.write_text(json.dumps({"format": "napari-reflao rig profile", "version": 7}))
    assert main(["correct", "--rig", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "version 7" in err and len(err.strip().splitlines()) == 1
    assert main(["correct", "--method", "sensorless", "--rig", str(bad)]) == 2


def test_rig_typical_and_show_round_trip(tmp_path, capsys):
    path = tmp_path / "t.rig.json"
    assert main(["rig", "typical", "--out", str(path)]) == 0
    capsys.readouterr()
    assert RigProfile.load(path) == RigProfile.typical()
    assert main(["rig", "show", str(path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["format"] == "napari-reflao rig profile" and shown["version"] == 2
    assert main(["rig", "show", str(path)]) == 0
    text = capsys.readouterr().out
    assert "exc_slm_offset_mm" in text and "25.0000" in text
    assert main(["rig", "typical"]) == 2
    assert "needs --out FILE" in capsys.readouterr().err


def test_a_profile_no_better_than_the_start_is_never_written(tmp_path, capsys):
    cfg, truth = _drawn_rig_config(tmp_path)
    start = truth.save(tmp_path / "start.rig.json")  # the bench itself: nothing to improve
    target = tmp_path / "my_rig.rig.json"
    assert main(["calibrate", "rig", "--config", str(cfg), "--start", str(start),
                 "--pattern-modes", "4", "5", "--fit", "camera_shift_px[1].x", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    if out["profile"] is None:  # the start already at the noise floor: said, nothing written
        assert "nothing written" in out["note"] and not target.exists()
    else:  # or, by the noise of the held-out stacks, better: then it is written
        assert out["heldout_reduced_chi2"] < out["start_heldout_reduced_chi2"]
    # a start far from the bench, with a fit that cannot reach it, is refused, not written
    wrong = tmp_path / "wrong.rig.json"
    RigProfile.typical().with_values({"det_registration.shift_x": 0.3}).save(wrong)
    code = main(["calibrate", "rig", "--config", str(cfg), "--start", str(wrong),
                 "--pattern-modes", "4", "5", "--fit", "camera_shift_px[1].x",
                 "--profile", str(tmp_path / "never.rig.json")])
    assert code == 2 and not (tmp_path / "never.rig.json").exists()
    err = capsys.readouterr().err
    assert "No profile was written" in err or "nothing was written" in err


def test_simulate_with_a_rig_records_it_and_resumes_on_it(tmp_path, capsys):
    from napari_reflao.datasets import open_store
    from napari_reflao.optics import draw_rig

    rig = draw_rig(2611)
    path = rig.save(tmp_path / "lab.rig.json")
    out = tmp_path / "d.zarr"
    args = ["simulate", "--kind", "independent", "--modes", "6", "--pupil-size", "32",
            "--camera-size", "32", "--chunk-size", "4", "--out", str(out), "--rig", str(path)]
    assert main([*args, "-n", "4", "--json"]) == 0
    capsys.readouterr()
    imp = open_store(out).attrs["optics"]["imperfections"]
    assert imp["beam_waist"] == rig.imperfections.beam_waist
    assert imp["exc_slm_offset_mm"] == rig.imperfections.exc_slm_offset_mm
    # simulated as its patterns see it: the excitation's own part cancelled at the SLM
    assert rig.imperfections.exc_static_rad and not imp.get("exc_static_rad")
    assert imp["det_static_rad"] == list(rig.imperfections.det_static_rad)
    assert open_store(out).attrs["optics"]["params"]["camera_shifts_px"] == [
        list(p) for p in rig.params.camera_shifts_px]
    assert main([*args, "-n", "8", "--resume", "--json"]) == 0  # rebuilt exactly from the store
    assert json.loads(capsys.readouterr().out)["n_completed"] == 8
    assert main(["simulate", "--kind", "independent", "-n", "4", "--out", str(tmp_path / "x"),
                 "--rig", str(path), "--ideal"]) == 2
    assert "--ideal and --rig" in capsys.readouterr().err


def test_calibrate_rig_with_beads_measures_the_excitation_and_correct_shows_it(tmp_path, capsys):
    """Beads on the mirror: the excitation's own aberration is searched on the two-photon signal,
    written into the profile, and `correct` shows its negative beneath every pattern."""
    modes = tuple(range(5, 16))
    c = np.random.default_rng(7401).normal(size=len(modes))
    c *= 0.45 / np.sqrt(np.sum(c**2))
    truth = RigProfile.typical().with_values(
        {"return_static_rad[Z5]": 0.25,
         **{f"exc_static_rad[Z{j}]": float(v) for j, v in zip(modes, c, strict=True)}})
    truth_path = truth.save(tmp_path / "truth.json")
    cfg = tmp_path / "beads.cfg"
    cfg.write_text(SIM.read_text() + f"\n#py Property,Bench,RigProfile,{truth_path}\n"
                   "#py Property,Bench,Reflector,Beads on mirror\n")
    argv = ["calibrate", "rig", "--config", str(cfg), "--pattern-modes", "4", "5",
            "--fit", "return_static_rad[Z5]"]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    exc = out["excitation"]
    assert exc is not None and exc["modes"] == list(modes)
    assert out["two_photon_frames"] == exc["frames"] > 2 * len(modes)
    assert exc["signal_after"] > exc["signal_before"]
    curv = out["two_photon_curvature"]  # measured at the optimum: Z4..Z28, 2N + 1 frames
    assert curv["frames"] == exc["curvature_frames"] == 51 and curv["modes"] == list(range(4, 29))
    written = RigProfile.load(out["profile"])
    assert written.fit["two_photon_curvature"] == curv
    # the stacks refitted with the measured excitation part held (it moves them off-conjugate)
    assert any(r.startswith(("refitted", "the refit")) for r in out["report"]), out["report"]
    assert "excitation" in written.fit and written.sigma["exc_static_rad[Z5]"] > 0
    measured = np.asarray(written.imperfections.exc_static_rad)[4:15]
    assert np.sqrt(np.sum((measured - c) ** 2)) < 0.1
    assert main(["correct", "--config", str(cfg), "--sample-scale", "0.1", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    # what it shows is the pattern that cancels it, the one recorded
    assert written.fit["excitation"]["frame"] == "pupil"
    assert got["system_correction_rms_rad"] == pytest.approx(
        np.sqrt(np.sum(np.square(written.fit["excitation"]["pattern_rad"]))), rel=1e-6)
    # the table names what was measured; --no-excitation skips it
    assert main([*argv, "--no-excitation", "--profile", str(tmp_path / "b.rig.json")]) == 0
    text = capsys.readouterr().out
    assert "not measured" in text and "exc_static_rad" not in text
    assert main([*argv]) == 0
    text = capsys.readouterr().out
    assert "measured by the two-photon search" in text and "exc_static_rad[Z5]" in text
    assert "curvature     of the two-photon signal, Z4-Z28" in text
