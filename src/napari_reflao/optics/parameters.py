"""Plain-data descriptions of the optics, its imperfections, the camera and the sample.

Everything the forward model needs lives in four frozen dataclasses:

- :class:`OpticalParams` -- wavelength, NA, immersion, grids, camera planes, pinhole.
- :class:`Imperfections` -- the effects that break the excitation/detection symmetry of an
  ideal pupil-plane reflection (SLM-half mis-registration, an off-conjugate excitation SLM).
- :class:`CameraModel` -- exposure, photon and read noise, 8-bit output.
- :class:`Sample` -- the reflector (mirror, point guide star, bead) and the sample aberration.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from napari_reflao._util import check_fields, from_plain
from napari_reflao.optics.pupil import Registration

__all__ = [
    "CameraModel",
    "Imperfections",
    "OpticalParams",
    "Registration",
    "Sample",
    "optical_params_plain",
    "optics_from_plain",
]

Reflector = Literal["mirror", "point", "bead"]


@dataclass(frozen=True)
class OpticalParams:
    """Optical parameters of the reflected-light path (defaults: the paper's rig).

    Attributes
    ----------
    wavelength_um
        Vacuum wavelength in micrometres (two-photon excitation, 920 nm).
    na
        Numerical aperture of the objective (Nikon 16x, NA 0.8, water).
    n_immersion
        Refractive index of the immersion medium (water 1.333).
    pupil_size_px
        Pupil grid ``N`` (pixels across the pupil diameter). 128 for moderate aberrations,
        256 for the paper's full recipe strength (phase step < pi per pixel).
    camera_size_px
        Camera crop ``M x M`` around the optical axis (the network input is 192 x 192).
    camera_pitch
        Camera sampling in units of ``lambda / NA`` at the sample-conjugate plane; 0.25 samples
        the intensity at Nyquist. ``camera_size_px * camera_pitch`` must stay inside the
        focal-field period ``N / 2`` (``lambda / NA``).
    defocus_planes_rad
        Camera planes as ``Z_4`` coefficients in radians (before, at, behind focus).
    pinhole_diameter
        Diameter of the pinhole in ``lambda / NA`` at the sample-conjugate plane (circ filter in
        the focal plane of the return path); ``None`` for an open pinhole.
    camera_shifts_px
        Lateral offset ``(x, y)`` of each camera's crop centre from the optical axis, in camera
        pixels, one pair per plane (a real rig's cameras are not centred on the focus to the
        pixel); ``()`` for all centred. A camera shifted by ``+s`` pixels sees the focus at
        ``-s`` pixels from its centre.
    """

    wavelength_um: float = 0.92
    na: float = 0.8
    n_immersion: float = 1.333
    pupil_size_px: int = 128
    camera_size_px: int = 192
    camera_pitch: float = 0.25
    defocus_planes_rad: tuple[float, ...] = (-2.0, 0.0, 2.0)
    pinhole_diameter: float | None = None
    camera_shifts_px: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        check_fields(self, "wavelength_um", "na", "n_immersion", "camera_pitch", gt=0)
        if self.na >= self.n_immersion:
            raise ValueError(
                f"na ({self.na}) must be smaller than n_immersion ({self.n_immersion})"
            )
        for name in ("pupil_size_px", "camera_size_px"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 16 or v % 2:
                raise ValueError(f"OpticalParams.{name} must be an even integer >= 16, got {v!r}")
        fov = self.camera_size_px * self.camera_pitch
        period = self.focal_period
        if fov > period:
            raise ValueError(
                f"camera field of view {fov:g} lambda/NA (camera_size_px * camera_pitch) exceeds "
                f"the focal-field period {period:g} lambda/NA (pupil_size_px / 2): increase "
                f"pupil_size_px to at least {math.ceil(2 * fov / 2) * 2} or reduce the camera field"
            )
        planes = tuple(float(d) for d in self.defocus_planes_rad)
        if len(planes) < 1 or not all(math.isfinite(d) for d in planes):
            raise ValueError(f"defocus_planes_rad must be finite numbers, got {planes}")
        object.__setattr__(self, "defocus_planes_rad", planes)
        if self.pinhole_diameter is not None:
            check_fields(self, "pinhole_diameter", gt=0)
        object.__setattr__(self, "camera_shifts_px", _camera_shifts(self.camera_shifts_px,
                                                                    len(planes)))

    def camera_shift_px(self, plane: int) -> tuple[float, float]:
        """Lateral offset ``(x, y)`` of camera ``plane``'s crop centre, camera pixels."""
        return self.camera_shifts_px[plane] if self.camera_shifts_px else (0.0, 0.0)

    @property
    def focal_period(self) -> float:
        """Period of the sampled focal field in ``lambda / NA`` (``N / 2``)."""
        return self.pupil_size_px / 2.0

    @property
    def lambda_over_na_um(self) -> float:
        """One focal unit (``lambda / NA``) in micrometres."""
        return self.wavelength_um / self.na

    @property
    def camera_pixel_um(self) -> float:
        """Camera pixel size referred to the sample plane, micrometres."""
        return self.camera_pitch * self.lambda_over_na_um

    @property
    def n_planes(self) -> int:
        """Number of camera planes."""
        return len(self.defocus_planes_rad)

    def with_(self, **changes: object) -> OpticalParams:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)  # type: ignore[arg-type]


