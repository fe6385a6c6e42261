"""What lies on the simulated bench, by name: the sample and the bench's true imperfections.

A config file or a widget names a reflector, an aberration (strength, spectrum, parity, seed,
layer distance) and a choice of symmetry breaking; :func:`bench_sample` and
:func:`symmetry_breaking` turn those names into the optics' :class:`~napari_reflao.optics.Sample`
and :class:`~napari_reflao.optics.Imperfections`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from napari_reflao._util import check_float
from napari_reflao.optics import Imperfections, Registration, Sample, parity_vector
from napari_reflao.optics.spectra import SPECTRA, sample_aberration

__all__ = [
    "ABERRATION_PARITIES",
    "REFLECTORS",
    "SYMMETRY_BREAKING",
    "bench_sample",
    "symmetry_breaking",
]

REFLECTORS: tuple[str, ...] = ("mirror", "guide star", "beads on mirror", "beads in agarose")
"""Reflector kinds of the bench (see :func:`bench_sample` for how each maps onto the optics)."""

ABERRATION_PARITIES: tuple[str, ...] = ("all", "even", "odd")
"""Choices of the modes a bench aberration is drawn over (see :func:`bench_sample`)."""

SYMMETRY_BREAKING: tuple[str, ...] = ("typical", "none", "registration only", "off-conjugate only")
"""Choices of :func:`symmetry_breaking` (which true imperfections the bench has)."""

def symmetry_breaking(choice: str) -> Imperfections:
    """The bench's true imperfections for a named choice.

    Parameters
    ----------
    choice
        ``"typical"`` (:meth:`Imperfections.typical`: mis-registered halves and an excitation
        SLM 25 mm off the conjugate plane), ``"none"`` (the ideal instrument),
        ``"registration only"`` or ``"off-conjugate only"`` (one of the two effects).

    Returns
    -------
    Imperfections
    """
    key = str(choice).strip().lower()
    typical = Imperfections.typical()
    if key == "typical":
        return typical
    if key == "none":
        return Imperfections.none()
    if key == "registration only":
        return replace(typical, exc_slm_offset_mm=0.0)
    if key == "off-conjugate only":
        return replace(typical, exc_registration=Registration(), det_registration=Registration())
    raise ValueError(f"symmetry breaking must be one of {list(SYMMETRY_BREAKING)}, got {choice!r}")


def bench_sample(
    reflector: str = "mirror",
    *,
    mirror_z_um: float = 0.0,
    aberration_scale: float = 0.0,
    aberration_seed: int = 0,
    layer_distance_um: float | None = None,
    n_modes: int = 28,
    guide_star_um: tuple[float, float] = (0.0, 0.0),
    aberration_parity: str = "all",
    aberration_spectrum: str = "recipe",
    aberration_rms_rad: float = 0.0,
) -> Sample:
    """The optics' :class:`~napari_reflao.optics.Sample` for a bench reflector and aberration.

    Parameters
    ----------
    reflector
        One of :data:`REFLECTORS`:

        ``"mirror"``
            A plane mirror (``Sample(reflector="mirror")``).
        ``"guide star"``
            A point scatterer (``reflector="point"``) at ``guide_star_um``.
        ``"beads on mirror"``
            Approximated by the mirror: the mirror's specular reflection outshines the beads'
            scattered light by orders of magnitude, so the reflected-light cameras see the
            mirror; the beads only matter for two-photon validation
            (:func:`napari_reflao.optics.bead_image`), which is not a camera image.
        ``"beads in agarose"``
            Approximated by a point guide star (``reflector="point"``): in agarose there is no
            mirror, and the reflected light comes from the guide stars (scatterers) mixed in
            with the fluorescent beads; the agarose and whatever lies above it is the
            aberrating layer. The beads' fluorescence is not a reflected-light image.
    mirror_z_um
        Axial offset of the reflector from focus (micrometres, positive away from the
        objective).
    aberration_scale
        Strength of the sample's aberrating layer: the scale of one draw of the paper's recipe
        (:func:`napari_reflao.datasets.recipe_coefficients`; dimensionless, ``1`` = the literal
        recipe, 5.98 rad RMS for 28 modes); ``0`` for no layer.
    aberration_seed
        Seed of that draw (integer).
    layer_distance_um
        Distance of the layer from the reflector (micrometres); ``None``, ``0`` or ``inf``
        puts it in the pupil plane (both passes see the same pupil phase).
    n_modes
        Modes ``J`` of the recipe draw.
    guide_star_um
        Lateral position ``(x, y)`` of a guide star (micrometres).
    aberration_parity
        Modes the recipe is drawn over: ``"all"`` (``Z_2 .. Z_J``), ``"even"`` (azimuthal
        order ``m`` even: the modes a mirror doubles, so the only ones a pupil-plane
        aberration on a mirror shows) or ``"odd"``. See
        :func:`~napari_reflao.datasets.recipe_coefficients` (``modes``).
    aberration_spectrum
        ``"recipe"`` (default: the paper's shuffled harmonic sequence), ``"smooth"`` or
        ``"tissue"`` (see :mod:`napari_reflao.optics.spectra`), drawn from ``aberration_seed``.
    aberration_rms_rad
        RMS wavefront of the layer (radians). ``0`` (default): the strength of
        ``aberration_scale``, i.e. ``aberration_scale * recipe_rms(n_modes)`` (1.5 rad at scale
        0.25 for 28 modes), for every spectrum; a recipe draw at scale ``s`` is the same vector
        whichever way its strength is given.

    Returns
    -------
    Sample
    """
    from napari_reflao.datasets import recipe_coefficients, recipe_rms

    key = str(reflector).strip().lower()
    if key not in REFLECTORS:
        raise ValueError(f"reflector must be one of {list(REFLECTORS)}, got {reflector!r}")
    scale = check_float(aberration_scale, "aberration_scale", ge=0)
    par = str(aberration_parity).strip().lower()
    if par not in ABERRATION_PARITIES:
        raise ValueError(
            f"aberration_parity must be one of {list(ABERRATION_PARITIES)}, "
            f"got {aberration_parity!r}"
        )
    spectrum = str(aberration_spectrum).strip().lower()
    if spectrum not in SPECTRA:
        raise ValueError(f"aberration_spectrum must be one of {list(SPECTRA)}, "
                         f"got {aberration_spectrum!r}")
    rms = float(aberration_rms_rad)
    if not (math.isfinite(rms) and rms >= 0):
        raise ValueError(f"aberration_rms_rad must be a finite number >= 0, got {rms!r}")
    layer = None
    if spectrum == "recipe" and (scale > 0 or rms > 0):
        modes = None
        if par != "all":
            sign = 1.0 if par == "even" else -1.0
            pv = parity_vector(int(n_modes))
            modes = [j for j in range(2, int(n_modes) + 1) if pv[j - 1] == sign]
        layer = recipe_coefficients(int(aberration_seed), n_modes=int(n_modes),
                                    scale=scale if rms == 0 else 1.0, modes=modes)
        if rms > 0:
            layer = layer * (rms / float(np.sqrt(np.sum(layer[1:] ** 2))))
    elif spectrum != "recipe":
        strength = rms if rms > 0 else scale * recipe_rms(int(n_modes))
        if strength > 0:
            layer = sample_aberration(int(aberration_seed), spectrum, strength, int(n_modes),
                                      parity=None if par == "all" else par)
    distance = None if layer_distance_um in (None, 0, 0.0) else float(layer_distance_um)  # type: ignore[arg-type]
    if distance is not None and math.isinf(distance):
        distance = None
    kind = "mirror" if key in ("mirror", "beads on mirror") else "point"
    return Sample(
        reflector=kind,  # type: ignore[arg-type]
        mirror_z_um=float(mirror_z_um),
        layer_rad=layer,
        layer_distance_um=distance if layer is not None else None,
        guide_star_um=(float(guide_star_um[0]), float(guide_star_um[1])),
    )
