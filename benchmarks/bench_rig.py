"""Rigs drawn at random: the default correction before and after `calibrate rig` (issue 26).

Usage::

    python benchmarks/bench_rig.py [--rigs 10] [--n 10] [--cases layer guide]
        [--spectra recipe concentrated] [--rms 1.0 1.5] [--first-rig-seed 2600]
        [--first-seed 9400] [--json benchmarks/results/rig.json]

Each rig is :func:`napari_reflao.optics.draw_rig` of its own seed (``2600 ..``: the documented
ranges around ``Imperfections.typical()``, static aberrations and camera planes included) and
becomes the simulated bench through its ``RigProfile`` property. It is calibrated once
(:func:`napari_reflao.correction.calibrate_rig` from the typical profile: frames, rig time,
fit time, held-out chi-square, and the errors of the fitted parameters against the truth in
units of their stated sigmas), then every held-out sample (seeds ``9400 ..``, never used for
tuning) is corrected by the default path as it was when measured -- mirror under a layer:
``hybrid+refine`` (the curvature search; since session 20 the default fits the bead images too,
``--layer-method hybrid_curvature_diversity+refine``); guide stars: ``loop_search_45+refine``
-- three ways:

``typical``
    the same sample on the typical rig (what the networks were trained for);
``uncalibrated``
    on the drawn rig, the correction assuming the typical rig;
``calibrated``
    on the drawn rig, the refinement modelling the calibrated profile and the microscope
    showing its system correction (the excitation's own aberration measured by the
    two-photon search on beads on the mirror, ``Microscope.use_rig``);
``adapted``
    as ``calibrated``, the network fine-tuned on the rig's calibrated twin (``reflao train
    --init M --rig PROFILE``, issue 26 item 3): only with ``--adapted DIR``, for the rigs
    with a model at ``DIR/<rig seed>/<case>/model``.

Rows are saved after every sample (the run resumes). ``--summary-only`` re-prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_robustness import Rig, run_sample  # noqa: E402

METHOD = {"layer": "hybrid+refine", "guide": "loop_search_45+refine"}
CONDITIONS = ("typical", "uncalibrated", "calibrated", "adapted")


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.exists() else {"rows": {}, "rigs": {}}


def _save(path: Path, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(path)


CENTRES = ("ExcCentreX_px", "ExcCentreY_px", "DetCentreX_px", "DetCentreY_px")


def geometry(rig: Rig) -> dict[str, float]:
    """The SLM halves' pupil centres the patterns are drawn with (pixels)."""
    return {n: float(rig.core.getProperty(rig.mic.slm, n)) for n in CENTRES}


def set_geometry(rig: Rig, centres: dict[str, float]) -> None:
    """Draw the patterns with these pupil centres (pixels)."""
    for n, v in centres.items():
        rig.core.setProperty(rig.mic.slm, n, float(v))


