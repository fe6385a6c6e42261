"""Whether a pupil grid samples every modulation a dataset (or a training stream) will draw.

The forward model refuses an SLM phase that changes by ``pi`` or more between neighbouring
pupil pixels (:class:`~napari_reflao.optics.PhaseStepError`), but only when it renders the
offending sample: in a long generation or training run that can be hours in. A range draw
(:class:`~napari_reflao.datasets.Draw`) mixes weak and strong samples, and a strong
recipe-shaped vector with its largest coefficient on a high-order mode needs a finer grid than
most of its neighbours (at 3 rad RMS about 1 sample in 4 000 on the 128 px grid, 1 in 40 000 on
160 px).
:func:`check_pupil_sampling` checks every vector before the first is rendered and, when some
are not sampled, names the smallest grid (a multiple of 32 pixels) that samples them all.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:
    from napari_reflao.optics import Imperfections, OpticalParams

__all__ = ["check_pupil_sampling", "check_strength_bound", "strength_limits_rad"]

_HALVES = ((0, "exc"), (1, "det"))


def _unit_steps(model: Any, half: str) -> np.ndarray:
    """Largest neighbour-pixel step of each mode at 1 rad over the whole grid (radians).

    Over the whole grid, not only the pupil: an upper bound of the step the forward model
    checks, so ``|c| @ steps < pi`` clears a sample without its exact check.
    """
    phi = np.asarray(model.slm_phase(np.eye(model.n_modes), half), dtype=np.float64)
    dx = np.abs(np.diff(phi, axis=-1)).max(axis=(-2, -1))
    dy = np.abs(np.diff(phi, axis=-2)).max(axis=(-2, -1))
    return cast("np.ndarray", np.maximum(dx, dy))


def _unsampled(model: Any, coefficients: np.ndarray) -> list[tuple[int, str]]:
    """``(index, half)`` of every vector whose SLM phase ``model`` refuses."""
    from napari_reflao.optics import PhaseStepError

    bad: list[tuple[int, str]] = []
    gentlest = _gentlest_steps(model)
    for row, half in _HALVES:
        c = coefficients[:, row]
        if not np.any(c):
            continue
        bound = np.abs(c) @ _unit_steps(model, half)
        # beyond what any phase may have on this grid: refused without the exact check
        too_strong = np.sqrt(np.sum(c[:, 1:] ** 2, axis=-1)) > (
            _NO_PHASE_ABOVE * math.pi / gentlest[half])
        for i in np.flatnonzero(bound >= math.pi):
            if too_strong[i]:
                bad.append((int(i), half))
                continue
            try:
                model.slm_phase(c[i], half)
            except PhaseStepError:
                bad.append((int(i), half))
    return bad


def _gentlest_steps(model: Any) -> dict[str, float]:
    """Per half, the smallest step of a mode at 1 rad: tilt's (radians between pupil pixels).

    The steps over the pupil the forward model checks (its plan's per-mode bound, ``Z2..ZJ``).
    """
    plan = model._plan  # the per-mode steps the model's own phase-step check uses
    return {"exc": float(np.min(plan.step_exc[1:])), "det": float(np.min(plan.step_det[1:]))}


_NO_PHASE_ABOVE = 2.0
"""How far beyond tilt's bound no phase is sampled: any phase of RMS ``R`` over the unit disk
has a gradient of at least ``j'_11 R = 1.84 R`` somewhere (the disk's Poincare inequality) and so,
along the better of the two pixel axes, at least ``1.84 / sqrt(2) = 1.30 R`` against tilt's
``2 R``: at most 1.54 times tilt's RMS; 2 leaves room for the pixel grid."""


def strength_limits_rad(
    params: OpticalParams | None = None,
    imperfections: Imperfections | None = None,
    n_modes: int = 28,
) -> dict[str, tuple[float, float]]:
    """The RMS wavefronts (radians) a pupil grid can sample, per SLM half.

    Returns
    -------
    dict
        ``{"exc": (tilt_rad, none_above_rad), "det": (...)}``: ``tilt_rad`` is the RMS at
        which a tilt (the gentlest mode) changes by pi between neighbouring pupil pixels;
        no phase of any spectrum is sampled above ``none_above_rad`` (twice that, see
        :data:`_NO_PHASE_ABOVE`). Both grow in proportion to ``params.pupil_size_px``.
    """
    from napari_reflao.optics import ForwardModel

    model = ForwardModel(params, imperfections, n_modes)
    return {half: (math.pi / s, _NO_PHASE_ABOVE * math.pi / s)
            for half, s in _gentlest_steps(model).items()}


