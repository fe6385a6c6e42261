"""Hybrid correction: the network where a stack sees, two-photon frames where it cannot.

On a mirror, the reflected focus stack sees the *combined* return phase
``(-1)^m (c_exc + s) + s + c_det``: the even-``m`` modes of a sample aberration ``s`` arrive
doubled, the odd-``m`` ones cancel (``docs/sensing.md``: Cramér-Rao bound of the odd excitation
modes from three stacks 1.1 rad, as large as the aberration). A network's odd estimate is then
noise, and applying it adds error. The hybrid correction therefore

1. takes **one network shot** (one stack by default) and applies only the modes the stack can
   see (:func:`visible_modes`: the even modes in mirror mode; tip and tilt are odd and not
   applied either), leaving the others as they were;
2. runs a **short sensorless search** on the two-photon detector's signal over the blind modes
   only (:data:`BLIND_MODES`: the odd modes without tip/tilt, Z7-Z10 and Z16-Z21; tip and tilt do
   not change the two-photon signal of a plane), with a curvature calibrated once
   (:func:`~napari_reflao.correction.curvature_sensorless`, ``N + 1`` frames per round; the
   choice was measured, ``docs/correction.md``);
3. optionally takes **a last network shot** for the even modes, now from a stack whose odd
   aberration is corrected (again only the visible modes).

Every frame is counted by the microscope (:attr:`HybridResult.counts`): camera frames of the
stacks and two-photon frames of the search, and :attr:`HybridResult.rig_time_s` is the time a
real rig needs for them at its stated frame times.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.correction._hybrid_search import (
    DEFAULT_CURVATURE,
    MIRROR_SEARCH,
    SEARCHES,
    _check_search_args,
    _search,
    auto_search,
    curvature_span,
    hybrid_min_frames,
    loop_and_search_min_frames,
    rig_curvature,
    search_min_frames,
)
from napari_reflao.correction._search import (
    CurvatureCalibration,
    calibrate_curvature,
    check_min_gain,
)
from napari_reflao.optics.zernike import parity_vector

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from napari_reflao.acquisition import FrameCounts, RigTiming
    from napari_reflao.correction._network import Corrector, Estimate, LoopResult
    from napari_reflao.correction._sensorless import SensorlessResult
    from napari_reflao.correction._twophoton import TwoPhotonSignal

__all__ = [
    "BLIND_MODES",
    "DEFAULT_CURVATURE",
    "GUIDE_STAR_SEARCH_MODES",
    "MIRROR_SEARCH",
    "SEARCHES",
    "HybridResult",
    "apply_visible",
    "auto_search",
    "blind_modes",
    "calibrate_blind_curvature",
    "curvature_span",
    "hybrid_correct",
    "hybrid_min_frames",
    "loop_and_search",
    "loop_and_search_min_frames",
    "mask_estimate",
    "rig_curvature",
    "search_min_frames",
    "visible_modes",
]

BLIND_MODES: tuple[int, ...] = (7, 8, 9, 10, 16, 17, 18, 19, 20, 21)
"""Noll indices of the odd-m modes without tip/tilt up to Z28: what a mirror hides from the
cameras and the two-photon signal of a plane still sees."""

GUIDE_STAR_SEARCH_MODES: tuple[int, ...] = tuple(range(4, 22))
"""Noll indices :func:`loop_and_search` refines by default, Z4-Z21: radial orders 2-5 (tip and
tilt do not change the two-photon signal of a plane). Chosen on the guide-star benchmark
(docs/correction.md, 5 samples a cell at 2.2 and 3 rad): Z4-Z15 left 0.03-0.16 of the signal
behind, Z4-Z28 gained nothing over Z4-Z21 for 21 more frames."""

def visible_modes(mode: str, n_modes: int = 28) -> tuple[int, ...]:
    """Noll indices one reflected stack can see in ``mode``, ``Z2..ZJ``.

    Parameters
    ----------
    mode
        ``"mirror"``: the even-m modes (Z4-Z6, Z11-Z15, Z22-Z28 ...): a mirror doubles them;
        the odd ones (tip/tilt included) cancel on reflection (docs/sensing.md).
        ``"guide_star"``: all of ``Z2..ZJ`` (a point scatterer's return crosses the sample
        once, so its wavefront carries every mode).
    n_modes
        ``J``.
    """
    if mode == "guide_star":
        return tuple(range(2, int(n_modes) + 1))
    if mode != "mirror":
        raise ValueError(f"mode must be 'mirror' or 'guide_star', got {mode!r}")
    par = parity_vector(int(n_modes))
    return tuple(j for j in range(2, int(n_modes) + 1) if par[j - 1] > 0)


def blind_modes(n_modes: int = 28) -> tuple[int, ...]:
    """The odd-m modes without tip/tilt in ``Z2..ZJ`` (Z7-Z10, Z16-Z21, Z29-Z36 ...)."""
    par = parity_vector(int(n_modes))
    return tuple(j for j in range(4, int(n_modes) + 1) if par[j - 1] < 0)


def mask_estimate(estimate: Estimate, modes: Sequence[int]) -> Estimate:
    """A copy of ``estimate`` whose excitation part keeps only ``modes`` (Noll indices).

    :meth:`Corrector.apply <napari_reflao.correction.Corrector.apply>` displays
    ``current - estimate``: a mode zeroed here is left as the SLM shows it (the copy names the
    modes kept, :attr:`Estimate.exc_modes`, so that a correction drawn through a registration
    map leaves the others alone too: the map would otherwise read a zeroed mode as "cancel
    what the SLM shows there" and move the rest by its coupling). Its sigma is zeroed
    with it (when the estimate has one): the mode is no step of this update, so the uncertainty
    gate (:meth:`Corrector.gated_modes <napari_reflao.correction.Corrector.gated_modes>`) does
    not count it among the modes it kept off.
    """
    exc = np.asarray(estimate.exc_rad, dtype=float)
    keep = np.zeros(exc.size, dtype=bool)
    for j in modes:
        if 1 <= int(j) <= exc.size:
            keep[int(j) - 1] = True
    sigma = estimate.exc_sigma_rad
    if sigma is not None:
        s = np.asarray(sigma, dtype=float)
        sigma = np.where(keep[: s.size], s[: keep.size], 0.0)
    kept = tuple(j for j in range(1, exc.size + 1) if keep[j - 1])
    if estimate.exc_modes is not None:  # a mask of a mask keeps what both keep
        kept = tuple(j for j in kept if j in estimate.exc_modes)
    return replace(estimate, exc_rad=np.where(keep, exc, 0.0), exc_sigma_rad=sigma,
                   exc_modes=kept)


def apply_visible(
    corrector: Corrector,
    estimate: Estimate,
    *,
    modes: Sequence[int] | None = None,
    detection: bool = False,
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Apply only the modes a stack can see; return the new correction and the modes left alone.

    Parameters
    ----------
    corrector
        Its ``mode`` chooses the visible modes (:func:`visible_modes`) unless ``modes`` is given.
    estimate
        The network's estimate (all modes).
    modes
        Noll indices to apply (default the visible ones).
    detection
        Also correct the detection half (all of its modes: the stack senses the return path's
        combined phase well, docs/sensing.md ``crb1``).

    Returns
    -------
    (correction_rad, left_alone)
        The excitation correction now displayed, and the Noll indices in ``Z2..ZJ`` it left as
        they were.
    """
    n = np.asarray(estimate.exc_rad).size
    use = tuple(visible_modes(corrector.mode, n) if modes is None else (int(j) for j in modes))
    new = corrector.apply(mask_estimate(estimate, use), detection=detection)
    left = tuple(j for j in range(2, n + 1) if j not in use)
    return new, left


@dataclass
class HybridResult:
    """Outcome of :func:`hybrid_correct` (radians; counts from the microscope).

    Attributes
    ----------
    correction_rad
        Excitation correction left displayed, ``(J,)``.
    network_modes
        Noll indices taken from the network.
    search_modes
        Noll indices searched on the two-photon signal.
    search
        The search's result (its ``measurements`` are two-photon frames).
    metric_history
        Two-photon metric (counts per pixel above dark) at the search's start and after each
        of its rounds; then after the last network shot, when one was taken.
    counts
        Everything the microscope did for this correction (camera frames, stacks, two-photon
        frames, SLM displays, axial moves).
    timing
        The rig's times the wall time below is computed with.
    elapsed_s
        Wall time of the simulation (not the rig's).
    estimates
        The network estimates, in order.
    loop
        The watched loop's result (:func:`loop_and_search`), else ``None``.
    search_name
        The search that ran (one of :data:`SEARCHES`, ``"auto"`` resolved).
    note
        Why the search ran otherwise than asked (the diversity fit skipped), else ``None``.
    """

    correction_rad: np.ndarray
    network_modes: tuple[int, ...]
    search_modes: tuple[int, ...]
    search: SensorlessResult
    metric_history: list[float]
    counts: FrameCounts
    timing: RigTiming
    elapsed_s: float
    estimates: list[Any] = field(default_factory=list)
    loop: LoopResult | None = None
    search_name: str = ""
    note: str | None = None

    @property
    def rig_time_s(self) -> float:
        """Seconds a real rig needs for :attr:`counts` at :attr:`timing`."""
        return self.counts.rig_time_s(self.timing)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready summary: counts, rig time, modes, metrics, correction, the loop."""
        d: dict[str, Any] = {
            "correction_rad": [float(v) for v in self.correction_rad],
            "network_modes": list(self.network_modes),
            "search_modes": list(self.search_modes),
            "metric_history": [float(v) for v in self.metric_history],
            "counts": self.counts.to_dict(self.timing),
            "camera_frames": self.counts.camera_frames,
            "two_photon_frames": self.counts.two_photon_frames,
            "frames": self.counts.frames,
            "rig_time_s": self.rig_time_s,
            "elapsed_s": self.elapsed_s,
            "search": self.search_name,
        }
        if self.note is not None:
            d["note"] = self.note
        if self.loop is not None:
            d["loop"] = {"updates_kept": self.loop.iterations, "stacks": self.loop.stacks_used,
                         "stopped_by": self.loop.stopped_by,
                         "signal_history": [float(v) for v in self.loop.signal_history]}
        return d


@contextlib.contextmanager
def _corrector_bounds(signal: Any, corrector: Corrector) -> Iterator[None]:
    """The search's probes (``signal(c)``) checked against the corrector's gate meanwhile."""
    kept = getattr(signal, "bounds", None)
    if kept is None:
        yield
        return
    signal.bounds = corrector.bounds
    try:
        yield
    finally:
        signal.bounds = kept


def _display_checked(corrector: Corrector, exc_rad: np.ndarray) -> None:
    """Display a search's result on the excitation half, through the gate first."""
    from napari_reflao.correction._gate import check_correction

    mic: Any = corrector.microscope
    check_correction(exc_rad, None, bounds=corrector.bounds,
                     layout=getattr(mic, "layout", None), cause=_SEARCH_CAUSE)
    mic.display(exc_rad, corrector.det_rad)


_SEARCH_CAUSE = ("a search that ran away on a flat or noisy metric, from a start beyond the "
                 "bounds: check the two-photon signal and the bias")


def hybrid_correct(
    corrector: Corrector,
    signal: TwoPhotonSignal,
    *,
    z_offsets_um: Sequence[float] | None = None,
    network_modes: Sequence[int] | None = None,
    search_modes: Sequence[int] | None = None,
    search: str = "auto",
    curvature: CurvatureCalibration | dict[int, float] | np.ndarray | None = None,
    bias_rad: float = 0.7,
    rounds: int = 3,
    max_frames: int | None = 45,
    warm_start: bool = False,
    final_shot: bool = True,
    detection: bool = True,
    guard: bool = True,
) -> HybridResult:
    """One network shot for the visible modes, a short sensorless search for the blind ones.

    Parameters
    ----------
    corrector
        A :class:`~napari_reflao.correction.Corrector` on the microscope (network2 in mirror
        mode); its microscope counts the frames.
    signal
        The two-photon metric on the same microscope
        (:class:`~napari_reflao.correction.TwoPhotonSignal`).
    z_offsets_um
        Reflector offsets of the network shots' stacks (default one stack at focus: three
        camera frames).
    network_modes
        Noll indices applied from the network (default :func:`visible_modes` of the mode).
    search_modes
        Noll indices searched (``"diversity"``: fitted, default Z4..ZJ, every mode the bead
        images show; otherwise default :data:`BLIND_MODES` within ``Z2..ZJ`` in mirror mode;
        in guide-star mode, where the stack sees every mode, Z4-Z15 are refined).
    search
        ``"auto"`` (the default, :func:`auto_search`: on a mirror ``"curvature+diversity"``
        where the budget holds it, else ``"curvature"``), ``"curvature"`` (``N + 1`` per round),
        ``"modal"`` (``2N + 1``), ``"model"`` (model-based least squares), ``"diversity"`` (the
        excitation phase fitted to the two-photon bead images,
        :func:`~napari_reflao.correction.diversity_search`) or ``"curvature+diversity"`` (one
        curvature round of ``search_modes`` first, the fit, then the curvature search with the
        frames the fit left).
    curvature
        Calibrated ``k_j`` (per rad^2) for ``"curvature"`` / ``"model"``: a
        :class:`CurvatureCalibration`, ``{noll: k}`` or a ``(J,)`` vector; default
        :func:`rig_curvature`: the corrector's rig profile's measured curvature where it has
        one, :data:`DEFAULT_CURVATURE` otherwise.
    bias_rad
        Bias of the search's probes (radians).
    rounds
        Rounds of the search (``"curvature"``, ``"modal"``); ``"curvature"`` stops earlier
        when ``max_frames`` leaves no room for a whole round.
    max_frames
        Frames in all (camera frames of both shots, the guard's and the search's two-photon
        frames); the search gets what the rest leaves (``"model"`` uses all of it). ``None``:
        no cap. Below :func:`hybrid_min_frames` (what one round of the search takes besides
        the shots and the guard: 21 at the defaults) it is refused before the first frame.
    warm_start
        Start the search from the network's (weak) estimate of the searched modes instead of
        from what the SLM shows (measured: it does not help on a mirror, docs/correction.md).
    final_shot
        Take a last network shot for the visible modes after the search.
    detection
        Also correct the detection half with the network shots (default: the second stack is
        then like the ones the mirror network was trained on; measured, docs/correction.md).
    guard
        Measure the two-photon signal before the first shot and after the last one, and
        undo a shot that lowered it (one frame each): the result is never worse than the
        start by more than one frame's noise.

    Returns
    -------
    HybridResult

    Raises
    ------
    ValueError
        For any bad argument (rounds, bias, modes without a calibrated curvature, axial
        offsets, a budget below :func:`hybrid_min_frames`), before the first frame: the SLM is
        as it was. :class:`~napari_reflao.correction.ImplausibleCorrectionError` (a
        ``ValueError``) for a correction beyond the corrector's gate, before it is displayed.
    """
    from napari_reflao.correction._estimate import _check_offsets

    mic: Any = corrector.microscope
    t0 = time.perf_counter()
    n = corrector.n_modes
    net_modes = tuple(visible_modes(corrector.mode, n) if network_modes is None
                      else (int(j) for j in network_modes))
    bad = [j for j in net_modes if not 2 <= j <= n]
    if bad:
        raise ValueError(f"network_modes must be Noll indices in 2..{n}, got {bad}")
    z = _check_offsets(z_offsets_um)
    n_stacks = 1 if z is None else len(z)
    if search_modes is not None:
        s_modes = tuple(int(j) for j in search_modes)
    else:  # what the stack cannot see on a mirror; what the network leaves for guide stars
        s_modes = (tuple(j for j in BLIND_MODES if j <= n) if corrector.mode == "mirror"
                   else tuple(range(4, min(15, n) + 1)))
    automatic = search == "auto"
    if automatic:
        search = auto_search(corrector.mode, max_frames, mic.n_planes, n_stacks, len(s_modes),
                             guard=guard, final_shot=final_shot)
    if search_modes is None and search == "diversity":  # (curvature+diversity: the blind ones)
        s_modes = tuple(range(4, n + 1))  # the bead images see every mode
    if curvature is None:  # the rig's measured curvature where its profile has one
        curvature = rig_curvature(corrector)
    # every argument is checked before the first frame: a refusal leaves the SLM as it was
    _check_search_args(search, s_modes, n, rounds=rounds, bias_rad=bias_rad,
                       curvature=curvature, max_frames=max_frames)
    n_stack_frames = mic.n_planes * n_stacks
    if max_frames is not None:
        least = hybrid_min_frames(mic.n_planes, n_stacks, len(s_modes),
                                  search=search, guard=guard, final_shot=final_shot)
        if int(max_frames) < least:
            raise ValueError(
                f"max_frames={max_frames} cannot hold the hybrid: {n_stack_frames} camera "
                f"frames a network shot ({'two' if final_shot else 'one'}), "
                f"{2 if guard and final_shot else 1 if guard else 0} guard frames and one "
                f"round of the {search} search of {len(s_modes)} modes "
                f"({search_min_frames(search, len(s_modes))}): give at least {least}, or None "
                "for no cap")
    before = mic.counts

    # the guard's reference: what the SLM shows now
    first = signal(corrector.exc_rad) if guard else None
    est = corrector.estimate(corrector.acquire(z))
    apply_visible(corrector, est, modes=net_modes, detection=detection)
    estimates = [est]
    start = corrector.exc_rad
    size = start.size
    if warm_start:
        e = np.asarray(est.exc_rad, dtype=float)
        for j in s_modes:
            if j <= min(size, e.size):
                start[j - 1] -= e[j - 1]  # the network's estimate of the searched modes, applied

    cap = None
    if max_frames is not None:
        used = (mic.counts - before).frames
        later = (n_stack_frames if final_shot else 0) + (1 if guard and final_shot else 0)
        cap = int(max_frames) - used - later  # >= one round: checked before the first frame
    with _corrector_bounds(signal, corrector):
        res = _search(signal, search, start, s_modes, curvature=curvature, bias_rad=bias_rad,
                      rounds=rounds, cap=cap, corrector=corrector, fallback=automatic)
    history = list(res.metric_history)
    if first is not None and res.metric < first:
        # the first shot lowered the signal and the search did not recover it: undo both
        corrector.revert()
        history.append(first)
    else:
        _display_checked(corrector, res.correction_rad)  # the search may end on a probe
    if final_shot:
        best = history[-1]
        est2 = corrector.estimate(corrector.acquire(z))
        apply_visible(corrector, est2, modes=net_modes, detection=detection)
        estimates.append(est2)
        if guard:
            after = signal.snap()  # the SLM shows the shot's correction already
            if after < best:
                corrector.revert()
            else:
                history.append(after)
    return HybridResult(
        correction_rad=corrector.exc_rad,
        network_modes=net_modes,
        search_modes=s_modes,
        search=res,
        metric_history=history,
        counts=mic.counts - before,
        timing=mic.timing,
        elapsed_s=time.perf_counter() - t0,
        estimates=estimates,
        search_name=search,
        note=getattr(res, "note", None),
    )


def calibrate_blind_curvature(signal: TwoPhotonSignal, n_modes: int = 28, *,
                              bias_rad: float = 0.7) -> CurvatureCalibration:
    """:func:`calibrate_curvature` of :data:`BLIND_MODES` with the two-photon signal, at zero.

    Run it once on a well-corrected (or unaberrated) sample: ``2N + 1 = 21`` frames.
    """
    return calibrate_curvature(signal, n_modes, [j for j in BLIND_MODES if j <= n_modes],
                               bias_rad=bias_rad)


def loop_and_search(
    corrector: Corrector,
    signal: TwoPhotonSignal,
    *,
    loop_iterations: int = 3,
    z_offsets_um: Sequence[float] | None = (-2.0, 0.0, 2.0),
    detection: bool = True,
    search_modes: Sequence[int] | None = None,
    search: str = "curvature",
    curvature: CurvatureCalibration | dict[int, float] | np.ndarray | None = None,
    bias_rad: float = 0.7,
    rounds: int = 3,
    max_frames: int | None = None,
    min_gain: float | None = None,
) -> HybridResult:
    """The network's watched closed loop, then a short sensorless search of what it left.

    Where a stack sees every mode (guide stars), the network's limit is precision, not
    visibility: a 3-stack estimate of a 2.2 rad aberration leaves 0.5-0.7 of the two-photon
    signal however often the loop repeats it (docs/correction.md). What is left is small and
    close to the optimum, where a calibrated-curvature search (``N + 2`` two-photon frames a
    round) converges in few rounds; from a flat SLM the same search starts where the metric is
    flat and gets little (``curvature_same_budget`` on the benchmark). So:

    1. :meth:`Corrector.closed_loop <napari_reflao.correction.Corrector.closed_loop>` with
       ``signal=signal.snap``: up to ``loop_iterations`` network updates, each kept only if the
       measured two-photon signal rose (one frame each, and one before the first);
    2. :func:`~napari_reflao.correction.curvature_sensorless` (or ``"modal"`` / ``"model"``) on
       ``search_modes`` from that correction; each round's step is kept only if the measured
       signal rose, so neither stage makes the focus worse by more than one frame's noise.

    Parameters
    ----------
    corrector
        A :class:`~napari_reflao.correction.Corrector` on the microscope (network3-range for
        guide stars); its microscope counts every frame.
    signal
        The two-photon metric on the same microscope
        (:class:`~napari_reflao.correction.TwoPhotonSignal`).
    loop_iterations
        Most network updates (>= 1).
    z_offsets_um
        Reflector offsets of each estimate's stacks (default -2, 0, 2 um: nine camera frames
        an update; ``None``: one stack at focus).
    detection
        Correct the detection half as well at every update (the next stack then shows the
        residual, like the small-residual stacks a range-trained network has seen).
    search_modes
        Noll indices searched (default :data:`GUIDE_STAR_SEARCH_MODES` within ``Z4..ZJ``;
        ``"diversity"``: fitted, default Z4..ZJ).
    search, curvature, bias_rad, rounds
        As :func:`hybrid_correct`.
    max_frames
        Frames in all (camera and two-photon); the search gets what the loop leaves.
        ``None`` (default): no cap (a guide star at the defaults: 27 camera frames at most, and
        4 + 61 two-photon frames, one more for each round whose step was halved). Below
        :func:`loop_and_search_min_frames` (one update and one round of the search: 32 at the
        defaults) it is refused before the first frame, as is any other bad argument.
    min_gain
        ``search="curvature"``: stop the search after a round that raised the measured signal
        by less than this fraction (e.g. ``0.02``: where the loop left little, one round
        instead of three; measured in docs/correction.md). ``None`` (default): all rounds.

    Returns
    -------
    HybridResult
        ``network_modes`` are the modes the loop applied, ``loop`` the loop's record,
        ``metric_history`` the measured signal after the loop's kept updates and the search's
        rounds.
    """
    from napari_reflao.correction._estimate import _check_offsets

    if isinstance(loop_iterations, bool) or not isinstance(
            loop_iterations, (int, np.integer)) or loop_iterations < 1:
        raise ValueError(f"loop_iterations must be an integer >= 1, got {loop_iterations!r}")
    if search == "auto":  # guide stars: the curvature search (the loop leaves it close)
        search = "curvature"
    if min_gain is not None and search != "curvature":  # refused before any frame is taken
        raise ValueError(f"min_gain stops the curvature search early; search={search!r} "
                         "runs its rounds or frames to the end: leave min_gain at None")
    check_min_gain(min_gain)
    mic: Any = corrector.microscope
    t0 = time.perf_counter()
    n = corrector.n_modes
    if search_modes is None:
        s_modes = (tuple(range(4, n + 1)) if search == "diversity"  # the images see every mode
                   else tuple(j for j in GUIDE_STAR_SEARCH_MODES if j <= n))
    else:
        s_modes = tuple(int(j) for j in search_modes)
    if not s_modes:
        raise ValueError("search_modes is empty: name the Noll indices to search (e.g. 4..21)")
    if curvature is None:  # the rig's measured curvature where its profile has one
        curvature = rig_curvature(corrector)
    # every argument is checked before the first frame: a refusal leaves the SLM as it was
    _check_search_args(search, s_modes, n, rounds=rounds, bias_rad=bias_rad,
                       curvature=curvature, max_frames=max_frames)
    z = _check_offsets(z_offsets_um)
    if max_frames is not None:
        per_update = mic.n_planes * (1 if z is None else len(z)) + 1
        search_least = search_min_frames(search, len(s_modes))
        least = loop_and_search_min_frames(mic.n_planes, 1 if z is None else len(z),
                                           len(s_modes), search=search)
        if int(max_frames) < least:
            raise ValueError(
                f"max_frames={max_frames} cannot hold one network update ({per_update} frames "
                f"with its two-photon check, and one before) and one round of the {search} "
                f"search of {len(s_modes)} modes ({search_least}): give at least {least}, or "
                "None for no cap"
            )
        # each update costs per_update frames: do not let the loop eat the search's share
        loop_iterations = min(int(loop_iterations),
                              (int(max_frames) - 1 - search_least) // per_update)
    before = mic.counts
    loop = corrector.closed_loop(int(loop_iterations), z_offsets_um=z, detection=detection,
                                 signal=signal.snap)
    start = corrector.exc_rad
    cap = None if max_frames is None else int(max_frames) - (mic.counts - before).frames
    with _corrector_bounds(signal, corrector):
        res = _search(signal, search, start, s_modes, curvature=curvature, bias_rad=bias_rad,
                      rounds=rounds, cap=cap, min_gain=min_gain, corrector=corrector)
    _display_checked(corrector, res.correction_rad)  # the search may end on a probe
    applied = corrector.modes if corrector.modes is not None else tuple(range(2, n + 1))
    return HybridResult(
        correction_rad=corrector.exc_rad,
        network_modes=tuple(int(j) for j in applied),
        search_modes=s_modes,
        search=res,
        metric_history=list(loop.signal_history) + list(res.metric_history[1:]),
        counts=mic.counts - before,
        timing=mic.timing,
        elapsed_s=time.perf_counter() - t0,
        loop=loop,
        search_name=search,
    )
