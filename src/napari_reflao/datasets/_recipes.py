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

**Training over a range.** A :class:`Draw` says how each sample's *strength* (RMS wavefront)
and *spectrum* are drawn. The default, ``Draw()`` (``strength="recipe"``), is the recipe above
with its one fixed norm: every existing dataset, test and model is unchanged. A range draw, e.g.
``Draw.parse("log-uniform:0.05:3", "recipe,smooth,tissue", near_zero=0.15)``, gives each
vector an RMS drawn log-uniformly in ``[0.05, 3]`` rad -- or, for a share ``near_zero`` of the
samples, uniformly in ``[0, near_zero_rad)`` (the residual a closed loop leaves) -- and a
spectrum chosen with equal probability from the list
(:func:`napari_reflao.optics.spectra.sample_aberration`: ``"recipe"``, ``"smooth"``,
``"tissue"``). The kinds keep their rules: ``"coupled"`` draws the excitation and sets
detection = excitation times ``(1 + u)``; ``"detection"`` draws the detection only;
``"independent"`` draws each path on its own (strength and spectrum included). Still a pure
function of ``(seed, index)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao._util import check_float, check_int, refuse_unknown_keys
from napari_reflao.optics.spectra import SPECTRA, sample_aberration

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

__all__ = [
    "DATASET_KINDS",
    "STRENGTHS",
    "Draw",
    "draw_modulation",
    "draw_modulations",
    "draw_spectra",
    "recipe_coefficients",
    "recipe_rms",
]

DATASET_KINDS: tuple[str, ...] = ("independent", "coupled", "detection")
"""Dataset kinds: which of excitation / detection carry a modulation, and how they relate."""

_BASE_RAD = 1.5 * math.pi  # first (largest) element of the harmonic sequence, radians


def _check_n_modes(n_modes: object) -> int:
    if isinstance(n_modes, (bool, np.bool_)) or not isinstance(n_modes, (int, np.integer)):
        raise ValueError(f"n_modes must be an integer >= 2 (piston plus one mode), got {n_modes!r}")
    why = "n_modes must be >= 2 (piston plus at least one mode), got {value}"
    return check_int(n_modes, "n_modes", 2, below=why)


def _check_scale(scale: object) -> float:
    try:
        return check_float(scale, "scale", ge=0)
    except (TypeError, ValueError):  # also what float() raises: the same message
        raise ValueError(f"scale must be a finite number >= 0, got {scale!r}") from None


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
    return check_int(value, name, 0, below=f"{name} must be >= 0, got {{value}}")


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


STRENGTHS: tuple[str, ...] = ("recipe", "fixed", "log-uniform")
"""How a :class:`Draw` sets each sample's RMS wavefront."""