def calibrate(rig: Rig, seed: int, folder: Path, excitation: bool = True,
              centre: bool = False) -> tuple[dict[str, Any], Any]:
    """Make the bench the drawn rig ``seed``, calibrate it; the record and the fitted profile.

    With ``centre`` the documented workflow's first step comes first: each SLM half centred on
    the pupil (``centre_slm_half``, a scan wide enough for the drawn rigs' shifts: 64 px of a
    450 px radius, three rounds); the centres found are recorded and used by the calibrated
    condition only.
    """
    from napari_reflao.correction import calibrate_rig, centre_slm_half
    from napari_reflao.optics import RigProfile, draw_rig

    truth = draw_rig(seed)
    path = truth.save(folder / f"rig-{seed}.rig.json")
    rig.core.setProperty(rig.label, "AberrationRMS_rad", 0.0)  # a clean mirror at the focus
    rig.core.setProperty(rig.label, "AberrationScale", 0.0)
    rig.core.setProperty(rig.label, "MirrorZ_um", 0.0)
    rig.core.setProperty(rig.label, "Reflector", "Beads on mirror")  # for the excitation part
    rig.core.setProperty(rig.label, "LayerDistance_um", 0.0)
    rig.core.setProperty(rig.label, "RigProfile", str(path))
    rig.mic.set_system_correction(None)
    rig.mic.display(None, None)
    default = geometry(rig)
    centring = {}
    if centre:
        for half in ("exc", "det"):
            c = centre_slm_half(rig.mic, half, search_px=64.0, rounds=3)
            centring[half] = {"stacks": c.stacks_used, "moved_px": list(c.moved_px)}
    centres = geometry(rig)
    out = calibrate_rig(rig.mic, RigProfile.typical(), excitation=excitation)
    set_geometry(rig, default)
    z = (out.values - truth.values(out.names)) / out.sigma
    exc = None if out.excitation is None else out.excitation.to_dict()
    if exc is not None:  # against the truth: the static aberration a flat SLM leaves
        true = np.zeros(len(out.excitation.exc_static_rad))
        t = np.asarray(truth.imperfections.exc_static_rad, dtype=float)[: true.size]
        true[: t.size] = t
        idx = [j - 1 for j in out.excitation.modes]
        exc["true_rms_rad"] = float(np.sqrt(np.sum(true[idx] ** 2)))
        exc["error_rms_rad"] = float(np.sqrt(np.sum((out.excitation.exc_static_rad - true)[idx]
                                                    ** 2)))
        # in units of the stated sigma (the pupil's frame, as the truth)
        ez = (out.excitation.exc_static_rad - true)[idx] / out.excitation.sigma_rad[idx]
        exc["z"] = np.round(ez, 2).tolist()
        exc["within_1_sigma"] = float(np.mean(np.abs(ez) < 1))
        exc["within_2_sigma"] = float(np.mean(np.abs(ez) < 2))
    rec = {"seed": seed, "frames": out.frames, "rig_time_s": out.rig_time_s,
           "fit_s": out.elapsed_s, "reduced_chi2": out.reduced_chi2,
           "heldout_reduced_chi2": out.heldout_reduced_chi2,
           "start_heldout_reduced_chi2": out.start_heldout_reduced_chi2,
           "within_1_sigma": float(np.mean(np.abs(z) < 1)),
           "within_2_sigma": float(np.mean(np.abs(z) < 2)),
           "z": dict(zip(out.names, np.round(z, 2).tolist(), strict=True)),
           "two_photon_frames": out.two_photon_frames, "excitation": exc,
           "centring": centring, "centres_px": centres, "default_centres_px": default,
           "profile": out.profile.to_plain()}
    return rec, out.profile