def check_strength_bound(
    kind: str,
    draw: Any,
    params: OpticalParams | None = None,
    imperfections: Imperfections | None = None,
    n_modes: int = 28,
    coupling: float = 0.3,
    *,
    option: str = "--strength",
    max_pupil_px: int = 1024,
) -> None:
    """Refuse, before anything is drawn or rendered, a strength no sample could have.

    A range draw's upper bound (``log-uniform:LOW:HIGH``) or fixed RMS above what the pupil grid
    samples at all (:func:`strength_limits_rad`) would make every strong sample fail the
    phase-step rule; checking them one by one takes minutes (issue 30, class F).

    Parameters
    ----------
    kind
        Dataset kind: which paths are drawn (``detection``: detection only; ``coupled``:
        detection within ``1 +/- coupling`` of the excitation).
    draw
        The :class:`~napari_reflao.datasets.Draw` (a recipe draw is not checked here).
    params, imperfections, n_modes
        The simulated optics and modes per path.
    coupling
        ``kind="coupled"``: relative excitation/detection variation (0.3 = +/-30 %).
    option
        How the message names the strength.
    max_pupil_px
        The largest grid the message may recommend (pixels).

    Raises
    ------
    napari_reflao.optics.PhaseStepError
        One line naming the bound (radians RMS), the largest RMS the grid allows and a grid
        that would allow the bound (or that none up to ``max_pupil_px`` does).
    """
    from napari_reflao.optics import OpticalParams, PhaseStepError

    if draw is None or draw.is_recipe:
        return
    top = draw.low_rad if draw.strength == "fixed" else draw.high_rad
    least = {"independent": {"exc": top, "det": top},
             "coupled": {"exc": top, "det": top * max(0.0, 1.0 - coupling)},
             "detection": {"det": top}}.get(kind, {})
    params = params if params is not None else OpticalParams()
    limits = strength_limits_rad(params, imperfections, n_modes)
    for half, rms in least.items():
        tilt, none_above = limits[half]
        if rms <= none_above:
            continue
        grid = params.pupil_size_px
        need = 32 * math.ceil(grid * rms / none_above / 32)
        fix = (f"or use a pupil grid of at least {need} px (--pupil-size {need})"
               if need <= max_pupil_px else f"no pupil grid up to {max_pupil_px} px samples it")
        path = "excitation" if half == "exc" else "detection"
        raise PhaseStepError(
            f"{option} bound {top:g} rad RMS is beyond what the {grid} px pupil grid can sample: "
            f"no {path} phase above {none_above:.3g} rad RMS is sampled there (a tilt of "
            f"{tilt:.3g} rad already changes by pi between neighbouring pupil pixels): lower "
            f"the bound below {none_above:.3g} rad, {fix}"
        )


def _all_sampled(model: Any, coefficients: np.ndarray, batch: int = 8) -> bool:
    """Whether ``model`` samples every vector; stops at the first that it does not.

    The strongest first (by the per-mode step bound), checked ``batch`` at a time: on a large
    grid a failing set is then found by the first call, not after one exact check per vector.
    """
    from napari_reflao.optics import PhaseStepError

    gentlest = _gentlest_steps(model)
    for row, half in _HALVES:
        c = coefficients[:, row]
        if not np.any(c):
            continue
        if np.sqrt(np.sum(c[:, 1:] ** 2, axis=-1)).max() > _NO_PHASE_ABOVE * math.pi / gentlest[
                half]:
            return False
        bound = np.abs(c) @ _unit_steps(model, half)
        suspects = np.flatnonzero(bound >= math.pi)
        suspects = suspects[np.argsort(-bound[suspects], kind="stable")]
        for k in range(0, suspects.size, batch):
            try:
                model.slm_phase(c[suspects[k : k + batch]], half)
            except PhaseStepError:
                return False
    return True