def _camera_shifts(value: Any, n_planes: int) -> tuple[tuple[float, float], ...]:
    try:
        shifts = tuple((float(x), float(y)) for x, y in value)
    except (TypeError, ValueError):
        raise ValueError(
            f"camera_shifts_px must be one (x, y) pair of camera pixels per plane, got {value!r}"
        ) from None
    if shifts and len(shifts) != n_planes:
        raise ValueError(f"camera_shifts_px has {len(shifts)} pairs for {n_planes} camera planes; "
                         "give one (x, y) pair per plane, or none")
    if not all(math.isfinite(v) for pair in shifts for v in pair):
        raise ValueError(f"camera_shifts_px must be finite camera pixels, got {shifts}")
    return shifts if any(v != 0.0 for pair in shifts for v in pair) else ()


def _static(value: Any, name: str) -> tuple[float, ...]:
    try:
        c = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"Imperfections.{name} must be Zernike coefficients (radians, Noll from "
                         f"1), got {value!r}") from None
    if not all(math.isfinite(v) for v in c):
        raise ValueError(f"Imperfections.{name} must be finite radians, got {c}")
    c = c[:1] and (0.0, *c[1:])  # piston is invisible: held at zero
    while c and c[-1] == 0.0:
        c = c[:-1]
    return c