def add_curvature(rig: Rig, seed: int, folder: Path, rec: dict[str, Any]) -> None:
    """Add the two-photon curvature to a rig's calibration record (``--measure-curvature``).

    What :func:`~napari_reflao.correction.calibrate_excitation` now measures at its end, for a
    record calibrated before it did: beads on the clean mirror at the focus, the fitted
    profile's system correction shown (the optimum the excitation search found), the
    curvature of Z4..Z28 at bias 0.7 rad (51 two-photon frames), written into the profile.
    """
    from napari_reflao.correction import TwoPhotonSignal
    from napari_reflao.correction._excitation import CURVATURE_BIAS_RAD, measure_curvature
    from napari_reflao.optics import RigProfile, draw_rig

    truth = draw_rig(seed).save(folder / f"rig-{seed}.rig.json")
    for name, value in (("AberrationRMS_rad", 0.0), ("AberrationScale", 0.0),
                        ("MirrorZ_um", 0.0), ("Reflector", "Beads on mirror"),
                        ("LayerDistance_um", 0.0), ("RigProfile", str(truth))):
        rig.core.setProperty(rig.label, name, value)
    fitted = RigProfile.from_plain(rec["profile"])
    set_geometry(rig, rec.get("centres_px") or {})
    rig.mic.use_rig(fitted)
    rig.mic.display(None, None)
    signal = TwoPhotonSignal(rig.mic)
    curvature = measure_curvature(signal, 28)
    prof = fitted.with_two_photon_curvature(tuple(curvature), list(curvature.values()),
                                            bias_rad=CURVATURE_BIAS_RAD,
                                            frames=signal.measurements)
    rec["profile"] = prof.to_plain()
    rec["curvature_frames"] = signal.measurements
    set_geometry(rig, rec.get("default_centres_px") or {})
    rig.mic.set_system_correction(None)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--rigs", type=int, default=10)
    p.add_argument("--n", type=int, default=10, help="held-out samples per rig and cell")
    p.add_argument("--first-rig-seed", type=int, default=2600)
    p.add_argument("--first-seed", type=int, default=9400)
    p.add_argument("--cases", nargs="+", default=["layer", "guide"], choices=list(METHOD))
    p.add_argument("--spectra", nargs="+", default=["recipe", "concentrated"])
    p.add_argument("--rms", type=float, nargs="+", default=[1.0, 1.5])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "rig.json"))
    p.add_argument("--no-excitation", dest="excitation", action="store_false",
                   help="calibrate without measuring the excitation's own aberration (the "
                        "profile of a mirror alone, as before issue 26's second part)")
    p.add_argument("--centre", action="store_true",
                   help="centre the SLM halves before calibrating (the workflow's step 1); "
                        "measured on draw_rig(2602): the symmetric-pattern centring is pulled "
                        "by the rig's static aberrations (it moved the excitation centre by "
                        "(-63, -23) px; the half's shift is (0.095, 0.016) pupil radii, (43, 7) "
                        "px of its 450 px radius) and the calibrated correction fell from "
                        "0.78-0.88 to 0.29-0.60: off by default (docs/benchmarks.md)")
    p.add_argument("--share-typical", action="store_true",
                   help="the typical condition is the same rig for every drawn rig: take its "
                        "rows from the first rig's (same samples; reruns of it differ by < "
                        "0.005, a frame's noise) instead of measuring them again")
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS[:3]), choices=CONDITIONS)
    p.add_argument("--adapted", default=None,
                   help="folder of adapted models, DIR/<rig seed>/<case>/model (the adapted "
                        "condition)")
    p.add_argument("--rigs-from", default=None,
                   help="take the rigs' calibrations (their fitted profiles) from this result "
                        "JSON instead of calibrating again: the profiles the adapted models were "
                        "trained on")
    p.add_argument("--also", nargs="*", default=[],
                   help="with --summary-only: also count the rows of these result JSONs")
    p.add_argument("--measure-curvature", action="store_true",
                   help="add the two-photon curvature (51 frames, what calibrate rig measures "
                        "since it does) to calibrations recorded before it did")
    p.add_argument("--layer-method", default=METHOD["layer"],
                   help="the mirror's method (default hybrid+refine, the curvature search: "
                        "the default path of the recorded runs; any of bench_robustness.py's "
                        "mirror methods, e.g. hybrid_curvature_diversity+refine, today's "
                        "default)")
    p.add_argument("--summary-only", action="store_true")
    args = p.parse_args()
    methods = {**METHOD, "layer": args.layer_method}
    if args.also and not args.summary_only:
        p.error("--also merges result files for the summary: use it with --summary-only")
    if "adapted" in args.conditions and args.adapted is None:
        p.error("--conditions adapted needs --adapted DIR (DIR/<rig seed>/<case>/model)")
    path = Path(args.json)
    result = _load(path)
    for extra_json in args.also:
        for k, row in _load(Path(extra_json))["rows"].items():
            result["rows"].setdefault(k, row)
    if args.rigs_from:
        for k, rec in _load(Path(args.rigs_from))["rigs"].items():
            result["rigs"].setdefault(k, rec)
    if not args.summary_only:
        import torch

        from napari_reflao.correction import Corrector
        from napari_reflao.optics import RigProfile

        torch.set_num_threads(args.threads)
        rig = Rig(args.config)
        result["machine"] = (f"{platform.node()} {platform.processor() or platform.machine()}, "
                             f"{os.cpu_count()} CPUs")
        result["date"] = time.strftime("%Y-%m-%d")
        folder = Path(tempfile.mkdtemp(prefix="bench-rig-"))
        models = {"layer": ("network2", "mirror", {}),
                  "guide": ("network3", "guide_star", {"mapping": "point"})}
        try:
            for rs in range(args.first_rig_seed, args.first_rig_seed + args.rigs):
                key_rig = str(rs)
                if key_rig not in result["rigs"]:
                    rec, _ = calibrate(rig, rs, folder, args.excitation, args.centre)
                    result["rigs"][key_rig] = rec
                    _save(path, result)
                    print(f"rig {rs}: calibrated from {rec['frames']} stacks in "
                          f"{rec['fit_s']:.0f} s, held-out chi2 {rec['heldout_reduced_chi2']:.3f}"
                          f" (start {rec['start_heldout_reduced_chi2']:.2f})", flush=True)
                if (args.measure_curvature and "two_photon_curvature"
                        not in result["rigs"][key_rig]["profile"].get("fit", {})):
                    add_curvature(rig, rs, folder, result["rigs"][key_rig])
                    _save(path, result)
                    print(f"rig {rs}: two-photon curvature measured", flush=True)
                fitted = RigProfile.from_plain(result["rigs"][key_rig]["profile"])
                truth_path = folder / f"rig-{rs}.rig.json"
                if not truth_path.exists():
                    from napari_reflao.optics import draw_rig

                    draw_rig(rs).save(truth_path)
                for case in args.cases:
                    model, mode, extra = models[case]
                    correctors = {
                        "typical": Corrector.from_model(rig.mic, model, mode=mode, **extra),
                        "calibrated": Corrector.from_model(rig.mic, model, mode=mode,
                                                           rig=fitted, **extra),
                    }
                    correctors["uncalibrated"] = correctors["typical"]
                    adapted = (None if args.adapted is None
                               else Path(args.adapted) / key_rig / case / "model")
                    if adapted is not None and adapted.is_dir():
                        correctors["adapted"] = Corrector.from_model(
                            rig.mic, str(adapted), mode=mode, rig=fitted, **extra)
                    for spectrum in args.spectra:
                        for rms in args.rms:
                            for seed in range(args.first_seed, args.first_seed + args.n):
                                for cond in args.conditions:
                                    key = f"{rs}|{case}|{spectrum}|{rms:g}|{seed}|{cond}"
                                    if key in result["rows"] or cond not in correctors:
                                        continue
                                    first = (f"{args.first_rig_seed}|{case}|{spectrum}|{rms:g}|"
                                             f"{seed}|{cond}")
                                    if (args.share_typical and cond == "typical"
                                            and first in result["rows"]):
                                        shared = dict(result["rows"][first], rig=rs,
                                                      shared_from=args.first_rig_seed)
                                        result["rows"][key] = shared
                                        continue
                                    rig.core.setProperty(
                                        rig.label, "RigProfile",
                                        "" if cond == "typical" else str(truth_path))
                                    rec = result["rigs"][key_rig]
                                    if cond in ("calibrated", "adapted"):  # its system correction
                                        set_geometry(rig, rec.get("centres_px") or {})
                                        rig.mic.use_rig(fitted)
                                    else:
                                        set_geometry(rig, rec.get("default_centres_px") or {})
                                        rig.mic.set_system_correction(None)
                                    row = run_sample(rig, correctors[cond], None,
                                                     [methods[case]],
                                                     (case, spectrum, rms, seed))
                                    m = row[methods[case]]
                                    result["rows"][key] = {
                                        "rig": rs, "case": case, "spectrum": spectrum,
                                        "rms_rad": rms, "seed": seed, "condition": cond,
                                        "two_photon_before": row["two_photon_before"],
                                        "two_photon_after": m["two_photon_after"],
                                        "frames": m["frames"]}
                                    _save(path, result)
                            print(f"rig {rs} {case} {spectrum} {rms:g} rad: done", flush=True)
        finally:
            rig.mic.close()
    print(table(result))
    print(per_rig(result))


