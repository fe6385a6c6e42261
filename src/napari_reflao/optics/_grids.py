"""The sampling of a forward model: its grids, the matrix DFTs between them, the phase step.

Pixel-centred grids (:mod:`napari_reflao.optics.pupil`): the ``N x N`` objective pupil (pitch
``2/N`` pupil radii), the extended ``2N`` pupil grid (+/-2 radii), the full-period focal grid
(``2N`` samples at pitch 1/4 ``lambda/NA``, period ``N/2``) and the camera grid. Every transform
between them is a separable matrix DFT, exact for any output sampling.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np

from napari_reflao.optics.pupil import focal_coordinates, pupil_polar

if TYPE_CHECKING:
    from collections.abc import Callable

    from napari_reflao.optics.parameters import Imperfections, OpticalParams

__all__ = ["PhaseStepError", "max_phase_step"]

Array = Any
_T = TypeVar("_T")


class PhaseStepError(ValueError):
    """The pupil phase changes by more than pi between neighbouring pupil pixels."""


def max_phase_step(phase_rad: np.ndarray, mask: np.ndarray) -> float:
    """Largest phase difference (radians) between neighbouring pixels that are both in ``mask``."""
    dx = np.abs(np.diff(phase_rad, axis=-1))[..., mask[:, 1:] & mask[:, :-1]]
    dy = np.abs(np.diff(phase_rad, axis=-2))[..., mask[1:, :] & mask[:-1, :]]
    return float(max(dx.max(initial=0.0), dy.max(initial=0.0)))


def _dft(out_coords: np.ndarray, in_coords: np.ndarray, sign: int, step: float) -> np.ndarray:
    """1-D DFT matrix ``step * exp(sign 2 pi i out_k in_i)`` of shape (len(out), len(in))."""
    return step * np.exp(sign * 2j * np.pi * np.outer(out_coords, in_coords))


def _apply(a: Array, left: Array, right_t: Array) -> Array:
    """Separable transform ``left @ a @ right_t`` over the last two axes."""
    return left @ (a @ right_t)


class _Grids:
    """The grids of one model and a memo of the constants made on them.

    The base of :class:`~napari_reflao.optics.ForwardModel`: its propagation and camera parts
    (:mod:`~napari_reflao.optics._propagation`, :mod:`~napari_reflao.optics._cameras`) work on
    these grids and memoise their matrices here.
    """

    params: OpticalParams
    imperfections: Imperfections
    n_modes: int
    xp: Any  # the array backend (napari_reflao.optics._backend)
    #: numpy backend: the excitation SLM's Fresnel propagation by FFTs and the camera DFTs as
    #: real cosine/sine matrix products (1.8-4x faster at N = 384-512, issue 29); ``False``: the
    #: transforms used before them (pruned FFT cameras, matrix propagation), the same optics to
    #: float rounding and the earlier images bit for bit (docs/datasets.md, "Across versions of
    #: the transforms")
    fast_transforms: bool = True

    def _set_grids(self) -> None:
        """Make the grids of ``self.params`` (pupil radii and ``lambda/NA``)."""
        p = self.params
        n = p.pupil_size_px
        self._n = n
        self._drho = 2.0 / n
        self._r = focal_coordinates(n, self._drho)  # pupil coordinates, pupil radii
        self._r2 = focal_coordinates(2 * n, self._drho)  # extended pupil grid, +/-2
        self._u2 = focal_coordinates(2 * n, 0.25)  # full-period focal grid
        self._ucam = focal_coordinates(p.camera_size_px, p.camera_pitch)
        self._mask = pupil_polar(n)[0] <= 1.0
        # excitation-SLM grid when it is off-conjugate: the extended grid cropped to the beam
        self._rs = self._r2[np.abs(self._r2) <= self.imperfections.beam_fill + 1e-9]
        self._cache: OrderedDict[Any, Any] = OrderedDict()

    def _const(self, key: Any, make: Callable[[], _T]) -> _T:
        """Memoised constant; least recently used entries beyond 32 are dropped."""
        if key in self._cache:
            self._cache.move_to_end(key)
            return cast("_T", self._cache[key])
        value = self._cache[key] = make()
        while len(self._cache) > 32:
            self._cache.popitem(last=False)
        return value

    @property
    def exc_slm_coords(self) -> np.ndarray:
        """1-D coordinates (objective pupil radii) of the grid the excitation SLM field lives on."""
        return (self._rs if self.imperfections.exc_slm_offset_mm != 0.0 else self._r).copy()

    @property
    def pupil_coords(self) -> np.ndarray:
        """1-D coordinates (pupil radii) of the ``N x N`` objective pupil grid."""
        return self._r.copy()

    def to_numpy(self, a: Array) -> np.ndarray:
        """Backend array -> numpy array."""
        return cast("np.ndarray", self.xp.to_numpy(a))

    @property
    def pupil_mask(self) -> np.ndarray:
        """Boolean unit-disk aperture on the ``N x N`` pupil grid."""
        return self._mask.copy()

    @property
    def full_focal_coords(self) -> np.ndarray:
        """1-D coordinates (``lambda/NA``) of the full-period focal grid."""
        return self._u2.copy()

    @property
    def camera_coords(self) -> np.ndarray:
        """1-D coordinates (``lambda/NA``) of the camera grid at the sample-conjugate plane."""
        return self._ucam.copy()
