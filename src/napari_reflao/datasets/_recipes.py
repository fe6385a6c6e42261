"""Random phase modulations for training data: the paper's harmonic recipe.

Each modulation is a Zernike coefficient vector (Noll ``Z_1 .. Z_J``, radians of phase,
RMS-normalised modes) built as in the paper: the harmonic sequence ``1.5 pi / n`` for
``n = 1 .. J - 1`` is shuffled over ``Z_2 .. Z_J``, every element gets a random sign, and
piston ``Z_1`` is 0. A documented ``scale`` multiplies the whole vector (``scale = 1`` is the
literal recipe).

Because only the order and the signs are random, **every** recipe vector has the same norm:
its RMS wavefront is ``scale * sqrt(sum_n (1.5 pi / n)^2)``, 5.98 rad for ``J = 28`` (see
:func:`recipe_rms`). That is a very strong aberration (on-axis Strehl ~ 0.003), which needs a
256-pixel pupil grid to sample; use ``scale < 1`` for moderate datasets.

A dataset pairs an excitation and a detection vector per sample, ``(2, J)`` (row 0 excitation,
row 1 detection), in one of three kinds (:data:`DATASET_KINDS`), one per network of the paper:

``"independent"``
    Excitation and detection drawn independently (Network 1).
``"coupled"``
    Detection = excitation times ``(1 + u)`` with ``u ~ U(-coupling, +coupling)`` per
    coefficient (Network 2, "a variance of +/-30 % between excitation and detection").
    Both vectors are in objective-pupil coordinates of their own pass, so the same sample
    phase has equal coefficients in both; the ``(-1)^m`` excitation->detection correspondence
    is a property of the reflection that the forward model applies, not part of the recipe.
``"detection"``
    Excitation zero, detection a recipe draw (Network 3, guide stars / detection only).

Sample ``index`` of a dataset with ``seed`` depends only on ``(seed, index)``: the generator
is the ``index``-th child of ``SeedSequence(seed)`` (``spawn_key=(index,)``), so a dataset
interrupted at any point resumes with identical samples, whatever the batch boundaries.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = [
    "DATASET_KINDS",
    "draw_modulation",
    "draw_modulations",
    "recipe_coefficients",
    "recipe_rms",
]

DATASET_KINDS: tuple[str, ...] = ("independent", "coupled", "detection")
"""Dataset kinds: which of excitation / detection carry a modulation, and how they relate."""

_BASE_RAD = 1.5 * math.pi  # first (largest) element of the harmonic sequence, radians


def _check_n_modes(n_modes: object) -> int:
    if isinstance(n_modes, (bool, np.bool_)) or not isinstance(n_modes, (int, np.integer)):
        raise ValueError(f"n_modes must be an integer >= 2 (piston plus one mode), got {n_modes!r}")
    if n_modes < 2:
        raise ValueError(f"n_modes must be >= 2 (piston plus at least one mode), got {n_modes}")
    return int(n_modes)


def _check_scale(scale: object) -> float:
    try:
        s = float(scale)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"scale must be a finite number >= 0, got {scale!r}") from None
    if not (math.isfinite(s) and s >= 0.0):
        raise ValueError(f"scale must be a finite number >= 0, got {scale!r}")
    return s


def _check_coupling(coupling: object) -> float:
    try:
        c = float(coupling)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"coupling must be a number in [0, 1), got {coupling!r}") from None
    if not (0.0 <= c < 1.0):  # also rejects NaN
        raise ValueError(
            f"coupling must be in [0, 1) (a relative variation below 100 %), got {coupling!r}"
        )
    return c


def _check_count(value: object, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return int(value)


def _check_kind(kind: object) -> str:
    if kind not in DATASET_KINDS:
        allowed = ", ".join(map(repr, DATASET_KINDS))
        raise ValueError(f"unknown dataset kind {kind!r}; allowed kinds are {allowed}")
    return str(kind)


def recipe_rms(n_modes: int = 28, scale: float = 1.0) -> float:
    """RMS wavefront (radians) of every recipe vector: ``scale * sqrt(sum_n (1.5 pi / n)^2)``.

    Parameters
    ----------
    n_modes
        Number of modes ``J`` (``Z_1 .. Z_J``), ``>= 2``.
    scale
        Recipe scale factor (dimensionless, ``>= 0``).

    Returns
    -------
    float
        5.98 rad for ``J = 28`` at ``scale = 1``; it tends to ``1.5 pi * pi / sqrt(6)``
        = 6.04 rad as ``J`` grows.
    """
    n_modes = _check_n_modes(n_modes)
    s = _check_scale(scale)
    n = np.arange(1, n_modes, dtype=float)
    return s * float(np.sqrt(np.sum((_BASE_RAD / n) ** 2)))


def recipe_coefficients(
    rng: np.random.Generator | int | Sequence[int] | np.random.SeedSequence,
    n_modes: int = 28,
    scale: float = 1.0,
    modes: Sequence[int] | None = None,
) -> np.ndarray:
    """One random modulation by the paper's recipe (radians).

    Parameters
    ----------
    rng
        A ``numpy.random.Generator`` (consumed: one permutation, then ``K`` signs, ``K`` the
        number of modes drawn), or anything ``numpy.random.default_rng`` accepts.
    n_modes
        Number of modes ``J`` (``Z_1 .. Z_J``), ``>= 2``.
    scale
        Factor on the whole vector (dimensionless, finite, ``>= 0``); ``1`` is the literal
        recipe with magnitudes ``1.5 pi / n``.
    modes
        Noll indices (``2 .. J``, distinct) the recipe is drawn over; the others stay 0. Default
        ``Z_2 .. Z_J``. With ``K`` modes the magnitudes are ``1.5 pi / n``, ``n = 1 .. K``: e.g.
        the even modes only (``m`` even, what a mirror doubles) at about the same RMS as a full
        draw.

    Returns
    -------
    ndarray, shape (n_modes,), float64
        ``c[0] = 0`` (piston); the drawn modes are a random permutation of
        ``scale * 1.5 pi / n`` (``n = 1 .. K``), each with a random sign.
    """
    n_modes = _check_n_modes(n_modes)
    s = _check_scale(scale)
    if modes is None:
        index = np.arange(1, n_modes)
    else:
        try:
            js = [int(j) for j in modes]
        except (TypeError, ValueError):
            raise ValueError(f"modes must be Noll indices, got {modes!r}") from None
        if not js or len(set(js)) != len(js) or not all(2 <= j <= n_modes for j in js):
            raise ValueError(
                f"modes must be distinct Noll indices in 2..{n_modes} (at least one), got {js}"
            )
        index = np.array(js) - 1
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    k = len(index)
    magnitudes = _BASE_RAD / np.arange(1, k + 1, dtype=float)
    signs = np.where(gen.random(k) < 0.5, -1.0, 1.0)
    out = np.zeros(n_modes)
    out[index] = s * signs * gen.permutation(magnitudes)
    return out


def _sample_rng(seed: int, index: int) -> np.random.Generator:
    """Generator of sample ``index``: the ``index``-th spawned child of ``SeedSequence(seed)``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))


