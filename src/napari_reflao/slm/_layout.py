"""Where the pupils lie on the SLM: the frame size and each half's geometry and grey levels."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from napari_reflao.optics.parameters import pattern_frame

if TYPE_CHECKING:
    from napari_reflao.optics import SLMWindow

HALVES = ("exc", "det")
"""The two SLM halves in frame order: left excitation, right detection."""


@dataclass(frozen=True)
class SLMGeometry:
    """Where the pupil lies on one SLM half and how phase is written there.

    Attributes
    ----------
    centre_x_px, centre_y_px
        Pupil centre in pixels of the half's own window (x along columns, y along rows).
    radius_px
        Pupil radius on the SLM (pixels).
    rotation_deg
        Rotation of the pattern (degrees, counter-clockwise in the pupil frame).
    flip_x
        Mirror the pattern along x (a relay that mirrors the beam).
    grey_2pi
        Grey level that produces a 2 pi phase shift (1..256; 256 for a linearised device).
    """

    centre_x_px: float = 480.0
    centre_y_px: float = 576.0
    radius_px: float = 450.0
    rotation_deg: float = 0.0
    flip_x: bool = False
    grey_2pi: int = 256

    def __post_init__(self) -> None:
        for name in ("centre_x_px", "centre_y_px", "radius_px", "rotation_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"SLMGeometry.{name} must be a finite number, got {v!r}")
        if self.radius_px < 8:
            raise ValueError(f"SLMGeometry.radius_px must be >= 8 pixels, got {self.radius_px}")
        if not (isinstance(self.grey_2pi, (int, np.integer)) and 1 <= self.grey_2pi <= 256):
            raise ValueError(
                f"SLMGeometry.grey_2pi must be an integer in 1..256, got {self.grey_2pi!r}"
            )

    def pixel_to_pattern(self, x_px: np.ndarray, y_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Half-window pixel coordinates -> pattern coordinates (pupil radii)."""
        xs = (np.asarray(x_px, dtype=float) - self.centre_x_px) / self.radius_px
        # y grows with the row index, as on the pupil grid (``pupil_coordinates``)
        ys = (np.asarray(y_px, dtype=float) - self.centre_y_px) / self.radius_px
        if self.flip_x:
            xs = -xs
        a = math.radians(self.rotation_deg)
        return math.cos(a) * xs + math.sin(a) * ys, -math.sin(a) * xs + math.cos(a) * ys

    def pattern_to_pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pattern coordinates (pupil radii) -> half-window pixel coordinates (inverse map)."""
        xs, ys = pattern_frame(x, y, self.rotation_deg, self.flip_x)
        return self.centre_x_px + xs * self.radius_px, self.centre_y_px + ys * self.radius_px


@dataclass(frozen=True)
class SLMLayout:
    """The whole SLM: size and the geometry of both halves (left: excitation, right: detection).

    Attributes
    ----------
    width_px, height_px
        Full frame size (pixels); each half is ``width_px // 2`` wide.
    exc, det
        Geometry of each half, in that half's window coordinates.
    lut
        Optional look-up table (256 uint8 values) applied to grey levels before display.
    """

    width_px: int = 1920
    height_px: int = 1152
    exc: SLMGeometry = field(default_factory=SLMGeometry)
    det: SLMGeometry = field(default_factory=SLMGeometry)
    lut: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 32:
                raise ValueError(f"SLMLayout.{name} must be an integer >= 32, got {v!r}")
        if self.width_px % 2:
            raise ValueError(f"SLMLayout.width_px must be even (two halves), got {self.width_px}")
        if self.lut is not None:
            lut = tuple(int(v) for v in self.lut)
            if len(lut) != 256 or min(lut) < 0 or max(lut) > 255:
                raise ValueError("SLMLayout.lut must hold 256 values in 0..255")
            object.__setattr__(self, "lut", lut)

    @property
    def half_shape(self) -> tuple[int, int]:
        """(rows, columns) of one half."""
        return self.height_px, self.width_px // 2

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the whole frame."""
        return self.height_px, self.width_px

    def geometry(self, half: str) -> SLMGeometry:
        """Geometry of ``"exc"`` or ``"det"``."""
        if half not in HALVES:
            raise ValueError(f"half must be 'exc' or 'det', got {half!r}")
        return self.exc if half == "exc" else self.det

    def with_geometry(self, half: str, **changes: object) -> SLMLayout:
        """A copy with one half's geometry changed."""
        g = replace(self.geometry(half), **changes)  # type: ignore[arg-type]
        return replace(self, exc=g) if half == "exc" else replace(self, det=g)

    def pupil_window(self, half: str) -> SLMWindow:
        """The half's pixel area in its pattern's coordinates (an optics ``SLMWindow``).

        Where the simulated bench reads the half (its bilinear samples need both neighbours:
        pixel coordinates ``0 <= px < columns - 1``, ``0 <= py < rows - 1``), in pupil radii
        about the pattern's centre, with the geometry's rotation and mirroring.
        """
        from napari_reflao.optics import SLMWindow

        g = self.geometry(half)
        rows, cols = self.half_shape
        r = g.radius_px
        return SLMWindow(-g.centre_x_px / r, (cols - 1 - g.centre_x_px) / r,
                         -g.centre_y_px / r, (rows - 1 - g.centre_y_px) / r,
                         rotation_deg=g.rotation_deg, flip_x=g.flip_x)

    def window(self, half: str) -> slice:
        """Column slice of a half in the full frame."""
        w = self.width_px // 2
        return slice(0, w) if half == "exc" else slice(w, 2 * w)
