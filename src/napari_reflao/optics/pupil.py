"""Pupil and focal-plane grids, SLM-to-pupil registration, and axial defocus phases.

The pupil grid is pixel-centred: ``x_i = (i - (N - 1) / 2) * 2 / N`` (units of the pupil radius),
array axes ``(y, x)``, ``theta = atan2(y, x)``. On this grid the point inversion
``rho -> -rho`` is exactly ``a[..., ::-1, ::-1]``.

Focal-plane coordinates are in units of ``lambda / NA``; a focal grid of ``M`` samples with
pitch ``p`` is ``u_k = (k - (M - 1) / 2) * p`` (also pixel-centred, so a 180 degree rotation
of an image is exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Registration",
    "focal_coordinates",
    "mirror_defocus_phase",
    "pupil_coordinates",
    "pupil_disk",
    "pupil_polar",
]


def pupil_coordinates(size: int, extent: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centred pupil coordinates ``(x, y)`` of shape ``(size, size)``.

    Parameters
    ----------
    size
        Number of pixels ``N`` along each axis.
    extent
        Half-width of the grid in pupil radii; ``1`` puts the unit disk edge-to-edge,
        ``2`` a grid twice as wide with the same pixel pitch ``2 / N * extent``.

    Returns
    -------
    x, y
        Pupil coordinates in units of the pupil radius; ``x`` varies along axis 1.
    """
    if size < 2:
        raise ValueError(f"size must be >= 2 pixels, got {size}")
    c = (np.arange(size) - (size - 1) / 2.0) * (2.0 * extent / size)
    x, y = np.meshgrid(c, c)
    return x, y


def pupil_polar(size: int, extent: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Polar pupil coordinates ``(rho, theta)`` (pupil radii, radians) of the pixel-centred grid."""
    x, y = pupil_coordinates(size, extent)
    return np.hypot(x, y), np.arctan2(y, x)


def pupil_disk(size: int, extent: float = 1.0) -> np.ndarray:
    """Boolean unit-disk aperture ``rho <= 1`` on the pixel-centred grid."""
    rho, _ = pupil_polar(size, extent)
    return rho <= 1.0


def focal_coordinates(size: int, pitch: float) -> np.ndarray:
    """1-D pixel-centred focal coordinates ``(k - (size - 1) / 2) * pitch`` (units of lambda/NA)."""
    return (np.arange(size) - (size - 1) / 2.0) * pitch


@dataclass(frozen=True)
class Registration:
    """How one SLM half's pattern lands on the objective pupil (imperfect alignment).

    A pupil point ``rho`` (objective pupil radii) sees the SLM pattern at
    ``rho_slm = flip(R(rotation) (rho - shift) / scale)``, with ``rho_slm`` in units of the
    SLM pattern's pupil radius.

    Attributes
    ----------
    shift_x, shift_y
        Offset of the SLM pattern centre on the objective pupil (pupil radii).
    scale
        Size of the SLM pupil image relative to the objective pupil (dimensionless).
    rotation_deg
        Rotation of the SLM pattern on the pupil (degrees, counter-clockwise).
    flip_x
        Whether the relay mirrors the pattern along x.
    """

    shift_x: float = 0.0
    shift_y: float = 0.0
    scale: float = 1.0
    rotation_deg: float = 0.0
    flip_x: bool = False

    def __post_init__(self) -> None:
        for name in ("shift_x", "shift_y", "scale", "rotation_deg"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"Registration.{name} must be finite, got {v}")
        if self.scale <= 0:
            raise ValueError(f"Registration.scale must be > 0, got {self.scale}")
        if abs(self.shift_x) > 0.5 or abs(self.shift_y) > 0.5:
            raise ValueError(
                "Registration shift must be within +/-0.5 pupil radii "
                f"(got {self.shift_x}, {self.shift_y}); realign the SLM before simulating this"
            )

    @property
    def is_identity(self) -> bool:
        """True when the SLM pattern maps exactly onto the pupil."""
        return (
            self.shift_x == 0.0
            and self.shift_y == 0.0
            and self.scale == 1.0
            and self.rotation_deg == 0.0
            and not self.flip_x
        )

    def to_slm(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map objective-pupil coordinates ``(x, y)`` to SLM pattern coordinates (pupil radii)."""
        a = np.deg2rad(self.rotation_deg)
        xs = (x - self.shift_x) / self.scale
        ys = (y - self.shift_y) / self.scale
        # pattern rotated by +a on the pupil: look it up at the point rotated by -a
        xr = np.cos(a) * xs + np.sin(a) * ys
        yr = -np.sin(a) * xs + np.cos(a) * ys
        if self.flip_x:
            xr = -xr
        return xr, yr


def mirror_defocus_phase(
    rho: np.ndarray, z_um: float, wavelength_um: float, na: float, n_immersion: float
) -> np.ndarray:
    """One-way high-NA defocus phase (radians) of a focus displaced axially by ``z_um``.

    ``phi(rho) = k n z sqrt(1 - (NA rho / n)^2)`` with ``k = 2 pi / lambda``. A mirror displaced
    by ``z`` from focus adds this phase twice (excitation and return); about 1.05 rad of
    ``Z_4`` per micrometre round trip at NA 0.8, water, 920 nm. Piston is not removed (it does
    not change any intensity).

    Parameters
    ----------
    rho
        Pupil radius (pupil radii, ``<= 1`` inside the aperture).
    z_um
        Axial displacement in micrometres.
    wavelength_um, na, n_immersion
        Vacuum wavelength (micrometres), numerical aperture, immersion refractive index.
    """
    s = np.clip(1.0 - (na * np.asarray(rho) / n_immersion) ** 2, 0.0, None)
    return 2.0 * np.pi / wavelength_um * n_immersion * z_um * np.sqrt(s)
