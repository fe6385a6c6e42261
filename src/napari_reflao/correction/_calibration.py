"""Calibration: SLM-half centring and the excitation<->detection correspondence matrix.

- **Centring** (paper, Methods): a centre-symmetric phase pattern is displayed on one half and
  moved until the reflected focus is centre-symmetric. A pattern ``f(|rho - delta|)`` that is
  off the pupil centre by ``delta`` adds odd (coma-like) terms ``-delta . grad f``; the in-focus
  image is point-symmetric only at ``delta = 0``. We scan the pattern centre along x, then y,
  and take the vertex of a parabola through the asymmetry minimum.
- **Correspondence matrix**: with a mirror at the sample plane, ``K`` random excitation
  modulations ``e_k`` are displayed and their stacks are read by Network 3 (trained on detection
  modulations only) as detection aberrations ``d_k``. The least-squares ``M`` with ``d = M e``
  (``J x J``) is what the paper's guide-star mode uses. For an inverting reflector the physics
  predicts ``M = diag((-1)^m)``.

Both take the microscope itself (:class:`~napari_reflao.acquisition.Microscope`: ``display``,
``snap_stack``, ``layout``, ``core``, ``slm``) and leave the SLM flat; their ``progress`` hook is
called after each stack (and may raise to stop). The heatmap of a matrix is
:func:`napari_reflao.figures.matrix_figure`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Callable

__all__ = [
    "CentringResult",
    "asymmetry",
    "centre_slm_half",
    "centre_symmetric_pattern",
    "correspondence_matrix",
    "load_matrix",
    "measure_correspondence",
    "save_matrix",
]


def centre_symmetric_pattern(n_modes: int = 28, amplitude_rad: float = 4.0) -> np.ndarray:
    """A rotationally symmetric pattern (primary + secondary spherical, radians, ``(J,)``)."""
    if n_modes < 11:
        raise ValueError(f"the centring pattern needs n_modes >= 11 (Z11), got {n_modes}")
    c = np.zeros(n_modes)
    c[10] = amplitude_rad  # Z11, primary spherical
    if n_modes >= 22:
        c[21] = -0.5 * amplitude_rad  # Z22, secondary spherical: steeper at the rim
    return c


def asymmetry(stack: np.ndarray) -> float:
    """How far a focus stack is from point symmetry (0 = symmetric), dimensionless.

    ``sum |I - rot180(I)| / sum I`` over the in-focus plane (the middle one), rotated about the
    intensity centroid (a tilt, i.e. a shifted spot, does not count). The background is removed
    first: the median plus three robust standard deviations (``1.4826 * MAD``), and at least one
    count for integer camera data, so the camera noise around the spot (tens of thousands of
    pixels) does not swamp the spot. The rotation centre is known to within a pixel only, so the
    smallest value over the 3 x 3 integer shifts around the centroid's is taken (a half-pixel
    rounding flip of the centroid would otherwise misalign the rotated image by one pixel).
    """
    raw = np.asarray(stack)
    s = raw.astype(float)
    plane = s[s.shape[0] // 2] if s.ndim == 3 else s
    bg = float(np.median(plane))
    mad = float(np.median(np.abs(plane - bg)))
    floor = 1.0 if np.issubdtype(raw.dtype, np.integer) else 0.0
    plane = np.clip(plane - (bg + max(3.0 * 1.4826 * mad, floor)), 0, None)
    total = plane.sum()
    if total <= 0:
        raise ValueError("the focus stack is empty: no reflected light to centre on")
    yy, xx = np.indices(plane.shape)
    cy, cx = (yy * plane).sum() / total, (xx * plane).sum() / total
    sy, sx = round(2 * cy - (plane.shape[0] - 1)), round(2 * cx - (plane.shape[1] - 1))
    flipped = plane[::-1, ::-1]
    best = min(
        float(np.abs(plane - np.roll(flipped, (sy + dy, sx + dx), axis=(0, 1))).sum())
        for dy in (-1, 0, 1)
        for dx in (-1, 0, 1)
    )
    return best / float(total)


@dataclass
class CentringResult:
    """Outcome of :func:`centre_slm_half`.

    Attributes
    ----------
    half
        ``"exc"`` or ``"det"``.
    centre_px
        Pupil centre found (x, y) in the half's window pixels.
    moved_px
        Shift from the starting centre (x, y) pixels.
    asymmetry_before, asymmetry_after
        :func:`asymmetry` at the start and at the found centre.
    stacks_used
        Focus stacks acquired.
    """

    half: str
    centre_px: tuple[float, float]
    moved_px: tuple[float, float]
    asymmetry_before: float
    asymmetry_after: float
    stacks_used: int


def _vertex(x: np.ndarray, y: np.ndarray) -> float:
    i = int(np.argmin(y))
    if 0 < i < len(x) - 1:
        x3, y3 = x[i - 1 : i + 2], y[i - 1 : i + 2]
        a, b, _ = np.polyfit(x3, y3, 2)
        if a > 0:
            return float(np.clip(-b / (2 * a), x3[0], x3[-1]))
    return float(x[i])


def centre_slm_half(
    microscope: Any,
    half: str = "exc",
    *,
    search_px: float = 24.0,
    steps: int = 9,
    rounds: int = 2,
    amplitude_rad: float = 4.0,
    set_centre: Callable[[str, float, float], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CentringResult:
    """Find the pupil centre of one SLM half with a centre-symmetric pattern.

    Parameters
    ----------
    microscope
        A :class:`napari_reflao.acquisition.Microscope` (``display``, ``snap_stack``, ``layout``,
        ``core`` and ``slm``); the pattern centre is moved through the SLM device's
        ``<Half>CentreX_px`` / ``<Half>CentreY_px`` properties (or ``set_centre``).
    half
        ``"exc"`` or ``"det"``.
    search_px
        Half-width of the first scan (pixels); later rounds scan a quarter of the previous.
    steps
        Positions per scan line (odd, >= 3).
    rounds
        Scan rounds (each: x then y).
    amplitude_rad
        Strength of the centre-symmetric pattern.
    set_centre
        ``set_centre(half, x_px, y_px)``; default: the SLM device properties.
    progress
        ``progress(stacks, total)`` after each stack (``total = 2 + 2 * rounds * steps``); an
        exception it raises stops the scan there.

    Returns
    -------
    CentringResult
        The half's centre is left at the value found; the SLM is flat afterwards.
    """
    if half not in ("exc", "det"):
        raise ValueError(f"half must be 'exc' or 'det', got {half!r}")
    if steps < 3 or steps % 2 == 0:
        raise ValueError(f"steps must be odd and >= 3, got {steps}")
    prefix = "Exc" if half == "exc" else "Det"
    if set_centre is None:
        core, slm = microscope.core, microscope.slm

        def set_centre(h: str, x: float, y: float) -> None:
            core.setProperty(slm, f"{prefix}CentreX_px", x)
            core.setProperty(slm, f"{prefix}CentreY_px", y)

    geo = microscope.layout.geometry(half)
    x0, y0 = geo.centre_x_px, geo.centre_y_px
    n_modes = 28
    pattern = centre_symmetric_pattern(n_modes, amplitude_rad)
    total = 2 + 2 * rounds * steps
    used = 0

    def measure(x: float, y: float) -> float:
        nonlocal used
        set_centre(half, x, y)
        if half == "exc":
            microscope.display(pattern, None)
        else:
            microscope.display(None, pattern)
        used += 1
        value = asymmetry(microscope.snap_stack())
        if progress is not None:
            progress(used, total)
        return value

    before = measure(x0, y0)
    cx, cy = x0, y0
    width = search_px
    for _ in range(rounds):
        xs = cx + np.linspace(-width, width, steps)
        cx = _vertex(xs, np.array([measure(x, cy) for x in xs]))
        ys = cy + np.linspace(-width, width, steps)
        cy = _vertex(ys, np.array([measure(cx, y) for y in ys]))
        width /= 4.0
    after = measure(cx, cy)
    microscope.display(None, None)
    return CentringResult(half, (cx, cy), (cx - x0, cy - y0), before, after, used)


def correspondence_matrix(
    exc_rad: np.ndarray, det_rad: np.ndarray, ridge: float = 0.0
) -> np.ndarray:
    """Least-squares ``M`` (``J x J``) with ``det ~ M exc`` from paired coefficient sets.

    Parameters
    ----------
    exc_rad
        ``(K, J)`` excitation modulations displayed (radians).
    det_rad
        ``(K, J)`` detection aberrations read from their stacks (radians).
    ridge
        Optional Tikhonov regularisation (radians^2 per sample).

    Returns
    -------
    ndarray (J, J)
        Row ``i``: how each excitation mode shows in detection mode ``i``. Piston row/column 0.
    """
    e = np.asarray(exc_rad, dtype=float)
    d = np.asarray(det_rad, dtype=float)
    if e.ndim != 2 or e.shape != d.shape:
        raise ValueError(f"exc_rad and det_rad must both be (K, J); got {e.shape} and {d.shape}")
    k, j = e.shape
    if k < j:
        raise ValueError(f"need at least J={j} modulations for a J x J matrix, got K={k}")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(d))):
        raise ValueError("exc_rad and det_rad must be finite")
    a, b = e[:, 1:], d[:, 1:]
    gram = a.T @ a + ridge * k * np.eye(j - 1)
    m = np.linalg.solve(gram, a.T @ b).T
    out = np.zeros((j, j))
    out[1:, 1:] = m
    return out


def measure_correspondence(
    microscope: Any,
    predict_det: Callable[[np.ndarray], np.ndarray],
    n_modulations: int = 200,
    *,
    n_modes: int = 28,
    scale: float = 0.25,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Display random excitation modulations on a mirror and read them as detection aberrations.

    Parameters
    ----------
    microscope
        A :class:`napari_reflao.acquisition.Microscope` (``display``, ``snap_stack``) with a
        mirror at the sample plane.
    predict_det
        Stacks ``(K, P, M, M)`` -> detection aberrations ``(K, J)`` (radians), e.g. Network 3.
    n_modulations
        ``K``, at least ``n_modes``.
    n_modes
        ``J`` of the modulations and the matrix.
    scale
        Strength of the modulations: the paper's recipe times ``scale``.
    seed
        Seed of the modulations (the ``"independent"`` dataset recipe).
    progress
        ``progress(done, K)`` after each stack; an exception it raises stops the measurement.

    Returns
    -------
    tuple
        ``(M (J, J), exc (K, J), det (K, J))``, radians; the SLM is flat afterwards.
    """
    from napari_reflao.datasets import draw_modulations

    if n_modulations < n_modes:
        raise ValueError(f"n_modulations must be >= n_modes ({n_modes}), got {n_modulations}")
    mods = draw_modulations("independent", seed, 0, n_modulations, n_modes=n_modes, scale=scale)
    exc = mods[:, 0]
    stacks = []
    for i, e in enumerate(exc):
        microscope.display(e, None)
        stacks.append(np.asarray(microscope.snap_stack()))
        if progress is not None:
            progress(i + 1, n_modulations)
    microscope.display(None, None)
    det = np.asarray(predict_det(np.stack(stacks)), dtype=float)[:, :n_modes]
    return correspondence_matrix(exc, det), exc, det