def draw_modulation(
    kind: str,
    seed: int,
    index: int,
    n_modes: int = 28,
    scale: float = 1.0,
    coupling: float = 0.3,
) -> np.ndarray:
    """Excitation and detection modulation of sample ``index`` of a dataset (radians).

    Parameters
    ----------
    kind
        One of :data:`DATASET_KINDS`: ``"independent"``, ``"coupled"`` or ``"detection"``.
    seed
        Dataset seed (integer ``>= 0``).
    index
        Sample index in the dataset (integer ``>= 0``); the result depends only on
        ``(seed, index)`` and the other arguments.
    n_modes
        Modes per path ``J``, ``>= 2``.
    scale
        Recipe scale factor (see :func:`recipe_coefficients`).
    coupling
        Relative variation of detection about excitation for ``"coupled"``, in ``[0, 1)``
        (``0.3`` is the paper's +/-30 %); ignored by the other kinds.

    Returns
    -------
    ndarray, shape (2, n_modes), float64
        Row 0 excitation, row 1 detection coefficients (``Z_1 .. Z_J``, piston 0).
    """
    kind = _check_kind(kind)
    seed = _check_count(seed, "seed")
    index = _check_count(index, "index")
    n_modes = _check_n_modes(n_modes)
    s = _check_scale(scale)
    c = _check_coupling(coupling)
    rng = _sample_rng(seed, index)
    out = np.zeros((2, n_modes))
    if kind == "independent":
        out[0] = recipe_coefficients(rng, n_modes, s)
        out[1] = recipe_coefficients(rng, n_modes, s)
    elif kind == "coupled":
        out[0] = recipe_coefficients(rng, n_modes, s)
        out[1] = out[0] * (1.0 + rng.uniform(-c, c, n_modes))
    else:  # "detection"
        out[1] = recipe_coefficients(rng, n_modes, s)
    return out


def draw_modulations(
    kind: str,
    seed: int,
    start: int,
    count: int,
    n_modes: int = 28,
    scale: float = 1.0,
    coupling: float = 0.3,
) -> np.ndarray:
    """Samples ``start .. start + count - 1`` of a dataset, ``(count, 2, n_modes)`` (radians).

    Row ``k`` equals ``draw_modulation(kind, seed, start + k, ...)``, so any split of a dataset
    into batches gives the same samples. Arguments as in :func:`draw_modulation`; ``start`` and
    ``count`` are integers ``>= 0``.
    """
    kind = _check_kind(kind)
    seed = _check_count(seed, "seed")
    start = _check_count(start, "start")
    count = _check_count(count, "count")
    n_modes = _check_n_modes(n_modes)
    s = _check_scale(scale)
    c = _check_coupling(coupling)
    out = np.empty((count, 2, n_modes))
    for k in range(count):
        out[k] = draw_modulation(kind, seed, start + k, n_modes, s, c)
    return out
