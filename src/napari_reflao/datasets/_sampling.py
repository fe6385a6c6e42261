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

__all__ = ["check_pupil_sampling"]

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
    for row, half in _HALVES:
        c = coefficients[:, row]
        if not np.any(c):
            continue
        bound = np.abs(c) @ _unit_steps(model, half)
        for i in np.flatnonzero(bound >= math.pi):
            try:
                model.slm_phase(c[i], half)
            except PhaseStepError:
                bad.append((int(i), half))
    return bad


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
    need = None
    for size in range(32 * (grid // 32 + 1), max_pupil_px + 1, 32):
        finer = ForwardModel(replace(params, pupil_size_px=size), imperfections, n_modes)
        if not _unsampled(finer, rows):
            need = size
            break
    first, half = bad[0]
    rms = float(np.sqrt(np.sum(c[first, 0 if half == "exc" else 1, 1:] ** 2)))
    fix = (f"use a pupil grid of {need} px (pupil_size_px={need}, --pupil-size {need})"
           if need is not None else f"no grid up to {max_pupil_px} px samples them")
    raise PhaseStepError(
        f"{len(indices)} of {c.shape[0]} {what} change by pi or more between neighbouring "
        f"pixels of the {grid} px pupil grid (the first: sample {start + first}, {half} path, "
        f"{rms:.2f} rad RMS): {fix}, or draw weaker aberrations"
    )
