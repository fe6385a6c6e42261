"""The SLM's coordinates and the pupil's: registration maps, planes re-centred on the axis.

An estimate (a network's labels, the refinement's unknown) is the sample's phase in the
objective pupil's coordinates; an SLM half's pattern reaches the pupil through the half's
registration, and each camera plane sees the light where its crop sits. These helpers take the
estimate to the SLM (:func:`_slm_maps`) and a rig's stacks to the planes a network was trained
on (:func:`recentred`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["recentred"]


def _slm_maps(imperfections: Any, n_modes: int) -> dict[str, np.ndarray] | None:
    """Per SLM half the ``(J, J)`` pupil -> SLM map of ``imperfections``' registrations.

    ``None`` where nothing is known (``imperfections`` is ``None``) or both halves are
    registered exactly: the SLM's coordinates are then the pupil's.
    """
    if imperfections is None or (imperfections.exc_registration.is_identity
                                 and imperfections.det_registration.is_identity):
        return None
    from napari_reflao.optics.zernike import pupil_to_slm_matrix

    return {"exc": pupil_to_slm_matrix(imperfections.exc_registration, n_modes),
            "det": pupil_to_slm_matrix(imperfections.det_registration, n_modes)}


def recentred(stacks: np.ndarray, offsets_px: Sequence[tuple[float, float]]) -> np.ndarray:
    """Each plane of ``stacks`` moved so that its light lies on the crop's centre again.

    Parameters
    ----------
    stacks
        ``(..., P, M, M)`` camera images (any dtype).
    offsets_px
        Per plane, the camera crop's lateral offset ``(x, y)`` in camera pixels
        (:meth:`OpticalParams.camera_shift_px
        <napari_reflao.optics.OpticalParams.camera_shift_px>`; the light then lies at
        ``-offset`` in the crop).

    Returns
    -------
    ndarray
        The same shape and dtype: plane ``k`` moved by the nearest whole pixels of
        ``offsets_px[k]`` (what is left is below half a pixel), the rows and columns moved in
        from outside filled with the plane's lowest value (its dark level). A network trained
        on planes centred on the axis reads a rig's stack as it was trained to.
    """
    a = np.asarray(stacks)
    if a.ndim < 3 or a.shape[-3] != len(offsets_px):
        raise ValueError(f"stacks must be (..., P, M, M) with P = {len(offsets_px)} planes, got "
                         f"shape {a.shape}")
    out = a.copy()
    for k, (ox, oy) in enumerate(offsets_px):
        dx, dy = round(float(ox)), round(float(oy))
        if dx == 0 and dy == 0:
            continue
        plane = a[..., k, :, :]
        fill = plane.min(axis=(-2, -1), keepdims=True)
        moved = np.roll(plane, (dy, dx), axis=(-2, -1))
        if dy > 0:
            moved[..., :dy, :] = fill
        elif dy < 0:
            moved[..., dy:, :] = fill
        if dx > 0:
            moved[..., :, :dx] = fill
        elif dx < 0:
            moved[..., :, dx:] = fill
        out[..., k, :, :] = moved
    return out
