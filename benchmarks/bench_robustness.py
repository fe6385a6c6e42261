"""Robustness of the correction: any strength, any spectrum, on held-out samples (issues 15, 16).

Usage::

    python benchmarks/bench_robustness.py [--n 20] [--cases even layer guide]
        [--spectra recipe smooth tissue] [--rms 0.25 0.5 1.0 1.5 2.2 3.0]
        [--methods one_shot one_shot_even closed_loop hybrid sensorless_same_budget
                   curvature_same_budget sensorless_converged] [--first-seed 7000]
        [--json benchmarks/results/robustness.json] [--figure docs/images/robustness.png]

Everything runs through ``mm_config/reflao_sim.cfg`` in UniMMCore (SLM, three cameras, noise):
the sample is put on the bench through its device properties (``AberrationSpectrum``,
``AberrationRMS_rad``, ``AberrationSeed``, ``AberrationParity``, ``LayerDistance_um``,
``Reflector``), seeds ``first_seed ..`` that no training set uses (training draws come from
``SeedSequence(seed, spawn_key=(i,))`` of seeds 0-200). Cases:

``even``
    Beads on a mirror, a pupil-plane aberration of even modes only (a mirror doubles them and
    cancels the odd ones), mirror network (``--mirror-model``, network2).
``layer``
    Beads on a mirror under a layer 0.5 mm above it, all modes (the paper's planar sample),
    mirror network.
``guide``
    Guide stars and beads in agarose under the same layer, guide-star network
    (``--guide-model``, network3-range: the package's default) with the point-scatterer
    mapping.

Spectra (:mod:`napari_reflao.optics.spectra`): ``recipe`` (the paper's training recipe, tip and
tilt included), ``smooth`` (falling with radial order, no tip/tilt), ``tissue`` (spherical,
astigmatism, coma), ``concentrated`` (85 % of the variance in one or two random modes).
Strengths: RMS wavefront of the sample in radians.

Methods, each from a flat SLM:

``one_shot``
    Three stacks (mirror / guide star at z = -2, 0, +2 um), predictions averaged, correction
    displayed once: 9 camera frames.
``one_shot_even``
    The same three stacks, but only the modes one stack can see are applied (mirror: the even
    modes, ``napari_reflao.correction.visible_modes``): what mirror mode does without a
    two-photon detector (issue 16).
``closed_loop``
    At most 3 iterations (``--loop-iterations``) of that 3-stack estimate (the Corrector's
    loop; mirror mode corrects both halves), stopping when the predicted residual stops
    falling. In guide-star mode the loop corrects the excitation only, so every stack shows the
    same (detection) aberration again.
``closed_loop_both``
    The same loop correcting the detection half as well (``detection=True``): from the second
    stack on, the network sees the *residual* aberration -- the small-residual stacks a
    range-trained network has seen (issue 15, item 4). In mirror mode the same as
    ``closed_loop``.
``closed_loop_watched``
    ``closed_loop_both`` watching the two-photon signal (``Corrector.closed_loop(signal=...)``:
    one two-photon frame before the loop and after every update; an update that lowers the
    measured signal is taken back and ends the loop): what issue 15 item 4 asks -- no kept
    update lowers the signal, the loop ends at or above its first update. Any case (guide stars
    are in fluorescent agarose, the mirror carries beads).
``loop_search``
    ``napari_reflao.correction.loop_and_search`` with its defaults: the watched loop above
    (both halves, at most ``--loop-iterations`` updates), then a calibrated-curvature search of
    Z4-Z21 on the two-photon frames (``N + 2`` a round, 3 rounds, each step kept only if the
    signal rose): what guide stars do with a two-photon detector (issue 15). Any case; the
    true signal after the loop alone is kept beside (``two_photon_after_loop``).
``hybrid``
    ``napari_reflao.correction.hybrid_correct`` with its defaults (issue 16): one stack at
    focus, its even modes applied (both halves), the blind odd modes Z7-Z10 and Z16-Z21
    searched on the two-photon detector's frames (``TwoPhoton``: shot noise, 100 ms frames;
    ``N + 2`` frames per round, 3 rounds), a last stack for the even modes, a guard frame
    before and after; at most 45 frames in all. Mirror cases only.
``sensorless_same_budget``
    Classical modal sensorless AO alone (``2N + 1`` per round, log-parabola, bias 0.7 rad) from
    a flat SLM with the frames the hybrid (guide stars: ``loop_search``) used on the same sample
    (45 if neither ran): the
    lowest modes Z4.. that one round of that budget can hold.
``curvature_same_budget``
    The hybrid's own search (``N + 2``, calibrated curvature) alone, Z4-Z28 from a flat SLM,
    with the same budget: what the network shot adds.
``sensorless_converged``
    Modal sensorless AO over Z4-Z28 (bias 0.7 rad) until a round raises the metric by less
    than 2 % (at most 8 rounds of 51 frames).
``loop_search_45``
    ``loop_search`` within 45 frames in all (``max_frames=45``: two network updates of the
    watched loop, then what is left for the search), the hybrid's budget (issue 25).
``loop_diversity_45``
    The watched loop (two network updates, as ``loop_search_45``), then
    ``loop_and_search(search="diversity")``: the excitation phase fitted to the two-photon
    frames of the beads themselves (Gonsalves' phase diversity with +/- 1 rad of defocus,
    ``napari_reflao.correction.diversity_search``), within 45 frames in all.
``loop_curvature_diversity_45``
    The watched loop, then ``loop_and_search(search="curvature+diversity")``: one curvature
    round, the diversity fit, curvature rounds with what the fit left (the mirror's ``auto``
    after the guide-star loop), within 45 frames in all.
``hybrid_diversity``
    ``hybrid_correct(search="diversity")``: the hybrid's network shots with the phase-diversity
    fit in place of its blind-mode search, 45 frames at most.
``hybrid_curvature_diversity``
    ``hybrid_correct(search="curvature+diversity")``: one round of the hybrid's curvature search
    of the blind modes (13 frames), then the diversity fit of every mode, then (since session
    20) curvature rounds with what the fit left of the 45 frames: what ``search="auto"``, the
    default, runs on a mirror. ``hybrid`` is the curvature search alone (the default before).
``<method>+refine``
    ``one_shot``, ``one_shot_even``, ``closed_loop_watched``, ``loop_search``,
    ``loop_search_45``, ``hybrid`` or a diversity method with every estimate refined: the
    forward model fitted to the stacks the method took, started from the network
    (``Corrector(refine=...)``, issue 25); the same frames.

Figures of merit, from the bench's true optics (:class:`napari_reflao.truth.BenchTruth`): the
two-photon signal of a fluorescent plane relative to diffraction limited (tilt-invariant; what
the paper validates with) and the on-axis Strehl ratio, before and after; per cell the median
and quartiles, the fraction of samples made worse (two-photon after < before) and the frames
used (camera frames; two-photon frames once a method takes them).

Noise: before each method on a sample the bench's noise generator restarts from the sample's
seed (common random numbers), so methods compared on a sample draw the same noise, and a
method re-run on a sample takes the same frames whatever ran before it; each result records
its ``noise_seed``. Results without one (before 2026-12-25) drew one stream through the whole
run, so there the same method on the same sample differed between runs by its noise draws.

The run is resumable: every finished sample is written to the JSON at once (atomically), and a
re-run skips what the file holds for the same settings. ``--summary-only`` re-reads the JSON
and rewrites the figure and the table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
Z_OFFSETS_UM = (-2.0, 0.0, 2.0)
CASES = {  # name: (Reflector, AberrationParity, LayerDistance_um, network role)
    "even": ("Beads on mirror", "Even", 0.0, "mirror"),
    "layer": ("Beads on mirror", "All", 500.0, "mirror"),
    "guide": ("Beads in agarose", "All", 500.0, "guide"),
}
SPECTRA = ("recipe", "smooth", "tissue", "concentrated")
STRENGTHS_RAD = (0.25, 0.5, 1.0, 1.5, 2.2, 3.0)
METHODS = ("one_shot", "one_shot_even", "closed_loop", "closed_loop_both", "closed_loop_watched",
           "loop_search", "hybrid",
           "sensorless_same_budget", "curvature_same_budget", "sensorless_converged",
           "loop_search_45", "one_shot+refine", "one_shot_even+refine",
           "closed_loop_watched+refine", "loop_search+refine", "loop_search_45+refine",
           "hybrid+refine", "loop_diversity_45", "hybrid_diversity", "loop_diversity_45+refine",
           "hybrid_diversity+refine", "hybrid_curvature_diversity",
           "hybrid_curvature_diversity+refine", "hybrid_z3", "hybrid_z3+refine",
           "loop_curvature_diversity_45", "loop_curvature_diversity_45+refine")
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "robustness.json"
DEFAULT_FIGURE = ROOT / "docs" / "images" / "robustness.png"
REFINE = "+refine"  # a method with the corrector's estimates refined (issue 25)
TWO_PHOTON_METHODS = ("hybrid", "sensorless_same_budget", "curvature_same_budget",
                      "sensorless_converged")
HYBRID_BUDGET = 45  # frames in all (issue 16)
LOOP_ITERATIONS = 3  # updates a closed loop may make (default of --loop-iterations)


def _key(case: str, spectrum: str, rms: float, seed: int) -> str:
    return f"{case}/{spectrum}/{rms:g}/{seed}"


class Rig:
    """The simulated rig, a sample put on it through the bench's properties, and its truth."""

    def __init__(self, config: str) -> None:
        from napari_reflao.acquisition import from_config
        from napari_reflao.devices import bench_of
        from napari_reflao.truth import BenchTruth

        self.mic = from_config(config)
        self.core, self.label = self.mic.core, self.mic.bench
        self.bench = bench_of(self.core)
        self.truth = BenchTruth(self.bench)
        self.fine = BenchTruth(self.bench, pupil_size_px=256)  # for patterns N cannot sample

    def set_sample(self, case: str, spectrum: str, rms: float, seed: int,
                   pupil_px: int = 128) -> None:
        """Put the sample on the bench, rendered on a ``pupil_px`` pupil grid."""
        self.core.setProperty(self.label, "AberrationRMS_rad", 0.0)
        self.core.setProperty(self.label, "PupilSize_px", int(pupil_px))
        self._set_sample(case, spectrum, rms, seed)

    def _set_sample(self, case: str, spectrum: str, rms: float, seed: int) -> None:
        reflector, parity, distance, _ = CASES[case]
        c, lab = self.core, self.label
        c.setProperty(lab, "AberrationRMS_rad", 0.0)  # no layer while the others change
        c.setProperty(lab, "AberrationScale", 0.0)
        c.setProperty(lab, "Reflector", reflector)
        c.setProperty(lab, "AberrationParity", parity)
        c.setProperty(lab, "LayerDistance_um", float(distance))
        c.setProperty(lab, "AberrationSpectrum", spectrum.capitalize())
        c.setProperty(lab, "AberrationSeed", int(seed))
        c.setProperty(lab, "MirrorZ_um", 0.0)
        c.setProperty(lab, "AberrationRMS_rad", float(rms))

    def focus(self, exc_rad: Any, *, system: bool = True) -> tuple[float, float]:
        """(Strehl, two-photon signal) of the true excitation focus with ``exc_rad`` shown.

        ``exc_rad`` is the microscope's record: the system correction it shows beneath
        (``Microscope.use_rig``) is added unless ``system=False`` (the rig untouched).
        """
        from napari_reflao.optics.forward import PhaseStepError

        if system and self.mic.system_exc_rad.any():
            exc_rad = self.mic.exc_shown(exc_rad)
        try:
            t = self.truth(exc_rad)
        except PhaseStepError:
            t = self.fine(exc_rad)
        return t.strehl, t.two_photon


