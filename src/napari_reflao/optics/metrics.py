"""How good is a focus: Strehl ratio, RMS wavefront, two-photon signal, bead images.

The figures of merit used to validate a correction, as in the paper's two-photon experiments.
All intensities are normalised to the diffraction-limited focus of the objective (uniform,
flat-phase pupil filling the aperture): the unaberrated peak is 1, so an on-axis intensity *is*
a Strehl ratio, and a two-photon signal of 1 means diffraction limited.

Focal coordinates are in ``lambda / NA`` unless a name says ``_um``. The focal field of the
``N``-pixel pupil grid is periodic with period ``N / 2`` (``lambda / NA``); integrals over the
focal plane are taken over exactly one period.

Every function takes numpy arrays (torch tensors are converted) and returns numpy arrays. The
functions taking a :class:`~napari_reflao.optics.forward.ForwardModel` return a leading batch
axis exactly when ``exc_rad`` has one (``(B, J)``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics.forward import ForwardModel
from napari_reflao.optics.parameters import Imperfections
from napari_reflao.optics.pupil import focal_coordinates

if TYPE_CHECKING:
    from napari_reflao.optics.parameters import OpticalParams, Sample

__all__ = [
    "bead_image",
    "bead_peak_signal",
    "excitation_psf",
    "excitation_strehl",
    "rms_wavefront",
    "strehl_ratio",
    "two_photon_signal",
]


def _numpy(a: Any) -> np.ndarray:
    if hasattr(a, "detach"):  # torch tensor, any device
        a = a.detach().cpu().numpy()
    return np.asarray(a)


def _is_batched(exc_rad: Any) -> bool:
    return exc_rad is not None and np.ndim(exc_rad) == 2


def _unbatch(out: np.ndarray, exc_rad: Any) -> np.ndarray:
    return out if _is_batched(exc_rad) else out[0]


def _field(model: ForwardModel, exc_rad: Any, sample: Sample | None, coords: Any) -> np.ndarray:
    e = _numpy(model.to_numpy(model.excitation_field(exc_rad, sample, coords=coords)))
    return e if e.ndim == 3 else e[None]


def strehl_ratio(pupil_field: Any) -> np.ndarray:
    """Pupil-plane Strehl ratio ``S = |sum A e^{i phi}|^2 / (sum A)^2`` (dimensionless).

    The on-axis focal intensity of the pupil field relative to the same amplitude ``A`` with a
    flat phase. For a uniform pupil and small RMS phase ``sigma`` (radians),
    ``S ~ exp(-sigma^2)`` (Marechal).

    Parameters
    ----------
    pupil_field
        Complex pupil fields ``A exp(i phi)``, shape ``(..., N, N)``; zero outside the aperture.

    Returns
    -------
    ndarray, shape (...)
        Strehl ratios in ``[0, 1]``.
    """
    p = _numpy(pupil_field)
    if p.ndim < 2:
        raise ValueError(f"pupil_field must have shape (..., N, N), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("pupil_field contains NaN or inf")
    amp = np.abs(p).sum(axis=(-2, -1))
    if np.any(amp == 0):
        raise ValueError("pupil_field is zero everywhere: no light, the Strehl ratio is undefined")
    return np.asarray(np.abs(p.sum(axis=(-2, -1))) ** 2 / amp**2)


def rms_wavefront(coefficients: Any, exclude_tip_tilt: bool = False) -> np.ndarray:
    """RMS phase over the unit pupil (radians) of Zernike coefficients.

    The modes are orthonormal over the unit disk, so the RMS (about the mean) is
    ``sqrt(sum_{j >= 2} c_j^2)``; piston ``c_1`` never counts.

    Parameters
    ----------
    coefficients
        Shape ``(..., J)``, radians, modes ``Z_1 .. Z_J``.
    exclude_tip_tilt
        Also leave out ``Z_2``, ``Z_3``: tip and tilt only move the focus, they do not blur it.

    Returns
    -------
    ndarray, shape (...)
        RMS wavefront in radians of phase (multiply by ``lambda / 2 pi`` for a length).
    """
    c = np.asarray(_numpy(coefficients), dtype=float)
    if c.ndim < 1 or c.shape[-1] < 1:
        raise ValueError(f"coefficients must have shape (..., J) with J >= 1, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("coefficients contain NaN or inf")
    first = 3 if exclude_tip_tilt else 1
    return np.asarray(np.sqrt(np.sum(c[..., first:] ** 2, axis=-1)))


def excitation_psf(
    model: ForwardModel, exc_rad: Any, sample: Sample | None = None, coords: Any = None
) -> np.ndarray:
    """Excitation intensity ``|E|^2`` at the reflector (sample) plane.

    Parameters
    ----------
    model
        The forward model (any backend).
    exc_rad
        Excitation SLM coefficients, radians, ``(J,)`` or ``(B, J)``; ``None`` for a flat SLM.
    sample
        The sample: its excitation-pass aberration, mirror offset and layer are included.
    coords
        1-D focal coordinates (``lambda / NA``) of a square output grid (axes ``(y, x)``);
        default the model's full-period grid (``2N`` samples at pitch 1/4).

    Returns
    -------
    ndarray, shape ([B,] M, M)
        Intensity relative to the diffraction-limited peak (unaberrated on-axis value 1); its
        on-axis value is the Strehl ratio.
    """
    e = _field(model, exc_rad, sample, coords)
    return _unbatch(e.real**2 + e.imag**2, exc_rad)


def excitation_strehl(
    model: ForwardModel, exc_rad: Any, sample: Sample | None = None
) -> np.ndarray:
    """On-axis Strehl ratio ``|E(0)|^2`` of the excitation focus at the reflector plane.

    Computed from the focal field itself (:meth:`ForwardModel.excitation_on_axis`), so it
    stays valid through a finite-distance layer, an off-conjugate SLM (non-uniform pupil
    amplitude) and a defocused reflector, where :func:`strehl_ratio` of the pupil does not
    apply. With an ideal instrument and no layer the two agree.

    Returns
    -------
    ndarray, shape ([B,])
        Intensity at the nominal focus (the optical axis) relative to the diffraction-limited
        peak of the same beam. Tip and tilt lower it (they move the focus away from the axis).
    """
    e = _numpy(model.to_numpy(model.excitation_on_axis(exc_rad, sample)))
    e = np.atleast_1d(e)
    return _unbatch((e.real**2 + e.imag**2) / _ideal_peak(model.params,
                                                            model.imperfections.beam_waist),
                    exc_rad)


@lru_cache(maxsize=8)
def _ideal_peak(params: OpticalParams, beam_waist: float | None) -> float:
    """``|E_0(0)|^2`` of the diffraction-limited focus of the beam (1 for a flat top)."""
    if beam_waist is None:
        return 1.0
    ideal = ForwardModel(params, Imperfections(beam_waist=beam_waist), n_modes=1)
    e = complex(np.asarray(ideal.to_numpy(ideal.excitation_on_axis(np.zeros(1))))[0])
    return abs(e) ** 2


@lru_cache(maxsize=8)
def _ideal_two_photon_sum(params: OpticalParams, beam_waist: float | None = None) -> float:
    """``sum I_0^2`` over the full-period focal grid of the diffraction-limited focus.

    The diffraction limit of the rig's beam: a flat wavefront over the pupil with the beam's
    amplitude (a Gaussian beam's focus is wider and dimmer than a flat top's, whatever the SLM
    shows).
    """
    ideal = ForwardModel(params, Imperfections(beam_waist=beam_waist), n_modes=1)
    i0 = np.abs(_field(ideal, None, None, None)[0]) ** 2
    return float(np.sum(i0**2))


def two_photon_signal(
    model: ForwardModel, exc_rad: Any, sample: Sample | None = None
) -> np.ndarray:
    """Two-photon signal of a thin uniform fluorescent plane, relative to diffraction limited.

    ``T = int I^2 dA / int I_0^2 dA`` over the reflector plane, ``I_0`` the diffraction-limited
    focus of the same beam (a flat wavefront; a Gaussian beam's, ``beam_waist``, when the rig
    has one). The integral runs over one period of the focal field on the model's full-period
    grid (pitch 1/4 ``lambda / NA``). That pitch meets the sampling rule for ``I^2``: on the
    discrete pupil grid ``I^2`` contains spatial frequencies strictly below ``4 NA / lambda``,
    so the sum over one period at pitch ``<= 1/4`` equals the integral exactly (no aliasing onto
    the zero frequency). Coarser grids would not.

    Unlike the Strehl ratio, ``T`` does not depend on where the focus lies: tip and tilt leave
    it unchanged; every other aberration lowers it.

    Returns
    -------
    ndarray, shape ([B,])
        ``T``; ``1`` for the diffraction-limited focus, ``< 1`` when aberrated.
    """
    i = np.abs(_field(model, exc_rad, sample, None)) ** 2
    t = np.sum(i**2, axis=(-2, -1)) / _ideal_two_photon_sum(model.params,
                                                            model.imperfections.beam_waist)
    return _unbatch(t, exc_rad)


def _check_order(order: object) -> int:
    if isinstance(order, (bool, np.bool_)) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(
            f"order must be a positive integer (1 linear, 2 two-photon emission), got {order!r}"
        )
    return int(order)


def bead_image(
    model: ForwardModel,
    exc_rad: Any,
    beads_um: Any,
    field_um: float,
    pixel_um: float,
    sample: Sample | None = None,
    order: int = 2,
) -> np.ndarray:
    """Scanning image of point-like fluorescent beads (two-photon or linear emission).

    The excitation focus is scanned over the sample; a bead at ``r_k`` emits in proportion to
    ``I_exc(r_k - s)^order`` when the scanner points at ``s`` (whole-field, non-descanned
    detection: only the excitation matters). The image is therefore

        ``image(s) = sum_k I_exc(r_k - s)^order``,

    the bead map convolved with the point-reflected PSF ``I_exc(-x)^order``. For even
    aberrations the PSF is centro-symmetric and this is the bead map convolved with
    ``I_exc^order``; for odd ones (tilt, coma) the image of a bead is the PSF rotated by
    180 degrees: a focus displaced by ``+d`` shows every bead at ``r_k - d``. The focus is
    assumed to be the same at every scan position (isoplanatic), as given by
    :meth:`ForwardModel.excitation_field` for the on-axis scan.

    Parameters
    ----------
    model
        The forward model.
    exc_rad
        Excitation SLM coefficients, radians, ``(J,)`` or ``(B, J)``; ``None`` for flat.
    beads_um
        Bead positions ``(x, y)`` in micrometres, shape ``(K, 2)``, relative to the optical
        axis (the scan centre).
    field_um
        Side of the square image (micrometres); the image has
        ``n = round(field_um / pixel_um)`` pixels a side.
    pixel_um
        Pixel size at the sample (micrometres); pitches ``<= lambda / (4 NA)`` sample a
        two-photon image without aliasing.
    sample
        The sample (excitation-pass aberration, layer, mirror offset).
    order
        Emission order: ``2`` two-photon, ``1`` linear (one-photon fluorescence, scattering).

    Returns
    -------
    ndarray, shape ([B,] n, n)
        Axes ``(y, x)``; pixel ``(i, j)`` is centred at
        ``(x, y) = (c_j, c_i)``, ``c = focal_coordinates(n, pixel_um)`` (micrometres). An
        isolated unaberrated bead on a pixel centre peaks at 1.

    Raises
    ------
    ValueError
        For bad arguments, or when a bead is further than half a focal period from some
        pixel: the periodic focal field would show ghost beads there (increase
        ``pupil_size_px`` or shrink the field).
    """
    order = _check_order(order)
    for name, v in (("field_um", field_um), ("pixel_um", pixel_um)):
        number = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
        if not (number and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0 (micrometres), got {v!r}")
    n = round(field_um / pixel_um)
    if n < 1:
        raise ValueError(
            f"field_um ({field_um}) must be at least one pixel_um ({pixel_um}) across"
        )
    beads = np.asarray(_numpy(beads_um), dtype=float)
    if beads.ndim != 2 or beads.shape[0] < 1 or beads.shape[1] != 2:
        raise ValueError(
            f"beads_um must have shape (K, 2) with K >= 1 (x, y in micrometres), got {beads.shape}"
        )
    if not np.all(np.isfinite(beads)):
        raise ValueError("beads_um contains NaN or inf")
    lam = model.params.lambda_over_na_um
    half_period_um = model.params.focal_period / 2.0 * lam
    s_um = focal_coordinates(n, float(pixel_um))
    reach = np.max(np.abs(beads[:, :, None] - s_um[None, None, :]))
    if reach > half_period_um:
        raise ValueError(
            f"a bead lies {reach:.2f} um from a pixel of the image, beyond half the focal period "
            f"({half_period_um:.2f} um for pupil_size_px={model.params.pupil_size_px}): the "
            "periodic focal field would show ghost beads; increase pupil_size_px or reduce "
            "field_um / move the beads"
        )
    image: np.ndarray | None = None
    for x_k, y_k in beads:
        cx = (x_k - s_um) / lam  # PSF abscissae seen by pixel columns (decreasing)
        cy = (y_k - s_um) / lam
        if x_k == y_k:
            i = np.abs(_field(model, exc_rad, sample, cx)) ** 2
        else:
            # one square grid over both coordinate sets; keep the (y from cy, x from cx) block
            e = _field(model, exc_rad, sample, np.concatenate([cx, cy]))
            i = np.abs(e[:, n:, :n]) ** 2
        contrib = i**order
        image = contrib if image is None else image + contrib
    assert image is not None
    return _unbatch(image, exc_rad)


def bead_peak_signal(
    model: ForwardModel, exc_rad: Any, sample: Sample | None = None, order: int = 2
) -> np.ndarray:
    """Peak brightness of an isolated point bead in a scanning image, relative to unaberrated.

    ``max_x I_exc(x)^order``: the brightest pixel an isolated bead can show, wherever the
    aberration moved the focus (tip and tilt shift the bead but keep it as bright). The
    maximum is searched on the full-period focal grid (pitch 1/4 ``lambda / NA``) and refined
    on a 1/32 grid around the coarse maximum. The bead's *integrated* two-photon brightness
    is :func:`two_photon_signal` (the same ``int I^2 dA``); for linear emission it is 1 for
    any phase-only aberration (energy is conserved).

    Returns
    -------
    ndarray, shape ([B,])
        Peak signal; 1 for a diffraction-limited focus (both orders).
    """
    order = _check_order(order)
    e = _field(model, exc_rad, sample, None)
    i = np.abs(e) ** 2
    u = model.full_focal_coords
    fine = np.arange(-8, 9) / 32.0
    peaks = np.empty(i.shape[0])
    batched = _is_batched(exc_rad)
    for b in range(i.shape[0]):
        iy, ix = np.unravel_index(np.argmax(i[b]), i[b].shape)
        cx, cy = u[ix] + fine, u[iy] + fine
        exc_b = exc_rad[b] if batched else exc_rad
        ef = _field(model, exc_b, sample, np.concatenate([cx, cy]))[0]
        local = np.abs(ef[fine.size :, : fine.size]) ** 2
        peaks[b] = max(float(i[b, iy, ix]), float(local.max()))
    return _unbatch(peaks**order, exc_rad)