@dataclass(frozen=True)
class Draw:
    """How the strength and spectrum of each sample's modulation are drawn (plain data).

    Attributes
    ----------
    strength
        ``"recipe"`` (default): the paper's recipe times the dataset's ``scale``; every vector
        has the RMS :func:`recipe_rms` (``low_rad``, ``high_rad``, ``near_zero`` and ``spectra``
        must keep their defaults). ``"fixed"``: every sample has RMS ``low_rad``.
        ``"log-uniform"``: RMS log-uniform in ``[low_rad, high_rad]``. The dataset's ``scale``
        applies to ``"recipe"`` only.
    low_rad, high_rad
        RMS wavefront bounds, radians (``0 < low_rad <= high_rad``; ``"fixed"`` uses
        ``low_rad`` and needs ``high_rad == low_rad``).
    near_zero
        Share of the samples, in ``[0, 1)``, whose RMS is instead uniform in
        ``[0, near_zero_rad)``: the small residuals a closed loop's later stacks show.
    near_zero_rad
        Upper bound of those residuals, radians (``> 0``).
    spectra
        Spectra (names of :data:`~napari_reflao.optics.spectra.SPECTRA`), one chosen with equal
        probability per vector.
    """

    strength: str = "recipe"
    low_rad: float = 0.0
    high_rad: float = 0.0
    near_zero: float = 0.0
    near_zero_rad: float = 0.1
    spectra: tuple[str, ...] = ("recipe",)

    def __post_init__(self) -> None:
        if self.strength not in STRENGTHS:
            raise ValueError(
                f"strength must be one of {', '.join(map(repr, STRENGTHS))}, got {self.strength!r}"
            )
        spectra = (self.spectra,) if isinstance(self.spectra, str) else tuple(self.spectra)
        object.__setattr__(self, "spectra", tuple(str(x) for x in spectra))
        for name in ("low_rad", "high_rad", "near_zero", "near_zero_rad"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"{name} must be a number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.strength == "recipe":
            default = (0.0, 0.0, 0.0, 0.1, ("recipe",))
            if (self.low_rad, self.high_rad, self.near_zero, self.near_zero_rad,
                    self.spectra) != default:
                raise ValueError(
                    "strength 'recipe' is the paper's recipe at the dataset's scale: it takes no "
                    "bounds, near-zero share or spectra (use 'fixed' or 'log-uniform')"
                )
            return
        if not self.spectra or any(x not in SPECTRA for x in self.spectra):
            raise ValueError(
                f"spectra must be one or more of {', '.join(SPECTRA)}, got {list(self.spectra)}"
            )
        if len(set(self.spectra)) != len(self.spectra):
            raise ValueError(f"spectra must not repeat, got {list(self.spectra)}")
        lo, hi = self.low_rad, self.high_rad
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
            raise ValueError(f"the RMS bounds must satisfy 0 < low <= high rad, got {lo}, {hi}")
        if self.strength == "fixed" and hi != lo:
            raise ValueError(f"strength 'fixed' has one RMS (low = high), got {lo}, {hi}")
        if not (0.0 <= self.near_zero < 1.0):
            raise ValueError(f"near_zero must be a share in [0, 1), got {self.near_zero}")
        if not (math.isfinite(self.near_zero_rad) and self.near_zero_rad > 0.0):
            raise ValueError(f"near_zero_rad must be > 0, got {self.near_zero_rad}")

    @property
    def is_recipe(self) -> bool:
        """Whether this is the paper's recipe (the default, today's datasets)."""
        return self.strength == "recipe"

    @classmethod
    def parse(
        cls,
        strength: str = "recipe",
        spectra: str | Sequence[str] | None = None,
        near_zero: float = 0.0,
        near_zero_rad: float = 0.1,
    ) -> Draw:
        """A draw from the command line's words.

        Parameters
        ----------
        strength
            ``"recipe"``, ``"fixed:R"`` or ``"log-uniform:LOW:HIGH"`` (radians RMS), e.g.
            ``"log-uniform:0.05:3"``.
        spectra
            Comma-separated names (``"recipe,smooth,tissue"``) or a sequence; default
            ``"recipe"``.
        near_zero, near_zero_rad
            As the attributes.
        """
        words = str(strength).strip().split(":")
        name, numbers = words[0], words[1:]
        if isinstance(spectra, str):
            spec: tuple[str, ...] = tuple(x.strip() for x in spectra.split(",") if x.strip())
        else:
            spec = ("recipe",) if spectra is None else tuple(spectra)
        need = {"recipe": 0, "fixed": 1, "log-uniform": 2}.get(name)
        if need is None or len(numbers) != need:
            raise ValueError(
                f"strength must be 'recipe', 'fixed:RMS' or 'log-uniform:LOW:HIGH' (radians), "
                f"got {strength!r}"
            )
        try:
            values = [float(x) for x in numbers]
        except ValueError:
            raise ValueError(f"the numbers of strength {strength!r} must be radians") from None
        if name == "recipe":
            if spec != ("recipe",) or near_zero:
                raise ValueError(
                    "--spectra and --near-zero need a strength range (e.g. log-uniform:0.05:3); "
                    "the recipe strength is the paper's recipe"
                )
            return cls()
        lo = values[0]
        hi = values[1] if name == "log-uniform" else lo
        return cls(name, lo, hi, float(near_zero), float(near_zero_rad), spec)

    def __str__(self) -> str:
        if self.is_recipe:
            return "recipe"
        rng = (f"{self.low_rad:g}" if self.strength == "fixed"
               else f"{self.low_rad:g}-{self.high_rad:g}")
        near = (f", {self.near_zero:.0%} below {self.near_zero_rad:g} rad"
                if self.near_zero else "")
        return f"{self.strength} {rng} rad RMS{near}; spectra {'+'.join(self.spectra)}"

    def max_rms_rad(self, n_modes: int = 28, scale: float = 1.0) -> float:
        """RMS wavefront (radians) of the strongest vector this draw gives.

        ``recipe_rms(n_modes, scale)`` for the recipe, else the upper bound of the range (or
        ``near_zero_rad`` if that is larger).
        """
        if self.is_recipe:
            return recipe_rms(n_modes, scale)
        return max(self.high_rad, self.near_zero_rad if self.near_zero else 0.0)

    def to_plain(self) -> dict[str, Any]:
        """Plain JSON (a store attribute, a model's ``optical_params["draw"]``)."""
        return {
            "strength": self.strength, "low_rad": self.low_rad, "high_rad": self.high_rad,
            "near_zero": self.near_zero, "near_zero_rad": self.near_zero_rad,
            "spectra": list(self.spectra),
        }

    @classmethod
    def from_plain(cls, d: Mapping[str, Any] | None) -> Draw:
        """Inverse of :meth:`to_plain`; ``None`` (from before draws existed) is the recipe."""
        if d is None:
            return cls()
        refuse_unknown_keys(
            d, {"strength", "low_rad", "high_rad", "near_zero", "near_zero_rad", "spectra"}, "Draw"
        )
        dd = dict(d)
        if "spectra" in dd:
            dd["spectra"] = tuple(dd["spectra"])
        return cls(**dd)

    def vector(
        self, rng: np.random.Generator, n_modes: int, scale: float = 1.0
    ) -> tuple[np.ndarray, str]:
        """One vector ``(J,)`` (radians, piston 0) and the name of its spectrum.

        Consumes ``rng``: for the recipe exactly as :func:`recipe_coefficients`; otherwise one
        uniform number for the near-zero choice (if ``near_zero > 0``), one for the RMS, one
        integer for the spectrum (if there are several), then the spectrum's own draw.
        """
        if self.is_recipe:
            return recipe_coefficients(rng, n_modes, scale), "recipe"
        if self.near_zero > 0.0 and rng.random() < self.near_zero:
            rms = float(rng.uniform(0.0, self.near_zero_rad))
        elif self.strength == "fixed":
            rms = self.low_rad
        else:
            rms = float(np.exp(rng.uniform(math.log(self.low_rad), math.log(self.high_rad))))
        k = int(rng.integers(len(self.spectra))) if len(self.spectra) > 1 else 0
        return sample_aberration(rng, self.spectra[k], rms, n_modes), self.spectra[k]


def _check_draw(draw: object, n_modes: int) -> Draw:
    if draw is None:
        return Draw()
    if not isinstance(draw, Draw):
        raise ValueError(f"draw must be a Draw or None, got {draw!r}")
    if not draw.is_recipe and n_modes < 4:
        raise ValueError(f"a range draw needs n_modes >= 4 (up to defocus), got {n_modes}")
    return draw


def _check_args(
    kind: object, seed: object, counts: Mapping[str, object], n_modes: object, scale: object,
    coupling: object, draw: object,
) -> tuple[str, int, list[int], int, float, float, Draw]:
    """The checked arguments of a draw, in this order; ``counts``: further integers ``>= 0``."""
    kind = _check_kind(kind)
    seed = _check_count(seed, "seed")
    checked = [_check_count(value, name) for name, value in counts.items()]
    n = _check_n_modes(n_modes)
    s, c = _check_scale(scale), _check_coupling(coupling)
    return kind, seed, checked, n, s, c, _check_draw(draw, n)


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
    draw: Draw | None = None,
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
        Modes per path ``J``, ``>= 2`` (``>= 4`` for a range draw).
    scale
        Recipe scale factor (see :func:`recipe_coefficients`); used by the recipe draw only.
    coupling
        Relative variation of detection about excitation for ``"coupled"``, in ``[0, 1)``
        (``0.3`` is the paper's +/-30 %); ignored by the other kinds.
    draw
        How strength and spectrum are drawn (:class:`Draw`); ``None``: the recipe.

    Returns
    -------
    ndarray, shape (2, n_modes), float64
        Row 0 excitation, row 1 detection coefficients (``Z_1 .. Z_J``, piston 0).
    """
    return _draw_one(kind, seed, index, n_modes, scale, coupling, draw)[0]


def _draw_one(
    kind: str, seed: int, index: int, n_modes: int, scale: float, coupling: float,
    draw: Draw | None,
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Sample ``index`` and the spectrum of each drawn path (exc first)."""
    kind, seed, (index,), n_modes, s, c, d = _check_args(
        kind, seed, {"index": index}, n_modes, scale, coupling, draw
    )
    rng = _sample_rng(seed, index)
    out = np.zeros((2, n_modes))
    if kind == "independent":
        out[0], sp_exc = d.vector(rng, n_modes, s)
        out[1], sp_det = d.vector(rng, n_modes, s)
        return out, (sp_exc, sp_det)
    if kind == "coupled":
        out[0], sp = d.vector(rng, n_modes, s)
        out[1] = out[0] * (1.0 + rng.uniform(-c, c, n_modes))
        return out, (sp, sp)
    out[1], sp = d.vector(rng, n_modes, s)  # "detection"
    return out, ("", sp)


def draw_modulations(
    kind: str,
    seed: int,
    start: int,
    count: int,
    n_modes: int = 28,
    scale: float = 1.0,
    coupling: float = 0.3,
    draw: Draw | None = None,
) -> np.ndarray:
    """Samples ``start .. start + count - 1`` of a dataset, ``(count, 2, n_modes)`` (radians).

    Row ``k`` equals ``draw_modulation(kind, seed, start + k, ...)``, so any split of a dataset
    into batches gives the same samples. Arguments as in :func:`draw_modulation`; ``start`` and
    ``count`` are integers ``>= 0``.
    """
    return _draw_many(kind, seed, start, count, n_modes, scale, coupling, draw)[0]


def draw_spectra(
    kind: str,
    seed: int,
    start: int,
    count: int,
    n_modes: int = 28,
    scale: float = 1.0,
    coupling: float = 0.3,
    draw: Draw | None = None,
) -> np.ndarray:
    """The spectrum of samples ``start .. start + count - 1``, ``(count, 2)`` strings.

    Column 0 names the excitation's spectrum, column 1 the detection's (``""`` for a path the
    kind leaves at zero; ``"recipe"`` everywhere for the recipe draw): what stratified
    evaluation groups by. Arguments as in :func:`draw_modulations`, which gives the vectors.
    """
    return _draw_many(kind, seed, start, count, n_modes, scale, coupling, draw)[1]


def _draw_many(
    kind: str, seed: int, start: int, count: int, n_modes: int, scale: float, coupling: float,
    draw: Draw | None,
) -> tuple[np.ndarray, np.ndarray]:
    kind, seed, (start, count), n_modes, s, c, d = _check_args(
        kind, seed, {"start": start, "count": count}, n_modes, scale, coupling, draw
    )
    out = np.empty((count, 2, n_modes))
    names = np.empty((count, 2), dtype=object)
    for k in range(count):
        out[k], names[k] = _draw_one(kind, seed, start + k, n_modes, s, c, d)
    return out, names.astype(str) if count else np.empty((0, 2), dtype=str)