MATRIX_KIND = "napari-reflao correspondence matrix"
"""The ``kind`` entry of a matrix file written by :func:`save_matrix`."""

_MAX_MATRIX_MODES = 1000  # a J x J matrix file holds at most this J


def save_matrix(matrix: np.ndarray, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Write a correspondence matrix as JSON (plain numbers, radians per radian); return the path.

    Refuses what :func:`load_matrix` would refuse (not square, not finite, near-singular:
    :func:`~napari_reflao.correction.check_correspondence_matrix`), and writes atomically: a
    temporary file renamed over ``path``, so a full disk keeps the previous matrix whole
    (``OSError`` naming the path), with the mode the umask gives.
    """
    from napari_reflao._util import atomic_write_text
    from napari_reflao.correction._gate import check_correspondence_matrix

    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"a correspondence matrix must be square, got {m.shape}")
    p = Path(path)
    check_correspondence_matrix(m, where=f"{p} (not written)")
    text = json.dumps({"kind": MATRIX_KIND, "J": m.shape[0], "matrix": m.tolist(),
                       "meta": meta or {}}, indent=1, allow_nan=False)
    atomic_write_text(p, text)
    return p


def load_matrix(path: str | Path, n_modes: int | None = None) -> np.ndarray:
    """Read a matrix written by :func:`save_matrix`; check its size against ``n_modes``.

    Raises
    ------
    ValueError
        Naming the file, for any bad content: not JSON, too large or too deeply nested, not a
        matrix file (another ``kind``, e.g. SLM coefficients), not a square finite list of
        lists of numbers, the wrong ``J``, or a near-singular matrix
        (:class:`~napari_reflao.correction.IllConditionedMatrixError`: its condition number and
        smallest singular value named).
    OSError
        A missing (``FileNotFoundError``) or unreadable file.
    """
    from napari_reflao._util import read_json
    from napari_reflao.correction._gate import check_correspondence_matrix

    p = Path(path)
    try:
        d = read_json(p, what="correspondence matrix file", max_bytes=64 << 20)
    except ValueError as e:  # "correspondence matrix file <path>: <reason>"
        reason = str(e).split(f"{p}: ", 1)[-1]
        raise ValueError(f"{p} is not a correspondence matrix file: {reason}") from None
    if not isinstance(d, dict) or "matrix" not in d:
        raise ValueError(f"{p} is not a correspondence matrix file: a JSON object with a "
                         "'matrix' entry is expected (reflao calibrate matrix writes one)")
    kind = d.get("kind", MATRIX_KIND)
    if kind != MATRIX_KIND:
        raise ValueError(f"{p} is not a correspondence matrix file: it is a {kind!r} file")
    rows = d["matrix"]
    ok = (isinstance(rows, list) and 2 <= len(rows) <= _MAX_MATRIX_MODES
          and all(isinstance(r, list) and len(r) == len(rows) for r in rows)
          and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                  and (not isinstance(v, int) or abs(v) <= 1e308) for r in rows for v in r))
    if not ok:
        raise ValueError(f"{p}: the matrix must be a square J x J list of lists of numbers "
                         f"(2 <= J <= {_MAX_MATRIX_MODES})")
    m = np.asarray(rows, dtype=float)
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{p}: the matrix must be square and finite, got shape {m.shape}")
    if n_modes is not None and m.shape[0] != n_modes:
        raise ValueError(
            f"{p} holds a {m.shape[0]} x {m.shape[0]} matrix but the network has J={n_modes} "
            "modes: calibrate again with this network"
        )
    return check_correspondence_matrix(m, where=str(p))
