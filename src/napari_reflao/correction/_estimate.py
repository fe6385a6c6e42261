"""What a correction reads and returns: the microscope it needs, its estimates and loop records.

The parts of network correction that are plain data and pure functions, beside the
:class:`~napari_reflao.correction.Corrector` that uses them (``_network``): the protocols a
microscope and a predictor meet, :func:`check_stack`, the guide-star mapping
:func:`excitation_from_detection`, the :class:`Estimate` and :class:`LoopResult` records, and the
checks of a loop's arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from napari_reflao.correction._refine import Refinement

__all__ = [
    "GUIDE_STAR_MAPPINGS",
    "Estimate",
    "LoopResult",
    "Predictor",
    "StackMicroscope",
    "check_stack",
    "excitation_from_detection",
]

GUIDE_STAR_MAPPINGS = ("point", "matrix", "mirror")


class StackMicroscope(Protocol):
    """What the correction needs of a microscope (``napari_reflao.acquisition.Microscope``).

    ``display(exc_rad, det_rad)`` shows coefficients (radians; ``None`` a flat half) and
    ``exc_rad`` / ``det_rad`` are what each half shows (``(J,)`` radians).
    """

    @property
    def exc_rad(self) -> np.ndarray: ...

    @property
    def det_rad(self) -> np.ndarray: ...

    def display(self, exc_rad: Any, det_rad: Any) -> None: ...

    def snap_stack(self) -> np.ndarray: ...


class Predictor(Protocol):
    """Maps focus stacks ``(B, P, M, M)`` uint8 to ``{"exc": (B, J) | None, "det": ...}``."""

    def __call__(self, stacks: np.ndarray) -> dict[str, np.ndarray | None]: ...


def check_stack(stack: np.ndarray, *, saturation_fraction: float = 0.01) -> list[str]:
    """Problems that make a focus stack unusable for prediction (empty list: fine).

    Parameters
    ----------
    stack
        ``(P, M, M)`` uint8 camera counts.
    saturation_fraction
        Largest tolerated fraction of pixels at 255 in any plane.

    Returns
    -------
    list of str
        Human-readable problems: an empty (dark) plane, a saturated plane.
    """
    s = np.asarray(stack)
    problems = []
    if s.ndim != 3:
        return [f"a focus stack must have shape (P, M, M), got {s.shape}"]
    for k, plane in enumerate(s):
        if plane.max() <= int(np.median(plane)) + 3:
            problems.append(
                f"camera plane {k} is empty (max {int(plane.max())} counts, no reflected focus): "
                "check the reflector is at focus and the light path is open"
            )
        sat = float(np.mean(plane >= 255))
        if sat > saturation_fraction:
            problems.append(
                f"camera plane {k} is saturated ({100 * sat:.1f} % of pixels at 255): "
                "reduce the exposure or gain"
            )
    return problems


def excitation_from_detection(
    det_rad: np.ndarray, mapping: str = "point", matrix: np.ndarray | None = None
) -> np.ndarray:
    """Excitation-path aberration (radians) implied by a detection-path estimate.

    Parameters
    ----------
    det_rad
        Detection aberration ``(J,)`` (Noll ``Z_1 .. Z_J``, radians), e.g. Network 3's output.
    mapping
        ``"point"`` (point-like guide star: identity), ``"matrix"`` (the calibrated
        correspondence matrix, ``M^-1 d``) or ``"mirror"`` (mirror-like reflector under a
        twice-crossed aberration: even part of ``d`` halved).
    matrix
        ``(J, J)`` correspondence matrix with ``d = M e`` (for ``"matrix"``).
    """
    d = np.asarray(det_rad, dtype=float)
    if d.ndim != 1 or not np.all(np.isfinite(d)):
        raise ValueError(f"det_rad must be a finite 1-D coefficient vector, got shape {d.shape}")
    if mapping == "point":
        return d.copy()
    if mapping == "mirror":
        from napari_reflao.optics.zernike import parity_vector

        return np.where(parity_vector(d.size) > 0, d / 2.0, 0.0)
    if mapping != "matrix":
        raise ValueError(f"mapping must be one of {GUIDE_STAR_MAPPINGS}, got {mapping!r}")
    if matrix is None:
        raise ValueError(
            "mapping='matrix' needs the correspondence matrix: run `reflao calibrate` "
            "(napari_reflao.correction.measure_correspondence) and pass it"
        )
    m = np.asarray(matrix, dtype=float)
    if m.shape != (d.size, d.size):
        raise ValueError(
            f"the correspondence matrix is {m.shape} but the prediction has J={d.size} modes; "
            "calibrate with the same number of modes as the network"
        )
    # piston is not observable: solve for Z2..ZJ
    e = np.zeros_like(d)
    e[1:] = np.linalg.lstsq(m[1:, 1:], d[1:], rcond=None)[0]
    return e


@dataclass
class Estimate:
    """Aberrations estimated from one or more stacks (radians, Noll ``Z_1 .. Z_J``).

    Attributes
    ----------
    exc_rad
        Excitation-path total aberration (what the excitation light meets, SLM included).
    det_rad
        Detection-path total aberration, or ``None`` when the network has no such output.
    per_stack
        The prediction of each stack, ``{"exc": (K, J) | None, "det": (K, J) | None}`` (and
        ``"exc_sigma"`` / ``"det_sigma"`` when the network has a variance head).
    exc_sigma_rad, det_sigma_rad
        Calibrated standard deviation of each coefficient of ``exc_rad`` / ``det_rad``
        (``(J,)`` radians, piston 0), or ``None`` when the network has no variance head. Over
        ``K`` averaged stacks it is the mean of the per-stack sigmas: the standard deviation
        of a mean of ``K`` errors is at most that, whatever their correlation (the stacks of
        one sample share its aberration, so their errors are far from independent and
        ``sigma / sqrt(K)`` would be overconfident). In guide-star mode the detection sigma is
        carried through the mapping (identity; halved even modes; ``|M^-1|`` for the matrix).
    refinement
        With refinement on (:class:`Corrector` ``refine``): the fit of the forward model to
        the stacks that replaced the network's estimate in the modes it saw
        (:class:`~napari_reflao.correction.Refinement`); ``None`` otherwise.
    network_exc_rad
        With refinement: the network's own excitation estimate, before the fit.
    exc_modes
        The excitation modes (Noll) this estimate is for, set by
        :func:`~napari_reflao.correction.mask_estimate`: :meth:`Corrector.apply
        <napari_reflao.correction.Corrector.apply>` leaves every other mode as the SLM shows
        it, drawn through a registration map too (``None``: all modes).
    """

    exc_rad: np.ndarray
    det_rad: np.ndarray | None
    per_stack: dict[str, np.ndarray | None] = field(default_factory=dict)
    exc_sigma_rad: np.ndarray | None = None
    det_sigma_rad: np.ndarray | None = None
    refinement: Refinement | None = None
    network_exc_rad: np.ndarray | None = None
    exc_modes: tuple[int, ...] | None = None

    @property
    def n_stacks(self) -> int:
        """How many stacks were averaged."""
        v = self.per_stack.get("exc")
        if v is None:
            v = self.per_stack.get("det")
        return 0 if v is None else len(v)


@dataclass
class LoopResult:
    """Outcome of :meth:`Corrector.closed_loop`.

    Attributes
    ----------
    correction_rad
        Excitation correction left displayed (radians).
    residual_rms_rad
        Predicted residual RMS (radians, Z2..ZJ) before each iteration's update.
    iterations
        Updates applied.
    stacks_used
        Focus stacks acquired.
    elapsed_s
        Wall time.
    signal_history
        With ``signal``: the measured signal of the state the loop started from and after each
        update it kept (the signal's units, e.g. two-photon counts per pixel); else empty.
    signal_measurements
        Calls of ``signal`` (each one two-photon frame or more, on a rig).
    stopped_by
        Why the loop ended: ``"iterations"`` (``max_iterations`` updates), ``"residual"`` (the
        predicted residual stopped falling; without ``signal`` only) or ``"signal"`` (an update
        lowered the measured signal and was taken back).
    """

    correction_rad: np.ndarray
    residual_rms_rad: list[float]
    iterations: int
    stacks_used: int
    elapsed_s: float
    signal_history: list[float] = field(default_factory=list)
    signal_measurements: int = 0
    stopped_by: str = "iterations"


def _combined_sigma(sigma: Any) -> np.ndarray | None:
    """Per-mode sigma of the mean of ``K`` stacks' predictions: the mean of their sigmas.

    ``sd(mean_k X_k) <= mean_k sd(X_k)`` for any correlation (Minkowski), with equality when
    the errors are fully correlated, as for stacks of one sample.
    """
    if sigma is None:
        return None
    s = np.asarray(sigma, dtype=float)
    return s.mean(axis=0) if s.ndim == 2 else s.copy()


def _mapped_sigma(
    det_sigma: np.ndarray, mapping: str, matrix: np.ndarray | None
) -> np.ndarray:
    """Sigma of :func:`excitation_from_detection`'s result, for independent mode errors.

    The mappings are linear, ``e = A d``: ``var(e_i) = sum_k A_ik^2 var(d_k)``. ``"mirror"``
    sets the odd modes to 0 by assumption (sigma 0: nothing of them is applied from ``d``).
    """
    s = np.asarray(det_sigma, dtype=float)
    if mapping == "point":
        return s.copy()
    if mapping == "mirror":
        from napari_reflao.optics.zernike import parity_vector

        return np.where(parity_vector(s.size) > 0, s / 2.0, 0.0)
    assert matrix is not None
    m = np.asarray(matrix, dtype=float)
    out = np.zeros_like(s)
    inv = np.linalg.pinv(m[1:, 1:])
    out[1:] = np.sqrt((inv**2) @ (s[1:] ** 2))
    return out


def _check_gain(gain: Any) -> float:
    """The step gain of an update: a number in (0, 1.5], else ``ValueError``."""
    g = float(gain) if isinstance(gain, (int, float, np.number)) and not isinstance(
        gain, bool) else math.nan
    if not (math.isfinite(g) and 0 < g <= 1.5):
        raise ValueError(f"gain must be in (0, 1.5], got {gain!r}")
    return g


def _check_offsets(z_offsets_um: Any) -> list[float] | None:
    """Axial offsets (micrometres) as finite floats, at least one; ``None`` stays ``None``."""
    if z_offsets_um is None:
        return None
    try:
        z = [float(v) for v in z_offsets_um]
    except (TypeError, ValueError):
        raise ValueError(f"z_offsets_um must be a list of numbers (micrometres), got "
                         f"{z_offsets_um!r}") from None
    if not z or not all(math.isfinite(v) for v in z):
        raise ValueError(f"z_offsets_um must be one or more finite offsets (micrometres), got "
                         f"{z_offsets_um!r}")
    return z


def _rms(c: np.ndarray) -> float:
    return float(np.sqrt(np.sum(np.asarray(c)[1:] ** 2)))