def pattern_frame(x: Any, y: Any, rotation_deg: float, flip_x: bool
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Pattern coordinates (pupil radii) in an SLM half's pixel axes, about the pattern's centre.

    The pattern is drawn rotated by ``rotation_deg`` (counter-clockwise) and mirrored along x
    when ``flip_x``: the inverse of that drawing, still in pupil radii (multiply by the
    half's pupil radius in pixels and add its centre for pixel coordinates).
    """
    a = math.radians(rotation_deg)
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    xs = math.cos(a) * x - math.sin(a) * y
    ys = math.sin(a) * x + math.cos(a) * y
    return (-xs if flip_x else xs), ys


@dataclass(frozen=True)
class SLMWindow:
    """The pixel area of one SLM half, in the coordinates of the pattern drawn on it.

    A pattern point ``(x, y)`` (pupil radii about the pattern's centre, what a registration's
    ``to_slm`` gives) lies on the half's pixels when, rotated and mirrored as the half's
    geometry draws it (:meth:`napari_reflao.slm.SLMGeometry.pattern_to_pixel`), it falls inside
    ``[x_lo, x_hi] x [y_lo, y_hi]``. Beyond that rectangle the light meets no pattern (on the
    simulated bench: a flat SLM, phase 0). It matters where a beam overfills its half: an
    excitation beam of ``beam_fill`` 1.25 pupil radii is wider than a 960-pixel half holding a
    450-pixel pupil radius (the half's edges at +/-1.07 radii), and a shifted half moves its
    edge into the light.

    Attributes
    ----------
    x_lo, x_hi, y_lo, y_hi
        The half's pixel area about the pattern's centre, in pupil radii (``x`` along the
        half's columns, ``y`` along its rows); ``x_lo < 0 < x_hi`` need not hold.
    rotation_deg, flip_x
        The half's pattern rotation (degrees) and mirroring, as in its geometry.
    """

    x_lo: float
    x_hi: float
    y_lo: float
    y_hi: float
    rotation_deg: float = 0.0
    flip_x: bool = False

    def __post_init__(self) -> None:
        for name in ("x_lo", "x_hi", "y_lo", "y_hi", "rotation_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"SLMWindow.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not (self.x_lo < self.x_hi and self.y_lo < self.y_hi):
            raise ValueError(f"SLMWindow needs x_lo < x_hi and y_lo < y_hi (pupil radii), got "
                             f"x {self.x_lo}..{self.x_hi}, y {self.y_lo}..{self.y_hi}")
        object.__setattr__(self, "flip_x", bool(self.flip_x))

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether pattern points ``(x, y)`` (pupil radii) lie on the half's pixels (bool)."""
        xs, ys = pattern_frame(x, y, self.rotation_deg, self.flip_x)
        out: np.ndarray = (xs >= self.x_lo) & (xs <= self.x_hi) & (ys >= self.y_lo) & (
            ys <= self.y_hi)
        return out


@dataclass(frozen=True)
class Imperfections:
    """Effects that break the excitation/detection symmetry of an ideal reflection.

    With all of them off (:meth:`none`), a mirror at focus shows the cameras only the combined
    return phase ``(-1)^m (c_exc + s_exc) + s_det + c_det``: excitation and detection cannot
    be told apart. Each effect here is physical and switchable.

    Attributes
    ----------
    exc_registration, det_registration
        Where each SLM half's pattern lands on the objective pupil.
    exc_slm_offset_mm
        Axial distance of the excitation SLM from the plane conjugate to the objective's back
        focal plane, in SLM space (millimetres); ``0`` is perfectly conjugate.
    slm_pupil_radius_mm
        Radius of the pupil image on the SLM (millimetres); sets the Fresnel scale of
        ``exc_slm_offset_mm``.
    beam_fill
        Radius (pupil radii) of the excitation beam on the SLM (flat top, or where a Gaussian
        beam is cut off); the objective aperture truncates it at 1. Only matters when the SLM
        is off-conjugate.
    beam_waist
        ``None``: a flat-top excitation beam. Otherwise the ``1/e^2`` intensity radius of a
        Gaussian beam on the SLM, in pupil radii: amplitude ``exp(-rho^2 / w^2)`` (a real
        expanded laser beam; ``w = 1`` loses 1/e^2 of the intensity at the pupil edge).
    exc_static_rad
        Static aberration of the excitation beam arriving at the SLM (the laser and the relay
        before it), Zernike coefficients in radians over the objective pupil (Noll from 1,
        piston held at 0); it travels with the SLM field. ``()`` for none.
    det_static_rad
        Static aberration of the camera arm after the detection SLM half, Zernike coefficients
        in radians over the objective pupil; ``()`` for none.
    exc_window, det_window
        Each half's pixel area (:class:`SLMWindow`): beyond it the light meets no pattern
        (phase 0). ``None``: the pattern extends without bound (holding its rim value), as
        for a half much larger than the beam.
    """

    exc_registration: Registration = field(default_factory=Registration)
    det_registration: Registration = field(default_factory=Registration)
    exc_slm_offset_mm: float = 0.0
    slm_pupil_radius_mm: float = 4.0
    beam_fill: float = 1.25
    beam_waist: float | None = None
    exc_static_rad: tuple[float, ...] = ()
    det_static_rad: tuple[float, ...] = ()
    exc_window: SLMWindow | None = None
    det_window: SLMWindow | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.exc_slm_offset_mm):
            raise ValueError("Imperfections.exc_slm_offset_mm must be finite")
        check_fields(self, "slm_pupil_radius_mm", "beam_fill", gt=0)
        if self.beam_fill < 1.0:
            raise ValueError(
                f"Imperfections.beam_fill must be >= 1 pupil radius, got {self.beam_fill}"
            )
        if self.beam_waist is not None:
            check_fields(self, "beam_waist", gt=0)
        for name in ("exc_registration", "det_registration"):
            v = getattr(self, name)
            if isinstance(v, dict):
                object.__setattr__(self, name, Registration(**v))
        for name in ("exc_static_rad", "det_static_rad"):
            object.__setattr__(self, name, _static(getattr(self, name), name))
        for name in ("exc_window", "det_window"):
            v = getattr(self, name)
            if isinstance(v, dict):
                object.__setattr__(self, name, SLMWindow(**v))
            elif v is not None and not isinstance(v, SLMWindow):
                raise ValueError(f"Imperfections.{name} must be an SLMWindow or None, got {v!r}")

    @classmethod
    def none(cls) -> Imperfections:
        """The ideal instrument: perfectly registered, conjugate SLM halves."""
        return cls()

    @classmethod
    def typical(cls) -> Imperfections:
        """A carefully aligned but real rig (the simulator's default for datasets).

        2-3 % of the pupil radius residual centring error and 1 % magnification mismatch
        between the halves, half a degree of rotation, and an excitation SLM 25 mm from
        the conjugate plane.
        """
        return cls(
            exc_registration=Registration(
                shift_x=0.02, shift_y=-0.015, scale=1.0, rotation_deg=0.5
            ),
            det_registration=Registration(
                shift_x=-0.01, shift_y=0.025, scale=1.01, rotation_deg=-0.5
            ),
            exc_slm_offset_mm=25.0,
        )

    @property
    def is_ideal(self) -> bool:
        """True when no symmetry-breaking effect is switched on."""
        return (
            self.exc_registration.is_identity
            and self.det_registration.is_identity
            and self.exc_slm_offset_mm == 0.0
        )

    def to_plain(self) -> dict[str, Any]:
        """Plain data of these imperfections (for metadata and files).

        The fields added for real rigs (``beam_waist``, ``exc_static_rad``, ``det_static_rad``,
        ``exc_window``, ``det_window``) appear only when set, so a rig without them describes
        itself as before (stores and checkpoints made earlier still match).
        """
        return without_unset_rig_fields(asdict(self))


_RIG_ONLY = ("beam_waist", "exc_static_rad", "det_static_rad", "exc_window", "det_window")


def without_unset_rig_fields(imperfections: dict[str, Any]) -> dict[str, Any]:
    """A copy of plain imperfections without the rig-only fields that are unset.

    ``beam_waist``, ``exc_static_rad``, ``det_static_rad``, ``exc_window`` and ``det_window``
    are dropped where ``None`` or empty: absent and unset mean the same rig, whichever version
    of the package wrote the description.
    """
    return {k: v for k, v in imperfections.items() if not (k in _RIG_ONLY and not v)}


def optical_params_plain(params: OpticalParams) -> dict[str, Any]:
    """Plain data of ``params``; ``camera_shifts_px`` only when a camera is shifted."""
    d = asdict(params)
    if not d["camera_shifts_px"]:
        del d["camera_shifts_px"]
    return d


@dataclass(frozen=True)
class CameraModel:
    """Camera exposure, noise and digitisation (8-bit, as the rig's Basler acA640-750um).

    Attributes
    ----------
    noise
        Whether photon (shot) and read noise are added. Off: exact rounding of the mean signal.
    exposure
        Counts per unit of normalised intensity (the unaberrated in-focus reflected peak is 1);
        ``None`` for auto-exposure, which scales each stack so its brightest pixel is
        ``auto_level_counts`` (as a user sets exposure on the rig).
    auto_level_counts
        Target brightest pixel under auto-exposure (counts, below 255 to avoid saturation).
    photons_per_count
        Detected photoelectrons per count: sets the shot-noise level.
    read_noise_counts
        Gaussian read noise, standard deviation in counts.
    background_counts
        Mean dark/background offset in counts.
    """

    noise: bool = True
    exposure: float | None = None
    auto_level_counts: float = 240.0
    photons_per_count: float = 10.0
    read_noise_counts: float = 0.6
    background_counts: float = 2.0

    def __post_init__(self) -> None:
        if self.exposure is not None:
            check_fields(self, "exposure", gt=0)
        check_fields(self, "auto_level_counts", "photons_per_count", gt=0)
        if not (0 < self.auto_level_counts <= 255):
            raise ValueError(f"auto_level_counts must be in (0, 255], got {self.auto_level_counts}")
        for name in ("read_noise_counts", "background_counts"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CameraModel.{name} must be finite and >= 0, got {v}")

    @classmethod
    def noiseless(cls) -> CameraModel:
        """Auto-exposure, no noise, no background: deterministic 8-bit images."""
        return cls(noise=False, background_counts=0.0)


@dataclass(frozen=True)
class Sample:
    """What the light meets below the objective.

    Attributes
    ----------
    reflector
        ``"mirror"`` (a planar reflector at the focal plane), ``"point"`` (a point-like
        scattering guide star) or ``"bead"`` (an extended incoherent emitter, e.g. a fluorescent
        or scattering bead, imaged with linear or two-photon emission).
    mirror_z_um
        Axial offset of the reflector from the focal plane (micrometres, positive away from the
        objective).
    exc_rad, det_rad
        Pupil-plane sample aberration of the excitation pass and of the return pass
        (Zernike coefficients, radians, shape ``(J,)``); ``None`` for none.
    layer_rad
        A thin aberrating layer at ``layer_distance_um`` above the reflector, given by its phase
        in the pupil coordinates of the on-axis focus (Zernike coefficients, radians). Both
        passes cross it. ``None`` for no layer.
    layer_distance_um
        Distance of the layer from the reflector (micrometres). ``None`` or ``inf`` applies the
        layer as a pupil-plane phase on both passes (the pupil model).
    guide_star_um
        Lateral position ``(x, y)`` of a point guide star or bead centre (micrometres).
    bead_diameter_um
        Diameter of a bead (micrometres).
    emission_order
        1 for linear (scattering, one-photon fluorescence), 2 for two-photon emission.
    """

    reflector: Reflector = "mirror"
    mirror_z_um: float = 0.0
    exc_rad: np.ndarray | None = None
    det_rad: np.ndarray | None = None
    layer_rad: np.ndarray | None = None
    layer_distance_um: float | None = None
    guide_star_um: tuple[float, float] = (0.0, 0.0)
    bead_diameter_um: float = 1.0
    emission_order: int = 1

    def __post_init__(self) -> None:
        if self.reflector not in ("mirror", "point", "bead"):
            raise ValueError(
                f"Sample.reflector must be 'mirror', 'point' or 'bead', got {self.reflector!r}"
            )
        if not math.isfinite(self.mirror_z_um):
            raise ValueError("Sample.mirror_z_um must be finite")
        for name in ("exc_rad", "det_rad", "layer_rad"):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, dtype=float)
            if a.ndim != 1 or a.size < 1:
                raise ValueError(
                    f"Sample.{name} must be a 1-D coefficient vector, got shape {a.shape}"
                )
            if not np.all(np.isfinite(a)):
                raise ValueError(f"Sample.{name} contains NaN or inf")
            object.__setattr__(self, name, a)
        d = self.layer_distance_um
        if d is not None and not (d > 0):
            raise ValueError(f"Sample.layer_distance_um must be > 0 (or None), got {d}")
        if self.emission_order not in (1, 2):
            raise ValueError(f"Sample.emission_order must be 1 or 2, got {self.emission_order}")
        check_fields(self, "bead_diameter_um", gt=0)
        gx, gy = self.guide_star_um
        if not (math.isfinite(gx) and math.isfinite(gy)):
            raise ValueError("Sample.guide_star_um must be finite")

    @property
    def has_finite_layer(self) -> bool:
        """True when a layer is present at a finite distance (the non-pupil layer model)."""
        return (
            self.layer_rad is not None
            and self.layer_distance_um is not None
            and math.isfinite(self.layer_distance_um)
        )


def optics_from_plain(optical_params: Any) -> dict[str, Any]:
    """The instrument recorded in a model's or a dataset's ``optical_params`` (plain data).

    Parameters
    ----------
    optical_params
        ``{"optics": {"params": ..., "imperfections": ...}, "camera": ...}`` as
        :attr:`ModelSpec.optical_params <napari_reflao.network.ModelSpec.optical_params>` holds
        it (other keys are ignored).

    Returns
    -------
    dict
        ``"params"`` (:class:`OpticalParams`), ``"imperfections"`` (:class:`Imperfections`) and
        ``"camera"`` (:class:`CameraModel`), each only where recorded.
    """
    d = dict(optical_params or {})
    optics = d.get("optics") or {}
    built: dict[str, Any] = {}
    if optics.get("params"):
        params = from_plain(dict(optics["params"]))
        params["defocus_planes_rad"] = tuple(params["defocus_planes_rad"])
        built["params"] = OpticalParams(**params)
    if optics.get("imperfections"):
        imp = from_plain(dict(optics["imperfections"]))
        for k in ("exc_registration", "det_registration"):
            if k in imp:
                imp[k] = Registration(**imp[k])
        built["imperfections"] = Imperfections(**imp)
    if d.get("camera"):
        built["camera"] = CameraModel(**from_plain(dict(d["camera"])))
    return built