def per_rig(result: dict[str, Any], within: float = 0.05) -> str:
    """Per rig and cell the median two-photon signal after, each condition; rigs within ``within``.

    A rig meets the target in a cell when the median over its samples of a condition is within
    ``within`` of the median of the same samples on the typical rig (issue 26).
    """
    rows = list(result["rows"].values())
    cells = sorted({(r["case"], r["spectrum"], r["rms_rad"]) for r in rows})
    rigs = sorted({r["rig"] for r in rows})
    lines = []
    for case, spectrum, rms in cells:
        lines.append(f"{case} {spectrum} {rms:g} rad: rig | "
                     + " | ".join(f"{c} (n)" for c in CONDITIONS))
        count = dict.fromkeys(CONDITIONS[1:], 0)
        shown = dict.fromkeys(CONDITIONS[1:], 0)
        for rs in rigs:
            med = {}
            for cond in CONDITIONS:
                sel = [r["two_photon_after"] for r in rows
                       if (r["rig"], r["case"], r["spectrum"], r["rms_rad"], r["condition"])
                       == (rs, case, spectrum, rms, cond)]
                med[cond] = (float(np.median(sel)), len(sel)) if sel else None
            if med["typical"] is None:
                continue
            for cond in CONDITIONS[1:]:
                if med[cond] is not None:
                    shown[cond] += 1
                    count[cond] += med[cond][0] >= med["typical"][0] - within
            lines.append(f"  {rs} | " + " | ".join("-" if med[c] is None else
                                                   f"{med[c][0]:.3f} ({med[c][1]})"
                                                   for c in CONDITIONS))
        lines.append(f"  within {within:.2f} of typical: " + ", ".join(
            f"{c} {count[c]}/{shown[c]}" for c in CONDITIONS[1:] if shown[c]))
    return "\n".join(lines)


