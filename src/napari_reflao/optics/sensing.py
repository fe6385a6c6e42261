"""Sensing analysis: which excitation and detection modes a given setup can tell apart.

The cameras of the reflected-light microscope see a focus stack ``I(c_exc, c_det)``. Whether a
network (or any estimator) can recover the excitation and the detection aberration *separately*
is, to first order, a property of the Jacobian of the noise-free stack with respect to the
``2J`` coefficients (radians), ordered ``(exc Z1..ZJ, det Z1..ZJ)``:

- In the ideal pupil-plane model with a plane mirror at focus, the return pupil is
  ``P_exc(-rho) exp(i phi_det(rho))``, so the cameras only see the combined phase
  ``(-1)^m c_exc + c_det``: the excitation column of mode ``j`` is exactly ``(-1)^m`` times its
  detection column, and ``J - 1`` directions of the ``2(J - 1)`` non-piston coefficients are
  invisible (DESIGN.md, "Identifiability").
- Physics that breaks the symmetry (an off-conjugate excitation SLM, a layer at a finite
  distance from the reflector, ...) makes the columns differ; how much they differ is what this
  module measures.

Definitions (all computed on the ``K = 2(J - 1)`` non-piston columns ``a_k`` of the Jacobian):

sensitivity
    ``||a_k||_2``: root-sum-square over all camera pixels of the change of the peak-normalised
    intensity per radian of the mode (``1/rad``; it grows with the camera field and sampling).
separability
    ``||a_k - proj_{span(a_i, i != k)} a_k|| / ||a_k||``: the fraction of the mode's signal that
    no combination of the other ``K - 1`` coefficients can mimic. ``0``: indistinguishable from
    the others; ``1``: orthogonal to all of them. For a linear least-squares estimate from white
    noise of standard deviation ``sigma``, the error of coefficient ``k`` is exactly
    ``sigma / (sensitivity * separability)``: the separability is the inverse noise amplification
    caused by the other unknowns.
pairwise separability
    ``sin`` of the angle between the excitation and detection columns of the same mode (only
    that pair considered). The ideal mirror gives ``0`` for every mode.
separable
    ``separability >= threshold`` (default 0.1: at most 10x noise amplification with respect to
    an orthogonal mode).
crb_rad
    Cramer-Rao lower bound (radians) on the standard deviation of any unbiased estimate of the
    coefficient from *one* 8-bit focus stack with the default camera noise
    (:class:`~napari_reflao.optics.parameters.CameraModel`: auto-exposure to 240 counts, shot
    noise at 10 photoelectrons per count, 0.6 counts read noise, 1/12 count^2 quantisation),
    linearised at the operating point, all other ``2J - 3`` coefficients unknown.
    ``crb_one_path_rad`` is the same bound with the other path known: it measures how well the
    combined return phase is sensed, ``crb_rad / crb_one_path_rad`` what the split costs.

Singular values are those of the **column-normalised** Jacobian (each non-piston column divided
by its sensitivity): they measure identifiability independently of how bright a mode's signature
is (tip/tilt is ~5x more sensitive than the highest modes); the raw sensitivities are reported per
mode. The numerical rank counts singular values above ``rtol`` times the largest one.

Finite-difference accuracy: central differences have a truncation error of about
``1.2 step_rad^2`` relative to each column (measured with N = 64, M = 64, J = 15, typical
imperfections: ``1.2e-6`` at ``step_rad = 1e-3``, spectral norm ``2e-6``), and a rounding error of
about ``1e-15 / step_rad``. The default ``rtol = 1e-5`` is five times the truncation error at the
default step, so no singular value is called nonzero or zero because of differencing error;
:func:`sensing_analysis` refuses ``rtol < 2 step_rad^2``. Separabilities below ~``1e-5`` are
likewise not resolved at the default step (in the ideal model they come out ~``1e-13`` because
the exc and det columns then share their differencing error exactly).
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from napari_reflao._util import to_plain
from napari_reflao.optics.forward import ForwardModel
from napari_reflao.optics.parameters import CameraModel, Sample
from napari_reflao.optics.zernike import noll_to_nm, parity

__all__ = [
    "ModeSensing",
    "ParitySummary",
    "SensingReport",
    "camera_jacobian",
    "sensing_analysis",
]

PATHS = ("exc", "det")
DEFAULT_RTOL = 1e-5
DEFAULT_THRESHOLD = 0.1
_PROJ_RTOL = 1e-12  # directions of the "other columns" below this (relative) are roundoff


# ----------------------------------------------------------------------------- Jacobian
def _numpy_double(model: ForwardModel) -> ForwardModel:
    """``model`` itself if it is numpy/double, else an equivalent numpy/double model."""
    info = model.describe()
    if info["backend"] == "numpy" and info["precision"] == "double":
        return model
    return ForwardModel(
        model.params,
        model.imperfections,
        model.n_modes,
        backend="numpy",
        precision="double",
        check_sampling=model.check_sampling,
    )


def _operating_vector(c: Any, n_modes: int, name: str) -> np.ndarray:
    if c is None:
        return np.zeros(n_modes)
    a = np.asarray(c, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D coefficient vector (J,), got shape {a.shape}")
    if a.size > n_modes:
        raise ValueError(f"{name} has {a.size} modes but the model has n_modes={n_modes}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf; coefficients must be finite radians")
    out = np.zeros(n_modes)
    out[: a.size] = a
    return out


def camera_jacobian(
    model: ForwardModel,
    exc_rad: Any,
    det_rad: Any,
    sample: Sample | None = None,
    step_rad: float = 1e-3,
    *,
    chunk_size: int = 32,
) -> np.ndarray:
    """Jacobian of the noise-free camera stack with respect to the ``2J`` SLM coefficients.

    Central finite differences of :meth:`ForwardModel.intensity_stack` (numpy backend, double
    precision: a torch or single-precision model is rebuilt as numpy/double with the same
    optics). All ``2 * 2J`` perturbed coefficient sets form one batch, evaluated
    ``chunk_size`` sets at a time to bound memory.

    Parameters
    ----------
    model
        The forward model (its optics, imperfections and ``J = n_modes``).
    exc_rad, det_rad
        Operating point: excitation and detection SLM coefficients, radians, shape ``(J,)``
        (shorter vectors are zero-padded; ``None`` for zero).
    sample
        The sample (reflector, sample aberration, layer); default a mirror at focus.
    step_rad
        Finite-difference step, radians (truncation error ~``1.2 step_rad^2`` relative).
    chunk_size
        Perturbed sets per forward-model call (rounded up to an even number).

    Returns
    -------
    ndarray, shape (P * M * M, 2J), float64
        ``d I / d c`` in peak-normalised intensity per radian; rows are the flattened
        ``(P, M, M)`` camera stack (plane-major), columns ``(exc Z1..ZJ, det Z1..ZJ)``.
        The two piston columns are zero: piston is invisible.
    """
    if not (isinstance(step_rad, (int, float)) and math.isfinite(step_rad) and 0 < step_rad <= 0.1):
        raise ValueError(f"step_rad must be a finite number in (0, 0.1] radians, got {step_rad!r}")
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
    model = _numpy_double(model)
    j = model.n_modes
    e0 = _operating_vector(exc_rad, j, "exc_rad")
    d0 = _operating_vector(det_rad, j, "det_rad")
    # rows 2k and 2k + 1: coefficient k (of the concatenated 2J vector) at +step and -step
    both = np.tile(np.concatenate([e0, d0]), (4 * j, 1))
    k = np.arange(2 * j)
    both[2 * k, k] += step_rad
    both[2 * k + 1, k] -= step_rad
    chunk = int(chunk_size) + int(chunk_size) % 2  # keep +/- pairs in one chunk
    rows = None
    jac_t: np.ndarray | None = None
    for start in range(0, 4 * j, chunk):
        block = both[start : start + chunk]
        stack = np.asarray(model.intensity_stack(block[:, :j], block[:, j:], sample))
        flat = stack.reshape(block.shape[0], -1)
        if jac_t is None:
            rows = flat.shape[1]
            jac_t = np.empty((2 * j, rows))
        jac_t[start // 2 : (start + block.shape[0]) // 2] = (flat[0::2] - flat[1::2]) / (
            2.0 * step_rad
        )
    assert jac_t is not None and rows is not None
    jac_t[0] = 0.0  # piston: exactly invisible (the SLM bases hold it at zero)
    jac_t[j] = 0.0
    return jac_t.T


# ----------------------------------------------------------------------------- linear algebra
def _unit_columns(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norms = np.linalg.norm(a, axis=0)
    safe = np.where(norms > 0, norms, 1.0)
    return a / safe, norms


def _separabilities(unit: np.ndarray) -> np.ndarray:
    """Distance of each unit column from the span of the others (0 .. 1)."""
    k = unit.shape[1]
    # R of a QR factorisation has the same inner products between columns, and is K x K
    r: np.ndarray = np.asarray(np.linalg.qr(unit, mode="r")) if unit.shape[0] > k else unit
    out = np.zeros(k)
    for i in range(k):
        col = r[:, i]
        size = float(np.linalg.norm(col))
        if size == 0.0:
            continue
        others = np.delete(r, i, axis=1)
        u, s, _ = np.linalg.svd(others, full_matrices=False)
        keep = s > _PROJ_RTOL * s[0] if s.size and s[0] > 0 else np.zeros(s.shape, bool)
        basis = u[:, keep]
        resid = col - basis @ (basis.T @ col)
        out[i] = min(1.0, float(np.linalg.norm(resid)) / size)
    return out


def _sin_angle(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na == 0.0 or nb == 0.0:
        return 0.0
    ua, ub = a / na, b / nb
    return min(1.0, float(np.linalg.norm(ua - (ua @ ub) * ub)))


def _rank(unit: np.ndarray, rtol: float) -> tuple[np.ndarray, int, np.ndarray]:
    _, s, vt = np.linalg.svd(unit, full_matrices=False)
    rank = int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0
    return s, rank, vt


def _noise_sigma(stack: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Per-pixel noise standard deviation in peak-normalised intensity units."""
    if camera.exposure is None:
        scale = camera.auto_level_counts / max(float(stack.max()), 1e-30)
    else:
        scale = camera.exposure
    counts = np.clip(stack * scale, 0.0, None)
    var = np.full(counts.shape, 1.0 / 12.0)  # rounding to integer counts
    if camera.noise:
        var = var + counts / camera.photons_per_count + camera.read_noise_counts**2
    return np.asarray(np.sqrt(var).ravel() / scale, dtype=float)