def _smallest_grid(
    params: OpticalParams, imperfections: Any, n_modes: int, rows: np.ndarray, grid: int,
    max_pupil_px: int,
) -> int | None:
    """The smallest grid (a multiple of 32 px above ``grid``) that samples every row.

    Rows stronger than anything ``max_pupil_px`` samples (:func:`strength_limits_rad`, which
    grows as the grid) give ``None`` at once. Otherwise a galloping search: grids ``32, 64,
    128, ...`` px above the first candidate until one samples them all, then bisection down to
    the smallest; about ``2 log2(need / 32)`` models instead of one per size (assuming that a
    finer grid samples whatever a coarser one does: steps shrink as 1 / N).
    """
    from napari_reflao.optics import ForwardModel

    def samples(size: int) -> bool:
        finer = ForwardModel(replace(params, pupil_size_px=size), imperfections, n_modes)
        return _all_sampled(finer, rows)

    first = 32 * (grid // 32 + 1)  # the smallest candidate
    limits = strength_limits_rad(params, imperfections, n_modes)
    for row, half in _HALVES:
        rms = np.sqrt(np.sum(rows[:, row, 1:] ** 2, axis=-1))
        if rms.max(initial=0.0) > limits[half][1] * max_pupil_px / grid:
            return None  # not even the largest grid: no model of it is needed to say so
    # no grid below where the strongest row is within the limit (it grows as the grid)
    least = max(float(np.sqrt(np.sum(rows[:, row, 1:] ** 2, axis=-1)).max(initial=0.0))
                * grid / limits[half][1] for row, half in _HALVES)
    first = max(first, 32 * math.ceil(least / 32))
    failed, size, gap = first - 32, first, 32
    while not samples(size):
        if size >= max_pupil_px:
            return None
        failed, size, gap = size, min(size + gap, max_pupil_px), 2 * gap
    while size - failed > 32:  # the smallest passing multiple of 32 in (failed, size]
        mid = failed + 32 * ((size - failed) // 64)
        if samples(mid):
            size = mid
        else:
            failed = mid
    return size


def check_pupil_sampling(
    coefficients: np.ndarray,
    params: OpticalParams | None = None,
    imperfections: Imperfections | None = None,
    *,
    what: str = "samples",
    start: int = 0,
    max_pupil_px: int = 1024,
) -> None:
    """Refuse modulations the pupil grid of ``params`` cannot sample, naming the grid that can.

    Parameters
    ----------
    coefficients
        ``(n, 2, J)`` excitation and detection coefficients (radians) of every sample to be
        rendered, e.g. ``draw_modulations(kind, seed, 0, n, J, scale, coupling, draw)``.
    params, imperfections
        The simulated optics (defaults as :class:`~napari_reflao.optics.ForwardModel`'s); the
        pupil grid is ``params.pupil_size_px``.
    what
        How the error message names the vectors (``"samples"``, ``"samples of the stream"``).
    start
        Index of the first vector in its dataset or stream (for the message).
    max_pupil_px
        The largest grid to try when naming one (pixels).

    Raises
    ------
    napari_reflao.optics.PhaseStepError
        Some SLM phase changes by ``pi`` or more between neighbouring pupil pixels; the message
        says how many, the first and its RMS (radians), and the smallest pupil grid (a multiple
        of 32 pixels, at most ``max_pupil_px``) on which all of them are sampled.
    """
    from napari_reflao.optics import ForwardModel, OpticalParams, PhaseStepError

    c = np.asarray(coefficients, dtype=np.float64)
    if c.ndim != 3 or c.shape[1] != 2:
        raise ValueError(f"coefficients must have shape (n, 2, J), got {c.shape}")
    if c.shape[0] == 0:
        return
    params = params if params is not None else OpticalParams()
    n_modes = c.shape[2]
    model = ForwardModel(params, imperfections, n_modes)
    bad = _unsampled(model, c)
    if not bad:
        return
    indices = sorted({i for i, _ in bad})
    rows = c[indices]
    grid = params.pupil_size_px
    need = _smallest_grid(params, imperfections, n_modes, rows, grid, max_pupil_px)
    first, half = bad[0]
    rms = float(np.sqrt(np.sum(c[first, 0 if half == "exc" else 1, 1:] ** 2)))
    fix = (f"use a pupil grid of {need} px (pupil_size_px={need}, --pupil-size {need})"
           if need is not None else f"no grid up to {max_pupil_px} px samples them")
    raise PhaseStepError(
        f"{len(indices)} of {c.shape[0]} {what} change by pi or more between neighbouring "
        f"pixels of the {grid} px pupil grid (the first: sample {start + first}, {half} path, "
        f"{rms:.2f} rad RMS): {fix}, or draw weaker aberrations"
    )
