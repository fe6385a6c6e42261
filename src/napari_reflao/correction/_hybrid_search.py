"""The two-photon searches the hybrid corrections run: which one, the frames it needs, running it.

:func:`~napari_reflao.correction.hybrid_correct` (a mirror: the blind odd modes) and
:func:`~napari_reflao.correction.loop_and_search` (guide stars: what the watched loop left) each
end in one of :data:`SEARCHES` on the two-photon detector's frames. Here: the choice
``search="auto"`` makes (:func:`auto_search`), the least frames a search and a hybrid can run in
(:func:`search_min_frames`, :func:`hybrid_min_frames`, :func:`loop_and_search_min_frames`), the
curvature the searches step with (:data:`DEFAULT_CURVATURE`, :func:`rig_curvature`), every
argument checked before the first frame, and the dispatch itself (``_search``), which chains the
curvature round, the phase-diversity fit and the curvature rounds of ``"curvature+diversity"``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.correction._search import (
    CurvatureCalibration,
    curvature_sensorless,
    model_sensorless,
)
from napari_reflao.correction._sensorless import SensorlessResult, modal_sensorless

if TYPE_CHECKING:
    from napari_reflao.correction._network import Corrector
    from napari_reflao.correction._twophoton import TwoPhotonSignal

__all__ = [
    "DEFAULT_CURVATURE",
    "MIRROR_SEARCH",
    "SEARCHES",
    "auto_search",
    "curvature_span",
    "hybrid_min_frames",
    "loop_and_search_min_frames",
    "rig_curvature",
    "search_min_frames",
]

SEARCHES = ("auto", "curvature", "modal", "model", "diversity", "curvature+diversity")
"""Sensorless searches :func:`hybrid_correct` can run (``N + 1`` with a calibrated curvature,
``2N + 1`` modal, model-based least squares, and two-photon phase diversity: the excitation
phase fitted to the bead images themselves, :func:`~napari_reflao.correction.diversity_search`,
2 frames a round; ``"curvature+diversity"``: one round of the curvature search of the searched
modes first, to bring what a mirror hides into the fit's reach, then the diversity fit, then the
curvature search again with the frames the fit left; ``"auto"``: :func:`auto_search`)."""

MIRROR_SEARCH = "curvature+diversity"
"""What ``search="auto"`` runs on a mirror: chosen on pilot samples (seeds 9001-9008, beads on
a mirror under a layer 0.5 mm above it, recipe and concentrated spectra, 1.0 / 1.5 / 2.2 rad):
paired against the curvature search it gained +0.009 at 1 rad (7 of 8 samples better in both
families), +0.195 for the concentrated family at 1.5 rad and +0.08 at 2.2 rad, and lost 0.002
for the recipe at 1.5 and 2.2 rad (docs/benchmarks.md reports it on held-out samples)."""

DEFAULT_CURVATURE: dict[int, float] = {
    4: 1.86, 5: 1.42, 6: 1.42, 7: 1.76, 8: 1.76, 9: 1.44, 10: 1.44,
    11: 2.00, 12: 1.86, 13: 1.86, 14: 1.48, 15: 1.48,
    16: 1.93, 17: 1.93, 18: 1.80, 19: 1.80, 20: 1.42, 21: 1.42,
    22: 2.12, 23: 2.02, 24: 2.02, 25: 1.81, 26: 1.81, 27: 1.40, 28: 1.40,
}
"""Curvature ``k_j`` of ``log(two-photon signal)`` per rad^2, Z4-Z28, calibrated once on the
simulated rig (:func:`calibrate_curvature`: flat SLM, unaberrated bench with typical
imperfections, beads on the mirror, bias 0.7 rad, no noise; the two modes of a cos/sin pair
agree to 0.3 % and are averaged). The same calibration at the optimum of a 1 rad layer 0.5 mm
above the mirror, or with shot noise, gives values within 3 %; a 1 rad bias gives 5-15 % less
(the metric is not exactly Gaussian). A property of the objective's pupil and the metric, not of
the sample: recalibrate on a rig with :func:`calibrate_curvature` (51 frames) and pass it."""


def rig_curvature(corrector: Any) -> dict[int, float]:
    """The curvature ``k_j`` (per rad^2) the searches use on ``corrector``'s rig.

    :data:`DEFAULT_CURVATURE` (the simulator's typical rig), with each mode the corrector's
    rig profile measured (:attr:`RigProfile.two_photon_curvature
    <napari_reflao.optics.RigProfile.two_photon_curvature>`, ``reflao calibrate rig`` with a
    two-photon detector) replaced by the measured value.
    """
    rig = getattr(corrector, "rig", None)
    measured = None if rig is None else rig.two_photon_curvature
    return {**DEFAULT_CURVATURE, **(measured or {})}


def curvature_span(curvature: dict[int, float]) -> tuple[float, float] | None:
    """Least and largest ratio of measured curvatures to :data:`DEFAULT_CURVATURE` (or None).

    What a report says of a rig's measured two-photon curvature (``{noll: k_j}``, per rad^2):
    how far it lies from the simulator's typical rig over the modes both have.
    """
    ratio = [k / DEFAULT_CURVATURE[j] for j, k in curvature.items() if j in DEFAULT_CURVATURE]
    return (min(ratio), max(ratio)) if ratio else None


def _curvature_vector(curvature: CurvatureCalibration | dict[int, float] | np.ndarray | None,
                      n_modes: int) -> np.ndarray:
    if curvature is None:
        curvature = DEFAULT_CURVATURE
    if isinstance(curvature, CurvatureCalibration):
        return curvature.vector(n_modes)
    if isinstance(curvature, dict):
        k = np.full(n_modes, np.nan)
        for j, v in curvature.items():
            if 1 <= int(j) <= n_modes:
                k[int(j) - 1] = float(v)
        return k
    return np.asarray(curvature, dtype=float)


def auto_search(mode: str, max_frames: int | None, n_planes: int, n_stacks: int,
                n_modes_searched: int, *, guard: bool = True, final_shot: bool = True) -> str:
    """The search ``search="auto"`` runs (decided before the first frame).

    On a mirror :data:`MIRROR_SEARCH` (one curvature round, the two-photon phase-diversity fit
    of the bead images, the curvature search with what the fit left), where ``max_frames``
    holds one round of it; otherwise, and in guide-star mode (the stack sees every mode), the
    curvature search. Should the detector's frames not be on the model's focal grid, the
    diversity fit is skipped and the curvature search takes its frames
    (:attr:`~napari_reflao.correction.HybridResult.search_name` says so).
    """
    if mode != "mirror":
        return "curvature"
    if max_frames is not None and int(max_frames) < hybrid_min_frames(
            n_planes, n_stacks, n_modes_searched, search=MIRROR_SEARCH, guard=guard,
            final_shot=final_shot):
        return "curvature"
    return MIRROR_SEARCH


def search_min_frames(search: str, n_modes_searched: int) -> int:
    """Least two-photon frames one round of a search of ``n_modes_searched`` modes takes.

    ``"curvature"``: the first frame, one probe a mode, the curvature-scale probe and the
    accept frame (``N + 3``; with fewer the search ends before its first round). ``"model"``:
    the first frame, one probe a mode and the fitted optimum (``N + 2``). ``"modal"``: the first
    frame, ``2N`` probes and up to two accept frames (``2N + 3``). ``"diversity"``: the first
    frame, two diversity frames and the check of the fitted move (4, whatever the modes);
    ``"curvature+diversity"`` both (``N + 7``); ``"auto"``: the curvature search's (what it
    falls back to).
    """
    if search == "auto":
        search = "curvature"
    if search not in SEARCHES:
        raise ValueError(f"search must be one of {SEARCHES}, got {search!r}")
    n = int(n_modes_searched)
    return {"curvature": n + 3, "model": n + 2, "modal": 2 * n + 3, "diversity": 4,
            "curvature+diversity": n + 7}[search]


def hybrid_min_frames(n_planes: int, n_stacks: int, n_modes_searched: int, *,
                      search: str = "curvature", guard: bool = True,
                      final_shot: bool = True) -> int:
    """Least ``max_frames`` :func:`hybrid_correct` can run in (camera and two-photon frames).

    The guard's first frame, the first network shot (``n_stacks`` stacks of ``n_planes``
    camera frames), one round of the search (:func:`search_min_frames`), then the last shot and
    the guard's frame after it. At the defaults of the simulated rig (3 planes, one stack, the
    10 blind modes, the curvature search): 21.
    """
    stack = int(n_planes) * int(n_stacks)
    later = (stack if final_shot else 0) + (1 if guard and final_shot else 0)
    return (1 if guard else 0) + stack + later + search_min_frames(search, n_modes_searched)


def loop_and_search_min_frames(n_planes: int, n_stacks: int, n_modes_searched: int, *,
                               search: str = "curvature") -> int:
    """Least ``max_frames`` :func:`loop_and_search` can run in (camera and two-photon frames).

    The watched loop's first frame, one update (``n_stacks`` stacks of ``n_planes`` camera
    frames and its two-photon check) and one round of the search (:func:`search_min_frames`).
    At the defaults (3 planes, 3 stacks, Z4-Z21, the curvature search): 32.
    """
    per_update = int(n_planes) * int(n_stacks) + 1
    return 1 + per_update + search_min_frames(search, n_modes_searched)


def _check_search_args(search: str, modes: tuple[int, ...], n: int, *, rounds: Any,
                       bias_rad: Any, curvature: Any, max_frames: Any) -> None:
    """Every argument of a search, checked before the first frame is taken."""
    from napari_reflao.correction._search import _bias_and_cap, _curvatures, _distinct_modes

    if search not in SEARCHES:
        raise ValueError(f"search must be one of {SEARCHES}, got {search!r}")
    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 1:
        raise ValueError(f"rounds must be an integer >= 1 (rounds of the search), got "
                         f"{rounds!r}")
    _bias_and_cap(bias_rad, None)
    _distinct_modes(n, modes)
    if search not in ("modal", "diversity"):
        _curvatures(_curvature_vector(curvature, n), n, list(modes))
    if max_frames is not None and (isinstance(max_frames, bool)
                                   or not isinstance(max_frames, (int, np.integer))):
        raise ValueError(f"max_frames must be an integer or None (no cap), got {max_frames!r}")


def _search(
    signal: TwoPhotonSignal,
    search: str,
    start: np.ndarray,
    modes: tuple[int, ...],
    *,
    curvature: CurvatureCalibration | dict[int, float] | np.ndarray | None,
    bias_rad: float,
    rounds: int,
    cap: int | None,
    min_gain: float | None = None,
    corrector: Corrector | None = None,
    fallback: bool = False,
) -> SensorlessResult:
    """One of :data:`SEARCHES` from ``start`` (radians) over ``modes``, in at most ``cap`` frames.

    ``cap=None``: ``rounds`` rounds; the model-based search then gets as many frames as
    ``rounds`` rounds of ``N + 3``, the diversity search ``2 + 4 rounds``. ``min_gain``: the
    curvature search's early stop. ``corrector``: whose rig the diversity fit models
    (:meth:`Corrector.diversity_fitter`). ``fallback`` (``"curvature+diversity"``, as
    ``"auto"`` runs it): where the detector's frames cannot be fitted, the curvature search
    takes the fit's frames, and the result's ``note`` says why.
    """
    size = start.size
    if search in ("diversity", "curvature+diversity"):
        from napari_reflao.correction._diversity import diversity_search

        assert corrector is not None
        mic: Any = corrector.microscope
        maps = corrector.slm_maps
        first = None
        frames = 2 + 4 * rounds if cap is None else cap
        probes: list[tuple[np.ndarray, np.ndarray]] | None = None
        if search == "curvature+diversity":  # one round brings the blind modes within reach
            # its probes are known patterns, each a diversity in one mode: the fits read them
            was = getattr(signal, "recorded", None)
            signal.recorded = []
            try:
                first = curvature_sensorless(signal, _curvature_vector(curvature, size), size,
                                             modes, bias_rad=bias_rad, rounds=1,
                                             start_rad=start, max_measurements=len(modes) + 3)
            finally:
                probes, signal.recorded = signal.recorded, was
            start = first.correction_rad
            frames -= first.measurements
        make = corrector.diversity_fitter
        refused: list[str] = []
        if fallback:
            def make(shape: Any, _make: Any = corrector.diversity_fitter) -> Any:
                try:
                    return _make(shape)
                except ValueError as exc:  # the frame is not on the model's focal grid
                    refused.append(str(exc))
                    raise
        try:
            res = diversity_search(
                signal, make, start,
                modes=modes if search == "diversity" else None, max_measurements=frames,
                shown=getattr(mic, "exc_shown", None),
                to_slm=None if maps is None else maps["exc"], prior_frames=probes)
        except ValueError:
            if not refused:
                raise
            # the fit took the start's frame and could go no further: the SLM shows the start
            res = SensorlessResult(correction_rad=start.copy(), metric=first.metric if first
                                   else float("nan"), measurements=1,
                                   history=start[None].copy(),
                                   metric_history=[first.metric if first else float("nan")])
            res.fits = []  # type: ignore[attr-defined]
            why = (f"the diversity fit was skipped ({refused[0]}); the curvature search took "
                   "its frames")
            res.note = why  # type: ignore[attr-defined]
        if first is not None:
            fits = res.fits  # type: ignore[attr-defined]
            note = getattr(res, "note", None)
            parts = [first, res]
            left = frames - res.measurements
            if left >= len(modes) + 1:
                # the fit stopped (two moves in a row refused) with frames to spare: the
                # curvature search goes on from where it left the correction
                parts.append(curvature_sensorless(
                    signal, _curvature_vector(curvature, size), size, modes, bias_rad=bias_rad,
                    rounds=rounds, start_rad=res.correction_rad, max_measurements=left))
            last = parts[-1]
            res = SensorlessResult(
                correction_rad=last.correction_rad, metric=last.metric,
                measurements=sum(p.measurements for p in parts),
                history=np.concatenate([parts[0].history, *(p.history[1:] for p in parts[1:])]),
                metric_history=[*parts[0].metric_history,
                                *(v for p in parts[1:] for v in p.metric_history[1:])],
                elapsed_s=sum(p.elapsed_s for p in parts))
            res.fits = fits  # type: ignore[attr-defined]
            if note is not None:
                res.note = note  # type: ignore[attr-defined]
        return res
    if search == "modal":
        fit = rounds if cap is None else min(rounds, max(1, (cap - 2) // (2 * len(modes) + 1)))
        return modal_sensorless(signal, size, modes, bias_rad=bias_rad, rounds=fit,
                                start_rad=start)
    k = _curvature_vector(curvature, size)
    if search == "curvature":
        return curvature_sensorless(signal, k, size, modes, bias_rad=bias_rad, rounds=rounds,
                                    start_rad=start, max_measurements=cap, min_gain=min_gain)
    return model_sensorless(signal, k, size, modes, bias_rad=bias_rad, start_rad=start,
                            max_measurements=rounds * (len(modes) + 3) + 1 if cap is None
                            else cap)