# ----------------------------------------------------------------------------- report
@dataclass(frozen=True)
class ModeSensing:
    """How well one mode of one SLM half is sensed.

    Attributes
    ----------
    j
        Noll index (>= 2).
    n, m
        Radial order and signed azimuthal frequency.
    parity
        ``+1`` (even ``m``) or ``-1`` (odd ``m``).
    path
        ``"exc"`` or ``"det"``.
    sensitivity
        Column norm of the Jacobian, peak-normalised intensity per radian (root-sum-square over
        all camera pixels).
    separability
        Fraction (0..1) of the column orthogonal to all other non-piston columns.
    pairwise_separability
        ``sin`` of the angle to the same mode of the other path (0..1).
    crb_rad
        Cramer-Rao bound (radians) on the estimate from one stack with default camera noise,
        all other ``2J - 3`` coefficients unknown; ``None`` when the mode is not sensed at all.
    crb_one_path_rad
        The same bound when the other path is known (only the ``J - 2`` other coefficients of
        this path unknown): how well the combined return phase is sensed.
    separable
        ``separability >= threshold`` of the report.
    """

    j: int
    n: int
    m: int
    parity: int
    path: str
    sensitivity: float
    separability: float
    pairwise_separability: float
    crb_rad: float | None
    crb_one_path_rad: float | None
    separable: bool