def table(result: dict[str, Any]) -> str:
    """Median two-photon signal after (and fraction made worse, frames) per cell and condition."""
    rows = list(result["rows"].values())
    lines = [f"rigs calibrated: {len(result.get('rigs', {}))}"]
    for rec in result.get("rigs", {}).values():
        lines.append(f"  rig {rec['seed']}: {rec['frames']} stacks, {rec['rig_time_s']:.1f} s rig,"
                     f" fit {rec['fit_s']:.0f} s, chi2 {rec['reduced_chi2']:.3f}, held-out "
                     f"{rec['heldout_reduced_chi2']:.3f} (start "
                     f"{rec['start_heldout_reduced_chi2']:.2f}), within 1 / 2 sigma "
                     f"{rec['within_1_sigma']:.2f} / {rec['within_2_sigma']:.2f}")
        exc = rec.get("excitation")
        if exc:
            lines.append(f"    excitation: {exc['rms_rad']:.3f} rad RMS measured (true "
                         f"{exc.get('true_rms_rad', float('nan')):.3f}, error "
                         f"{exc.get('error_rms_rad', float('nan')):.3f}) from {exc['frames']} "
                         f"two-photon frames, signal "
                         f"x{exc['signal_after'] / exc['signal_before']:.2f}"
                         + (f", within 1 / 2 sigma {exc['within_1_sigma']:.2f} / "
                            f"{exc['within_2_sigma']:.2f}" if "within_1_sigma" in exc else ""))
    cells = sorted({(r["case"], r["spectrum"], r["rms_rad"]) for r in rows})
    lines.append("case spectrum rms | " + " | ".join(f"{c}: median after (worse, frames)"
                                                      for c in CONDITIONS))
    for case, spectrum, rms in cells:
        parts = []
        for cond in CONDITIONS:
            sel = [r for r in rows if (r["case"], r["spectrum"], r["rms_rad"], r["condition"])
                   == (case, spectrum, rms, cond)]
            if not sel:
                parts.append("-")
                continue
            after = np.array([r["two_photon_after"] for r in sel])
            worse = np.mean([r["two_photon_after"] < r["two_photon_before"] for r in sel])
            frames = np.median([r["frames"] for r in sel])
            parts.append(f"{np.median(after):.2f} ({worse:.2f}, {frames:.0f}) n={len(sel)}")
        lines.append(f"{case} {spectrum} {rms:g} | " + " | ".join(parts))
    return "\n".join(lines)


if __name__ == "__main__":
    main()