def _sensorless_alone(rig: Rig, method: str, budget: int) -> None:
    """Sensorless AO from a flat SLM on the two-photon detector's frames (see the docstring)."""
    from napari_reflao.correction._hybrid import DEFAULT_CURVATURE
    from napari_reflao.correction._search import curvature_sensorless
    from napari_reflao.correction._sensorless import modal_sensorless
    from napari_reflao.correction._twophoton import TwoPhotonSignal

    signal = TwoPhotonSignal(rig.mic)
    n = 28
    if method == "sensorless_same_budget":
        # one round of 2N + 1 plus the accept check must fit: N = (budget - 2) // 2 modes
        modes = list(range(4, min(n, 3 + (budget - 2) // 2) + 1))
        res = modal_sensorless(signal, n, modes, bias_rad=0.7, rounds=1)
    elif method == "curvature_same_budget":
        k = np.full(n, np.nan)
        for j, v in DEFAULT_CURVATURE.items():
            k[j - 1] = v
        res = curvature_sensorless(signal, k, n, list(range(4, n + 1)), bias_rad=0.7,
                                   rounds=8, max_measurements=budget)
    else:  # converged: rounds until the metric stops rising by 2 %
        start = None
        for _ in range(8):
            res = modal_sensorless(signal, n, bias_rad=0.7, rounds=1, start_rad=start)
            start = res.correction_rad
            if res.metric_history[-1] < 1.02 * res.metric_history[0]:
                break
    rig.mic.display(res.correction_rad, None)  # the search may end on a rejected probe


def run_method(rig: Rig, corrector: Any, method: str, row: dict[str, Any] | None = None,
               loop_iterations: int = LOOP_ITERATIONS,
               search_min_gain: float | None = None) -> dict[str, Any]:
    """One method from a flat SLM; the true focus after it and every frame it took.

    The frames are the microscope's own counts (camera frames of every stack, two-photon
    frames); ``rig_time_s`` is what a real rig needs for them at the devices' stated times
    (SLM settle, camera exposure, 100 ms two-photon frames, 20 ms per axial move).
    """
    if method.endswith(REFINE):
        corrector.use_refinement(True)
        corrector.last_applied = None
        try:
            out = run_method(rig, corrector, method[: -len(REFINE)], row, loop_iterations,
                             search_min_gain)
        finally:
            corrector.use_refinement(False)
        fit = None if corrector.last_applied is None else corrector.last_applied.refinement
        if fit is not None:  # the refinement of the estimate left displayed
            out["refinement"] = {"reduced_chi2": fit.reduced_chi2, "iterations": fit.iterations,
                                 "stopped_by": fit.stopped_by, "elapsed_s": fit.elapsed_s}
        return out
    rig.mic.display(None, None)
    before = rig.mic.counts
    t0 = time.perf_counter()
    extra: dict[str, Any] = {}
    if method == "one_shot":
        corrector.correct(list(Z_OFFSETS_UM))
    elif method == "one_shot_even":
        from napari_reflao.correction._hybrid import apply_visible

        est = corrector.estimate(corrector.acquire(list(Z_OFFSETS_UM)))
        extra["left_alone"] = list(apply_visible(corrector, est)[1])
    elif method.startswith("closed_loop"):
        # the true two-photon signal after every update the loop keeps (issue 15, item 4: no
        # update may lower it); judged on the bench's truth, not counted as frames
        trace: list[float] = []
        signal = None
        if method == "closed_loop_watched":
            from napari_reflao.correction._twophoton import TwoPhotonSignal

            tps, shown = TwoPhotonSignal(rig.mic), []

            def signal() -> float:  # every state the loop displays and measures, on the truth
                shown.append(rig.focus(rig.mic.exc_rad)[1])
                return tps.snap()

        res = corrector.closed_loop(
            loop_iterations, z_offsets_um=list(Z_OFFSETS_UM),
            detection=None if method == "closed_loop" else True,
            progress=lambda _done, _most: trace.append(rig.focus(rig.mic.exc_rad)[1]),
            signal=signal,
        )
        extra["two_photon_per_update"] = trace
        extra["updates_kept"] = res.iterations
        extra["stopped_by"] = res.stopped_by
        if signal is not None:
            extra["two_photon_per_state_shown"] = shown[1:]  # [0] is the flat start
    elif method in ("hybrid", "hybrid_diversity", "hybrid_curvature_diversity", "hybrid_z3"):
        from napari_reflao.correction._hybrid import hybrid_correct
        from napari_reflao.correction._twophoton import TwoPhotonSignal

        search = {"hybrid": "curvature", "hybrid_diversity": "diversity",
                  "hybrid_curvature_diversity": "curvature+diversity",
                  "hybrid_z3": "curvature"}[method]
        # hybrid_z3: each network shot reads three stacks, the mirror at -2, 0, +2 um (9 frames)
        z = list(Z_OFFSETS_UM) if method == "hybrid_z3" else None
        res = hybrid_correct(corrector, TwoPhotonSignal(rig.mic), max_frames=HYBRID_BUDGET,
                             search=search, z_offsets_um=z)
        extra["search_frames"] = res.search.measurements
    elif method in ("loop_diversity_45", "loop_curvature_diversity_45"):
        from napari_reflao.correction._hybrid import loop_and_search
        from napari_reflao.correction._twophoton import TwoPhotonSignal

        res = loop_and_search(corrector, TwoPhotonSignal(rig.mic), loop_iterations=2,
                              z_offsets_um=list(Z_OFFSETS_UM),
                              search=("diversity" if method == "loop_diversity_45"
                                      else "curvature+diversity"),
                              max_frames=HYBRID_BUDGET)
        assert res.loop is not None
        fits = getattr(res.search, "fits", [])
        extra.update(updates_kept=res.loop.iterations, stopped_by=res.loop.stopped_by,
                     search_frames=res.search.measurements,
                     two_photon_after_loop=rig.focus(res.loop.correction_rad)[1],
                     fit_s=[f.elapsed_s for f in fits])
    elif method in ("loop_search", "loop_search_45"):
        from napari_reflao.correction._hybrid import loop_and_search
        from napari_reflao.correction._twophoton import TwoPhotonSignal

        res = loop_and_search(corrector, TwoPhotonSignal(rig.mic),
                              loop_iterations=loop_iterations, z_offsets_um=list(Z_OFFSETS_UM),
                              min_gain=search_min_gain,
                              max_frames=HYBRID_BUDGET if method == "loop_search_45" else None)
        assert res.loop is not None
        extra.update(updates_kept=res.loop.iterations, stopped_by=res.loop.stopped_by,
                     search_frames=res.search.measurements,
                     two_photon_after_loop=rig.focus(res.loop.correction_rad)[1])
    elif method in TWO_PHOTON_METHODS:
        budget = HYBRID_BUDGET
        for done in ("hybrid", "loop_search"):  # the frames the method it is set against used
            if row is not None and done in row:
                budget = int(row[done]["frames"])
                break
        _sensorless_alone(rig, method, budget)
        extra["budget"] = budget
    else:
        raise ValueError(f"unknown method {method!r}")
    wall = time.perf_counter() - t0
    used = rig.mic.counts - before
    s, t = rig.focus(rig.mic.exc_rad)
    return {"strehl_after": s, "two_photon_after": t,
            "camera_frames": used.camera_frames, "two_photon_frames": used.two_photon_frames,
            "frames": used.frames, "rig_time_s": rig.mic.rig_time_s(used), "wall_s": wall,
            **extra}


def run_sample(rig: Rig, corrector: Any, row: dict[str, Any] | None, methods: list[str],
               sample: tuple[str, str, float, int],
               loop_iterations: int = LOOP_ITERATIONS,
               search_min_gain: float | None = None) -> dict[str, Any]:
    """The methods not yet run on one sample (``row``: what an earlier run measured, or None).

    A sample whose phase (with the mirror's defocus at z = +/-2 um) changes by more than pi
    between pixels of the bench's 128 px pupil grid cannot be simulated there: it is rendered
    on a 256 px grid (4x the cost), as a finer-sampled optics of the same rig, and on 512 px
    (16x) where a correction at full strength (~6 rad RMS) outgrows 256 too.
    """
    from napari_reflao.optics.forward import PhaseStepError

    case, spectrum, rms, seed = sample
    for pupil_px in (128, 256, 512):
        try:
            rig.set_sample(case, spectrum, rms, seed, pupil_px)
            out = dict(row) if row is not None else None
            if out is None:
                s0, t0 = rig.focus(None, system=False)  # the rig as it is
                out = {"case": case, "spectrum": spectrum, "rms_rad": rms, "seed": seed,
                       "strehl_before": s0, "two_photon_before": t0}
            for m in methods:
                if m.removesuffix(REFINE).startswith("hybrid") and CASES[case][3] != "mirror":
                    continue  # the hybrid is mirror mode's (issue 16); guide: loop_search
                # common random numbers: each method's frames draw the same noise on this
                # sample, whatever ran before it (in this run or another); a result without
                # "noise_seed" (before 2026-12-25) drew on one stream through the whole run
                rig.bench.reseed(seed)
                out[m] = run_method(rig, corrector, m, out, loop_iterations, search_min_gain)
                out[m]["pupil_px"] = pupil_px
                out[m]["noise_seed"] = seed
            return out
        except PhaseStepError:
            if pupil_px == 512:
                raise
    raise AssertionError("unreachable")


def _load(path: Path) -> dict[str, Any]:
    if path.exists():
        return json.loads(path.read_text())
    return {"rows": {}}


def _save(path: Path, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1, default=float) + "\n")
    os.replace(tmp, path)


def summarise(result: dict[str, Any]) -> dict[str, Any]:
    """Per (case, spectrum, strength, method): medians, quartiles, fraction made worse, frames."""
    cells: dict[str, dict[str, Any]] = {}
    groups: dict[tuple[str, str, float], list[dict[str, Any]]] = {}
    for row in result["rows"].values():
        groups.setdefault((row["case"], row["spectrum"], row["rms_rad"]), []).append(row)
    for (case, spectrum, rms), rows in sorted(groups.items()):
        before = np.array([r["two_photon_before"] for r in rows])
        cell: dict[str, Any] = {
            "n": len(rows),
            "two_photon_before": _stats(before),
            "strehl_before": _stats(np.array([r["strehl_before"] for r in rows])),
        }
        for m in result.get("methods", METHODS):
            got = [r for r in rows if m in r]
            if not got:
                continue
            after = np.array([r[m]["two_photon_after"] for r in got])
            b = np.array([r["two_photon_before"] for r in got])
            cell[m] = {
                "n": len(got),
                "two_photon_after": _stats(after),
                "strehl_after": _stats(np.array([r[m]["strehl_after"] for r in got])),
                "fraction_worse": float(np.mean(after < b)),
                "frames_median": float(np.median([r[m]["frames"] for r in got])),
                "frames_max": int(max(r[m]["frames"] for r in got)),
                "two_photon_frames_median": float(np.median([r[m].get("two_photon_frames", 0)
                                                             for r in got])),
            }
            if all("rig_time_s" in r[m] for r in got):
                cell[m]["rig_time_s_median"] = float(np.median([r[m]["rig_time_s"]
                                                                for r in got]))
            if m.startswith("closed_loop") or m == "loop_search":
                cell[m].update(_loop_checks(got, m))
            if m == "loop_search":
                cell[m]["two_photon_after_loop"] = _stats(
                    np.array([r[m]["two_photon_after_loop"] for r in got]))
        cells[f"{case}/{spectrum}/{rms:g}"] = cell
    return cells


def _loop_checks(rows: list[dict[str, Any]], method: str = "closed_loop") -> dict[str, Any]:
    """Issue 15, item 4: does any loop update lower the two-photon signal, and does the loop end
    at or above the one-shot correction of the same sample?

    ``fraction_update_lowers``: samples where some displayed update left a lower two-photon
    signal than the state before it (the flat SLM before the first); ``largest_update_drop``:
    the largest such drop (signal units, 0 if none). ``fraction_below_one_shot`` and
    ``median_minus_one_shot``: the loop's final signal against one shot's (rows with both).
    """
    out: dict[str, Any] = {}
    traced = [r for r in rows if "two_photon_per_update" in r[method]]
    if traced:
        drops = []
        for r in traced:
            seq = [r["two_photon_before"], *r[method]["two_photon_per_update"]]
            drops.append(max([0.0, *(a - b for a, b in itertools.pairwise(seq))]))
        out["fraction_update_lowers"] = float(np.mean(np.array(drops) > 0))
        out["largest_update_drop"] = float(max(drops))
    both = [r for r in rows if "one_shot" in r]
    if both:
        d = np.array([r[method]["two_photon_after"] - r["one_shot"]["two_photon_after"]
                      for r in both])
        out["fraction_below_one_shot"] = float(np.mean(d < 0))
        out["median_minus_one_shot"] = float(np.median(d))
        out["worst_minus_one_shot"] = float(d.min())
    return out


def _stats(x: np.ndarray) -> dict[str, float]:
    q1, med, q3 = np.quantile(x, [0.25, 0.5, 0.75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3)}


def frames_figure(result: dict[str, Any], path: Path) -> None:
    """Two-photon signal after against every frame used: one panel per cell, a point per method.

    What issue 16 asks of a method: the target region (>= 0.8 after, <= 45 frames) is shaded;
    bars are the quartiles over the cell's samples, the grey line the median before.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = result["summary"]
    methods = result.get("methods", METHODS)
    keys = [k for k in cells if any(m in cells[k] for m in TWO_PHOTON_METHODS)]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.8), squeeze=False,
                             sharey=True)
    colours = {"one_shot": "C0", "one_shot_even": "C9", "closed_loop": "C1", "hybrid": "C2",
               "sensorless_same_budget": "C3", "curvature_same_budget": "C5",
               "sensorless_converged": "C4"}
    for ax, k in zip(axes[0], keys, strict=True):
        cell = cells[k]
        ax.fill_between([1, HYBRID_BUDGET], 0.8, 1.02, color="C2", alpha=0.12, lw=0,
                        label="target")
        ax.axhline(cell["two_photon_before"]["median"], color="0.5", lw=1, ls=":")
        for m in methods:
            if m not in cell:
                continue
            a = cell[m]["two_photon_after"]
            x = max(cell[m]["frames_median"], 1)
            ax.errorbar([x], [a["median"]], yerr=[[a["median"] - a["q1"]], [a["q3"] - a["median"]]],
                        fmt="o", color=colours.get(m, "k"), capsize=3, label=m)
        case, spectrum, rms = k.split("/")
        ax.set_title(f"{case}, {spectrum}, {rms} rad RMS (n = {cell['n']})", fontsize=9)
        ax.set_xscale("log")
        ax.set_xlim(5, 600)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("frames in all (camera + two-photon)")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("two-photon signal of a plane after\n(median, quartiles; dotted: before)")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure(result: dict[str, Any], path: Path) -> None:
    """Two-photon signal after against strength: one panel per case, a line per method/spectrum.

    A run with two-photon methods (issue 16) draws :func:`frames_figure` instead, unless it
    has ``loop_search``, whose question is strength (issue 15), not a frame budget.
    """
    methods = result.get("methods", ())
    if any(m in TWO_PHOTON_METHODS for m in methods) and "loop_search" not in methods:
        frames_figure(result, path)
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = result["summary"]
    cases = [c for c in CASES if any(k.startswith(c + "/") for k in cells)]
    fig, axes = plt.subplots(1, len(cases), figsize=(5 * len(cases) + 2.5, 4), squeeze=False,
                             sharey=True)  # + the legend beside the last panel
    styles = {"recipe": "-", "smooth": "--", "tissue": ":", "concentrated": "-."}
    colours = {"before": "0.6", "one_shot": "C0", "closed_loop": "C1", "closed_loop_both": "C6",
               "closed_loop_watched": "C7", "loop_search": "C8", "hybrid": "C2",
               "one_shot_even": "C9", "sensorless_same_budget": "C3",
               "curvature_same_budget": "C5", "sensorless_converged": "C4",
               "loop_search_45": "C8", "loop_search_45+refine": "black",
               "one_shot+refine": "navy", "one_shot_even+refine": "teal",
               "closed_loop_watched+refine": "dimgrey", "loop_search+refine": "darkgreen",
               "hybrid+refine": "darkred"}
    for ax, case in zip(axes[0], cases, strict=True):
        for spectrum in SPECTRA:
            keys = sorted((float(k.split("/")[2]), k) for k in cells
                          if k.startswith(f"{case}/{spectrum}/"))
            if not keys:
                continue
            x = [r for r, _ in keys]
            ax.plot(x, [cells[k]["two_photon_before"]["median"] for _, k in keys],
                    styles[spectrum], color=colours["before"], lw=1)
            for m in result.get("methods", METHODS):
                ys = [cells[k][m]["two_photon_after"]["median"] if m in cells[k] else np.nan
                      for _, k in keys]
                ax.plot(x, ys, styles[spectrum], color=colours.get(m, "k"), marker="o", ms=3,
                        label=f"{m}, {spectrum}")
                if m == "loop_search":  # the same run's loop before its search
                    ys = [cells[k][m]["two_photon_after_loop"]["median"] if m in cells[k]
                          else np.nan for _, k in keys]
                    ax.plot(x, ys, styles[spectrum], color=colours[m], alpha=0.4, marker="x",
                            ms=3, label=f"{m}: its loop alone, {spectrum}")
        ax.axhline(0.8, color="k", lw=0.5, ls="-.")
        ax.set_title({"even": "mirror, even modes, pupil plane", "layer": "mirror, 0.5 mm layer",
                      "guide": "guide stars, 0.5 mm layer"}[case])
        ax.set_xlabel("sample aberration, RMS (rad)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("two-photon signal of a plane (median; grey: before)")
    # beside the panels: with loop_search's extra lines a legend inside would hide the curves
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def compare_figure(baseline: dict[str, Any], result: dict[str, Any], path: Path) -> None:
    """Two runs side by side (e.g. the recipe network against the range-trained one).

    One panel per (case, spectrum): the median two-photon signal after each method against
    strength, dashed for the baseline run, solid for this one; grey the median before; bars the
    quartiles of this run.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    new, old = result["summary"], baseline["summary"]
    panels = sorted({tuple(k.split("/")[:2]) for k in new})
    methods = [m for m in result.get("methods", METHODS) if m not in TWO_PHOTON_METHODS]
    colours = {"one_shot": "C0", "closed_loop": "C1", "closed_loop_both": "C6",
               "closed_loop_watched": "C7", "one_shot_even": "C9"}
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False,
                             sharey=True)
    name_new = result["settings"].get("guide_model"), result["settings"].get("mirror_model")
    name_old = baseline["settings"].get("guide_model"), baseline["settings"].get("mirror_model")
    for ax, (case, spectrum) in zip(axes[0], panels, strict=True):
        keys = sorted((float(k.split("/")[2]), k) for k in new
                      if k.startswith(f"{case}/{spectrum}/"))
        x = [r for r, _ in keys]
        ax.plot(x, [new[k]["two_photon_before"]["median"] for _, k in keys], color="0.6",
                lw=1, label="before")
        for m in methods:
            ys_old = [old[k][m]["two_photon_after"]["median"] if k in old and m in old[k]
                      else np.nan for _, k in keys]
            if not all(np.isnan(ys_old)):  # a method the baseline run did not have: no line
                ax.plot(x, ys_old, "--", color=colours.get(m, "k"), lw=1,
                        label=f"{m}, baseline")
            if all(m in new[k] for _, k in keys):
                a = [new[k][m]["two_photon_after"] for _, k in keys]
                med = np.array([v["median"] for v in a])
                err = [med - [v["q1"] for v in a], [v["q3"] for v in a] - med]
                ax.errorbar(x, med, yerr=err, fmt="-o", ms=3, capsize=2,
                            color=colours.get(m, "k"), label=m)
        ax.axhline(0.8, color="k", lw=0.5, ls="-.")
        ax.set_title(f"{case}, {spectrum}", fontsize=9)
        ax.set_xlabel("sample aberration, RMS (rad)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    role = 0 if panels and CASES[panels[0][0]][3] == "guide" else 1
    axes[0][0].set_ylabel(f"two-photon signal after (median, quartiles)\nsolid: {name_new[role]}, "
                          f"dashed: {name_old[role]}")
    legend: dict[str, Any] = {}  # every panel's lines: a method may be missing from the last
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(lab, h)
    axes[0][-1].legend(legend.values(), legend.keys(), fontsize=6, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(result: dict[str, Any]) -> str:
    """Markdown table: before -> after (median, [quartiles]), fraction worse, frames."""
    methods = result.get("methods", METHODS)
    lines = ["| case | spectrum | RMS (rad) | n | two-photon before | "
             + " | ".join(f"{m} after (worse, frames)" for m in methods) + " |",
             "|---|---|---|---|---|" + "---|" * len(methods)]
    for k, cell in result["summary"].items():
        case, spectrum, rms = k.split("/")
        b = cell["two_photon_before"]
        row = f"| {case} | {spectrum} | {rms} | {cell['n']} | {b['median']:.2f} |"
        for m in methods:
            if m not in cell:
                row += " |"
                continue
            a = cell[m]["two_photon_after"]
            row += (f" {a['median']:.2f} [{a['q1']:.2f}, {a['q3']:.2f}] "
                    f"({100 * cell[m]['fraction_worse']:.0f} %, {cell[m]['frames_median']:.0f}) |")
        lines.append(row)
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--n", type=int, default=20, help="held-out samples per cell")
    p.add_argument("--first-seed", type=int, default=7000)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--spectra", nargs="+", default=list(SPECTRA), choices=list(SPECTRA))
    p.add_argument("--rms", type=float, nargs="+", default=list(STRENGTHS_RAD),
                   help="sample strengths, RMS wavefront in radians")
    p.add_argument("--methods", nargs="+", default=None, choices=list(METHODS),
                   help="methods to run (default: all; with --summary-only: those the JSON has)")
    p.add_argument("--mirror-model", default="network2")
    p.add_argument("--guide-model", default="network3-range",
                   help="guide-star network (default: the package's, DEFAULT_MODELS; network3 "
                        "until 2026-12-25)")
    p.add_argument("--loop-iterations", type=int, default=LOOP_ITERATIONS,
                   help="most updates of the closed loops (default 3)")
    p.add_argument("--search-min-gain", type=float, default=None, metavar="F",
                   help="loop_search: stop its search after a round that raised the measured "
                        "signal by less than F (e.g. 0.02; default: all 3 rounds)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--json", default=str(DEFAULT_JSON))
    p.add_argument("--figure", default=None,
                   help="the figure (default: docs/images/robustness.png for the default JSON, "
                        "else beside the JSON with its name: a pilot run leaves the docs' alone)")
    p.add_argument("--summary-only", action="store_true",
                   help="only re-summarise the JSON and redraw the figure")
    p.add_argument("--baseline", default=None, metavar="JSON",
                   help="another run's JSON (e.g. the recipe network's): the figure compares "
                        "the two, dashed the baseline")
    args = p.parse_args()
    path = Path(args.json)
    if args.figure is None:
        args.figure = str(DEFAULT_FIGURE if path.resolve() == DEFAULT_JSON.resolve()
                          else path.with_suffix(".png"))
    result = _load(path)
    settings = {"mirror_model": args.mirror_model, "guide_model": args.guide_model,
                "z_offsets_um": list(Z_OFFSETS_UM), "config": Path(args.config).name}
    if args.loop_iterations != LOOP_ITERATIONS:  # the runs before this option made 3
        if args.loop_iterations < 1:
            p.error("--loop-iterations must be at least 1")
        settings["loop_iterations"] = args.loop_iterations
    if args.search_min_gain is not None:  # the runs before this option searched all rounds
        settings["search_min_gain"] = args.search_min_gain
    if result.get("settings", settings) != settings:
        raise SystemExit(f"{path} holds a run with other settings ({result['settings']}): "
                         "pass another --json, or delete it")
    result["settings"] = settings
    if args.methods is None:
        args.methods = [] if args.summary_only else list(METHODS)
    result["methods"] = sorted(set(result.get("methods", [])) | set(args.methods),
                               key=lambda m: METHODS.index(m))
    if not args.summary_only:
        import torch

        from napari_reflao.correction import Corrector

        torch.set_num_threads(args.threads)
        rig = Rig(args.config)
        result["machine"] = (f"{platform.node()} {platform.processor() or platform.machine()}, "
                             f"{os.cpu_count()} CPUs")
        result["date"] = time.strftime("%Y-%m-%d")
        t_start = time.perf_counter()
        try:
            nets = {}
            if {"even", "layer"} & set(args.cases):
                nets["mirror"] = Corrector.from_model(rig.mic, args.mirror_model, mode="mirror")
            if "guide" in args.cases:
                nets["guide"] = Corrector.from_model(rig.mic, args.guide_model,
                                                     mode="guide_star", mapping="point")
            for case in args.cases:
                for spectrum in args.spectra:
                    for rms in args.rms:
                        for seed in range(args.first_seed, args.first_seed + args.n):
                            key = _key(case, spectrum, rms, seed)
                            row = result["rows"].get(key)
                            todo = [m for m in args.methods if row is None or m not in row]
                            if not todo:
                                continue
                            row = run_sample(rig, nets[CASES[case][3]], row, todo,
                                             (case, spectrum, rms, seed), args.loop_iterations,
                                             args.search_min_gain)
                            result["rows"][key] = row
                            _save(path, result)
                        print(f"{case} {spectrum} {rms:g} rad: done "
                              f"({time.perf_counter() - t_start:.0f} s)", flush=True)
        finally:
            rig.mic.close()
    result["summary"] = summarise(result)
    _save(path, result)
    if args.baseline is not None:
        baseline = json.loads(Path(args.baseline).read_text())
        baseline["summary"] = summarise(baseline)
        compare_figure(baseline, result, Path(args.figure))
    else:
        figure(result, Path(args.figure))
    print(table(result))


if __name__ == "__main__":
    main()