@dataclass(frozen=True)
class ParitySummary:
    """Summary over the modes of one path and one inversion parity.

    Attributes
    ----------
    path
        ``"exc"`` or ``"det"``.
    parity
        ``"even"`` (even ``m``: modes 4, 5, 6, 11-15, 22-28) or ``"odd"`` (2, 3, 7-10, 16-21).
    modes
        Noll indices included.
    median_separability, min_separability
        Of :attr:`ModeSensing.separability`.
    median_pairwise_separability
        Of :attr:`ModeSensing.pairwise_separability`.
    median_sensitivity
        Of :attr:`ModeSensing.sensitivity` (per radian).
    median_crb_rad, median_crb_one_path_rad
        Of :attr:`ModeSensing.crb_rad` and :attr:`ModeSensing.crb_one_path_rad` (radians);
        ``None`` if any mode is not sensed.
    n_separable
        How many of the modes are separable.
    """

    path: str
    parity: str
    modes: tuple[int, ...]
    median_separability: float
    min_separability: float
    median_pairwise_separability: float
    median_sensitivity: float
    median_crb_rad: float | None
    median_crb_one_path_rad: float | None
    n_separable: int


@dataclass(frozen=True)
class SensingReport:
    """Result of :func:`sensing_analysis` (plain data; :meth:`to_dict` is JSON-serialisable).

    Attributes
    ----------
    n_modes
        ``J`` (modes per SLM half, piston included).
    columns
        Labels of the ``K = 2(J - 1)`` analysed columns: ``"exc Z2" .. "det ZJ"``.
    singular_values
        Singular values of the column-normalised ``K``-column Jacobian, descending
        (dimensionless; the largest is between 1 and ``sqrt(K)``).
    rank, null_space_dim
        Numerical rank (singular values ``> rtol * max``) and ``K - rank``.
    rank_exc, rank_det
        Rank of the excitation block and of the detection block alone (``J - 1`` each when every
        mode of the combined return phase is sensed).
    null_space
        Orthonormal basis of the numerical null space, in coefficient space (radians),
        components ordered as :attr:`columns`: the coefficient changes the cameras do not see.
    modes
        One :class:`ModeSensing` per column (exc Z2..ZJ, then det Z2..ZJ).
    parity_summary
        One :class:`ParitySummary` per (path, parity).
    rtol, threshold, step_rad
        Rank tolerance, separability threshold, finite-difference step (radians).
    exc_rad, det_rad
        Operating point (radians, ``(J,)``).
    config
        The optics, imperfections and sample analysed (plain data).
    """

    n_modes: int
    columns: tuple[str, ...]
    singular_values: tuple[float, ...]
    rank: int
    null_space_dim: int
    rank_exc: int
    rank_det: int
    null_space: tuple[tuple[float, ...], ...]
    modes: tuple[ModeSensing, ...]
    parity_summary: tuple[ParitySummary, ...]
    rtol: float
    threshold: float
    step_rad: float
    exc_rad: tuple[float, ...]
    det_rad: tuple[float, ...]
    config: dict[str, Any] = field(default_factory=dict)

    def mode(self, j: int, path: str) -> ModeSensing:
        """The entry of Noll mode ``j`` (>= 2) of ``path`` (``"exc"`` or ``"det"``)."""
        for entry in self.modes:
            if entry.j == j and entry.path == path:
                return entry
        raise ValueError(f"no mode j={j} on path {path!r} (analysed: Z2..Z{self.n_modes}, exc/det)")

    def summary(self, path: str, parity_name: str) -> ParitySummary:
        """The :class:`ParitySummary` of ``path`` and ``parity_name`` (``"even"``/``"odd"``)."""
        for s in self.parity_summary:
            if s.path == path and s.parity == parity_name:
                return s
        raise ValueError(f"no summary for path={path!r}, parity={parity_name!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable dict (non-finite numbers become ``None``)."""
        return {k: to_plain(getattr(self, k), nonfinite="null") for k in self.__dataclass_fields__}

    def conclusion(self) -> str:
        """What the numbers show, in words: identifiability (rank), then noise amplification.

        Full rank says that every mode changes the stack in its own way (distinguishable in
        principle); the separability says at what cost: ``1 / separability`` is the factor by
        which the other unknowns amplify the camera noise on a coefficient, and a mode counts
        as separable when that factor is at most ``1 / threshold``.

        Returns
        -------
        str
            Two or three sentences, ending in the one-stack bounds on the split (``crb``) and on
            the combined return phase (``crb1``).
        """
        k = len(self.modes)
        sep = np.array([m.separability for m in self.modes], dtype=float)
        amp = 1.0 / np.maximum(sep, 1e-300)
        n_ok = sum(m.separable for m in self.modes)
        limit = 1.0 / self.threshold if self.threshold > 0 else math.inf
        if self.null_space_dim > 0:
            first = (
                f"Rank {self.rank} of {k}: {self.null_space_dim} combinations of excitation and "
                "detection coefficients leave the stack unchanged (the null space), so along "
                "them the cameras cannot tell the two paths apart at all."
            )
        else:
            first = (
                f"Full rank ({self.rank} of {k}, no null space): every excitation and detection "
                "mode changes the stack in its own way, so all are distinguishable in principle."
            )
        if amp.min() > 1e6:
            spread = "more than a million (separability ~0)"
        else:
            spread = (f"{_times(float(amp.min()))} to {_times(float(amp.max()))} "
                      f"(median {_times(float(np.median(amp)))})")
        if n_ok == k:
            second = (f"All {k} modes are separable: 1/separability, the factor by which the "
                      "other unknowns amplify the camera noise on a coefficient, is "
                      f"{spread}, within the {limit:g}x the threshold allows.")
        elif n_ok == 0:
            second = (f"{'But n' if self.null_space_dim == 0 else 'N'}o mode reaches "
                      f"separability {self.threshold:g}: 1/separability, the factor by which "
                      "the other unknowns amplify the camera noise on a coefficient, is "
                      f"{spread}, above the {limit:g}x the threshold allows, so 0 of {k} count "
                      "as separable.")
        else:
            second = (f"{n_ok} of {k} modes reach separability {self.threshold:g} (noise "
                      f"amplification <= {limit:g}x); over all modes the other unknowns amplify "
                      f"the camera noise {spread}.")
        crb = [m.crb_rad for m in self.modes if m.crb_rad is not None]
        crb1 = [m.crb_one_path_rad for m in self.modes if m.crb_one_path_rad is not None]
        third = ""
        if crb1 and self.null_space_dim == 0 and len(crb) == k:
            third = (f" One 8-bit stack pins the combined return phase to "
                     f"{1e3 * float(np.median(crb1)):.2g} mrad (crb1, median) but the "
                     f"excitation/detection split only to {min(crb):.2g}-{max(crb):.2g} rad "
                     "(crb).")
        return f"{first} {second}{third}"

    def to_text(self) -> str:
        """Human-readable table: one line per mode, the per-parity summary, the conclusion."""
        k = len(self.columns)
        sv = np.asarray(self.singular_values)
        rel = sv / sv[0] if sv.size and sv[0] > 0 else sv
        lines = [
            f"Sensing analysis: J={self.n_modes} (Z2..Z{self.n_modes} per path, K={k} columns)",
            *_config_lines(self.config),
            f"  operating point: exc {np.linalg.norm(self.exc_rad):.3g} rad RMS, "
            f"det {np.linalg.norm(self.det_rad):.3g} rad RMS; step {self.step_rad:g} rad",
            f"  rank {self.rank} of {k} (rtol {self.rtol:g}), null space dim "
            f"{self.null_space_dim}; exc block rank {self.rank_exc}, det block rank "
            f"{self.rank_det} (of {self.n_modes - 1})",
            f"  singular values / max: largest {[round(float(v), 3) for v in rel[:3]]}, "
            f"smallest {[float(f'{v:.2g}') for v in rel[-3:]]}",
            "",
            "  sens: |dI/dc| per rad; separ: separability from all other columns; pair: from the",
            "  same mode of the other path; crb: Cramer-Rao bound (rad) from one 8-bit stack, both",
            f"  paths unknown / other path known; ok: separ >= {self.threshold:g}",
            "",
            "   j (n, m) p |  exc: sens   separ   pair     crb    crb1  ok |  det: sens   separ"
            "   pair     crb    crb1  ok",
        ]
        half = len(self.modes) // 2

        def num(v: float | None) -> str:
            return "      -" if v is None else f"{v:7.1e}"

        for e, d in zip(self.modes[:half], self.modes[half:], strict=True):
            cells = [
                f"{x.sensitivity:9.3g} {x.separability:7.1e} {x.pairwise_separability:6.2g} "
                f"{num(x.crb_rad)} {num(x.crb_one_path_rad)} {'yes' if x.separable else ' no'}"
                for x in (e, d)
            ]
            par = "+" if e.parity > 0 else "-"
            lines.append(f"  {e.j:2d} ({e.n}, {e.m:+d}) {par} | {cells[0]} | {cells[1]}")
        lines += [
            "",
            "  path parity modes  median separ  min separ  median pair  median crb  median crb1"
            "  separable",
        ]
        for s in self.parity_summary:
            lines.append(
                f"  {s.path:4s} {s.parity:5s} {len(s.modes):5d}  {s.median_separability:12.3g}"
                f"  {s.min_separability:9.3g}  {s.median_pairwise_separability:11.3g}"
                f"  {num(s.median_crb_rad):>10s}  {num(s.median_crb_one_path_rad):>11s}"
                f"  {s.n_separable:5d}/{len(s.modes)}"
            )
        lines += ["", *textwrap.wrap(self.conclusion(), 96, initial_indent="  ",
                                     subsequent_indent="  ")]
        return "\n".join(lines)


def _times(v: float) -> str:
    """A noise amplification factor to two digits: ``1.4x``, ``610x``, ``22000x``, ``>1e6x``."""
    if v > 1e6:
        return ">1e6x"
    return f"{v:.2g}x" if v < 100 else f"{float(f'{v:.2g}'):.0f}x"


def _config_lines(config: dict[str, Any]) -> list[str]:
    params, imp, smp = config.get("params"), config.get("imperfections"), config.get("sample")
    out = []
    if params:
        out.append(
            f"  optics: pupil {params['pupil_size_px']} px, camera {params['camera_size_px']} px "
            f"at {params['camera_pitch']:g} lambda/NA, planes {params['defocus_planes_rad']} rad "
            f"(Z4), pinhole {params['pinhole_diameter']}"
        )
    if imp:
        if config.get("imperfections_ideal"):
            out.append("  imperfections: none (ideal registration, conjugate SLM)")
        else:
            er, dr = imp["exc_registration"], imp["det_registration"]
            out.append(
                f"  imperfections: exc SLM {imp['exc_slm_offset_mm']:g} mm off-conjugate; "
                f"registration exc shift ({er['shift_x']:g}, {er['shift_y']:g}) scale "
                f"{er['scale']:g} rot {er['rotation_deg']:g} deg, det shift ({dr['shift_x']:g}, "
                f"{dr['shift_y']:g}) scale {dr['scale']:g} rot {dr['rotation_deg']:g} deg"
            )
    if smp:
        layer = "none"
        if smp.get("layer_rad") is not None:
            rms = float(np.linalg.norm(smp["layer_rad"][1:]))
            dist = smp.get("layer_distance_um")
            where = "pupil plane" if dist is None else f"{dist:g} um above the reflector"
            layer = f"{rms:.3g} rad RMS at {where}"
        out.append(
            f"  sample: {smp['reflector']} at z = {smp['mirror_z_um']:g} um, layer {layer}"
        )
    return out


def _config(model: ForwardModel, sample: Sample) -> dict[str, Any]:
    info = model.describe()
    return {
        "params": to_plain(info["params"], nonfinite="null"),
        "imperfections": to_plain(info["imperfections"], nonfinite="null"),
        "imperfections_ideal": bool(model.imperfections.is_ideal),
        "sample": to_plain(sample, nonfinite="null"),
    }


def sensing_analysis(
    model: ForwardModel,
    exc_rad: Any = None,
    det_rad: Any = None,
    sample: Sample | None = None,
    *,
    step_rad: float = 1e-3,
    rtol: float = DEFAULT_RTOL,
    threshold: float = DEFAULT_THRESHOLD,
    camera: CameraModel | None = None,
    chunk_size: int = 32,
) -> SensingReport:
    """Which excitation and detection modes the cameras can tell apart, at one operating point.

    Parameters
    ----------
    model
        Forward model (optics, imperfections, ``J = n_modes >= 2``). Evaluated with the numpy
        backend in double precision.
    exc_rad, det_rad
        Operating point, radians, ``(J,)``; ``None`` for zero. At exactly zero aberration the
        in-focus plane alone is blind to even modes to first order; the defocused planes sense
        them, so the combined rank (:attr:`SensingReport.rank_det`) is still ``J - 1``.
    sample
        The sample; default a mirror at focus with no sample aberration.
    step_rad
        Finite-difference step in radians (see the module notes on accuracy).
    rtol
        Relative singular-value tolerance of the numerical rank (default ``1e-5``; must be at
        least ``2 step_rad^2``, the finite-difference resolution).
    threshold
        Separability (0..1) from which a mode is called separable (default 0.1).
    camera
        Noise model of the Cramer-Rao bounds (default :class:`CameraModel`).
    chunk_size
        Perturbed coefficient sets per forward-model call.

    Returns
    -------
    SensingReport
    """
    model = _numpy_double(model)
    j = model.n_modes
    if j < 2:
        raise ValueError(f"the sensing analysis needs n_modes >= 2 (piston is invisible), got {j}")
    if not (isinstance(rtol, (int, float)) and math.isfinite(rtol) and 0 < rtol < 1):
        raise ValueError(f"rtol must be a number in (0, 1), got {rtol!r}")
    if isinstance(step_rad, (int, float)) and rtol < 2.0 * step_rad**2:
        raise ValueError(
            f"rtol={rtol:g} is below the finite-difference resolution 2*step_rad^2="
            f"{2.0 * step_rad**2:g}; reduce step_rad or raise rtol"
        )
    if not (isinstance(threshold, (int, float)) and 0 <= threshold <= 1):
        raise ValueError(f"threshold must be a number in [0, 1], got {threshold!r}")
    sample = sample if sample is not None else Sample()
    camera = camera if camera is not None else CameraModel()
    e0 = _operating_vector(exc_rad, j, "exc_rad")
    d0 = _operating_vector(det_rad, j, "det_rad")

    jac = camera_jacobian(model, e0, d0, sample, step_rad, chunk_size=chunk_size)
    keep = [i for i in range(2 * j) if i % j != 0]  # drop the two piston columns
    a = jac[:, keep]
    nk = j - 1
    unit, norms = _unit_columns(a)
    sv, rank, vt = _rank(unit, rtol)
    _, rank_exc, _ = _rank(unit[:, :nk], rtol)
    _, rank_det, _ = _rank(unit[:, nk:], rtol)
    sep = _separabilities(unit)
    pair = np.array([_sin_angle(a[:, i], a[:, i + nk]) for i in range(nk)])
    pair = np.concatenate([pair, pair])

    # null space in coefficient (radian) space: v_rad = v / norms, re-orthonormalised
    null_unit = vt[rank:]
    if null_unit.shape[0]:
        null_rad = null_unit / np.where(norms > 0, norms, 1.0)
        q, _ = np.linalg.qr(null_rad.T)
        null_rad = q.T
    else:
        null_rad = null_unit

    # Cramer-Rao bounds: separability of the noise-whitened columns
    stack = np.asarray(model.intensity_stack(e0, d0, sample))
    white = a / _noise_sigma(stack, camera)[:, None]
    wunit, wnorms = _unit_columns(white)
    info = wnorms * _separabilities(wunit)
    info_one = wnorms * np.concatenate(
        [_separabilities(wunit[:, :nk]), _separabilities(wunit[:, nk:])]
    )

    modes: list[ModeSensing] = []
    columns: list[str] = []
    for col in range(2 * nk):
        path = PATHS[col // nk]
        jj = col % nk + 2
        n, m = noll_to_nm(jj)
        columns.append(f"{path} Z{jj}")
        modes.append(
            ModeSensing(
                j=jj,
                n=n,
                m=m,
                parity=parity(jj),
                path=path,
                sensitivity=float(norms[col]),
                separability=float(sep[col]),
                pairwise_separability=float(pair[col]),
                crb_rad=float(1.0 / info[col]) if info[col] > 0 else None,
                crb_one_path_rad=float(1.0 / info_one[col]) if info_one[col] > 0 else None,
                separable=bool(sep[col] >= threshold),
            )
        )
    summaries = []
    for path in PATHS:
        for par_name, par in (("even", 1), ("odd", -1)):
            sel = [x for x in modes if x.path == path and x.parity == par]
            if not sel:
                continue
            crbs = [x.crb_rad for x in sel]
            crbs1 = [x.crb_one_path_rad for x in sel]
            summaries.append(
                ParitySummary(
                    path=path,
                    parity=par_name,
                    modes=tuple(x.j for x in sel),
                    median_separability=float(np.median([x.separability for x in sel])),
                    min_separability=float(min(x.separability for x in sel)),
                    median_pairwise_separability=float(
                        np.median([x.pairwise_separability for x in sel])
                    ),
                    median_sensitivity=float(np.median([x.sensitivity for x in sel])),
                    median_crb_rad=(
                        None if any(c is None for c in crbs) else float(np.median(crbs))  # type: ignore[arg-type]
                    ),
                    median_crb_one_path_rad=(
                        None if any(c is None for c in crbs1) else float(np.median(crbs1))  # type: ignore[arg-type]
                    ),
                    n_separable=sum(x.separable for x in sel),
                )
            )
    return SensingReport(
        n_modes=j,
        columns=tuple(columns),
        singular_values=tuple(float(v) for v in sv),
        rank=rank,
        null_space_dim=2 * nk - rank,
        rank_exc=rank_exc,
        rank_det=rank_det,
        null_space=tuple(tuple(float(v) for v in row) for row in null_rad),
        modes=tuple(modes),
        parity_summary=tuple(summaries),
        rtol=float(rtol),
        threshold=float(threshold),
        step_rad=float(step_rad),
        exc_rad=tuple(float(v) for v in e0),
        det_rad=tuple(float(v) for v in d0),
        config=_config(model, sample),
    )
