"""What a network is, without torch: the paper's presets and the model metadata (ModelSpec).

Presets (:data:`PRESETS`) tie an architecture's output to a dataset kind, as in the paper:
``network1`` (independent excitation and detection, outputs exc + det), ``network2``
(coupled, exc + det) and ``network3`` (detection only, e.g. guide stars; outputs det).

This module imports neither torch nor any module that does, so the command line can offer the
presets (:data:`PRESETS`, :data:`PRESET_KINDS`) and check a model's metadata without paying
torch's import time.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao import __version__
from napari_reflao.datasets import DATASET_KINDS

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

__all__ = [
    "ARCHITECTURE_NAMES",
    "DEFAULT_MODELS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "INPUT_NORMALISATIONS",
    "LIMITS",
    "OUTPUT_PATHS",
    "PRESETS",
    "PRESET_KINDS",
    "SHIPPED_MODELS",
    "ModelSpec",
    "Preset",
    "spec_for_preset",
]

SHIPPED_MODELS: tuple[str, ...] = ("network1", "network2", "network3", "network2-range",
                                   "network3-range")
"""Names of the models shipped with the package, under ``napari_reflao/models/<name>/``."""

DEFAULT_MODELS: dict[str, str] = {"mirror": "network2", "guide_star": "network3-range"}
"""The shipped model each correction mode uses when none is named: where the benchmark says
it corrects best (docs/benchmarks.md "Robustness"; network3-range is better than network3 in
all 18 guide-star cells and makes no sample worse; the mirror's hybrid was measured with
network2, and network2-range carries no uncertainty head yet)."""

FORMAT_NAME = "napari-reflao-model"
FORMAT_VERSION = 1

ARCHITECTURE_NAMES: tuple[str, ...] = ("paper", "resnet")
"""Names of the architectures; the modules behind them are ``napari_reflao.network.ARCHITECTURES``
(kept here as names only, so that checking a spec needs no torch)."""

INPUT_NORMALISATIONS: tuple[str, ...] = ("divide_by_255",)
"""Supported input normalisations; ``"divide_by_255"``: ``x = uint8 / 255`` in ``[0, 1]``."""

OUTPUT_PATHS: tuple[str, ...] = ("exc", "det")
"""The output paths in the order the network concatenates them (DESIGN §2: exc, then det)."""


@dataclass(frozen=True)
class Preset:
    """A network of the paper: which dataset kind it is trained on and what it outputs."""

    name: str
    kind: str
    outputs: tuple[str, ...]
    description: str


PRESETS: dict[str, Preset] = {
    "network1": Preset(
        "network1", "independent", ("exc", "det"),
        "independent excitation and detection modulations (planar reflector)",
    ),
    "network2": Preset(
        "network2", "coupled", ("exc", "det"),
        "detection = excitation +/-30 % (weakly scattering samples)",
    ),
    "network3": Preset(
        "network3", "detection", ("det",),
        "detection modulations only (scattering guide stars)",
    ),
}
"""The three networks of the paper, by name (iterating gives the names in order)."""

PRESET_KINDS: dict[str, str] = {name: p.kind for name, p in PRESETS.items()}
"""Preset name -> the dataset kind (:data:`~napari_reflao.datasets.DATASET_KINDS`) it trains on."""


LIMITS: dict[str, int] = {
    "input_planes": 16,
    "input_side_px": 4096,
    "n_modes": 1000,
    "dense": 65536,
    "width": 4096,
    "head_pool": 64,
    "blocks": 64,
    "stages": 8,
    "parameters": 1 << 30,
}
"""Sane upper bounds of a model's declared sizes, checked before anything is allocated.

A model file states the sizes of the network it holds (``input_shape``, ``n_modes``, layer
widths in ``arch_options``); a corrupt or hostile file could otherwise make the loader build
a network of terabytes. The bounds are far above any network of this project (the paper's:
``(3, 192, 192)`` inputs, ``J = 28``, a 3072-wide dense layer; a 640 x 480 camera is the
largest image): ``input_planes`` and ``input_side_px`` bound ``input_shape``, ``n_modes`` is
``J``, ``dense`` (paper CNN), ``width`` / ``head_pool`` / ``blocks`` per stage / ``stages``
(ResNet) bound ``arch_options``; ``parameters`` bounds the weights of the network in all
(4 GiB of float32; the paper CNN has 5.6 million), checked by the loader on a network built
without memory (torch's meta device)."""


def _check_input_shape(shape: Sequence[int]) -> tuple[int, int, int]:
    """``shape`` as ``(planes, height_px, width_px)`` of positive integers, else ``ValueError``.

    Also refuses sizes beyond :data:`LIMITS` (``input_planes``, ``input_side_px``), naming the
    limit: a network for them would not fit in memory.
    """
    try:
        t = tuple(int(s) for s in shape)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"input_shape must be (planes, height, width), got {shape!r}") from None
    if len(t) != 3 or min(t) < 1 or any(int(s) != s for s in shape):
        raise ValueError(f"input_shape must be three positive integers (P, M, M), got {shape!r}")
    if t[0] > LIMITS["input_planes"] or max(t[1:]) > LIMITS["input_side_px"]:
        raise ValueError(
            f"input_shape {list(t)} exceeds the limits of {LIMITS['input_planes']} planes and "
            f"{LIMITS['input_side_px']} pixels per side (this project's stacks are 3 x 192 x 192)"
        )
    return t[0], t[1], t[2]


def _check_arch_sizes(options: Mapping[str, Any]) -> None:
    """Refuse layer sizes in ``arch_options`` beyond :data:`LIMITS` (types: the architecture's)."""
    for key in ("dense", "width", "head_pool"):
        v = options.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v > LIMITS[key]:
            raise ValueError(f"arch_options.{key} = {v!r} exceeds the limit of {LIMITS[key]}")
    blocks = options.get("blocks")
    if isinstance(blocks, (list, tuple)):
        if len(blocks) > LIMITS["stages"]:
            raise ValueError(
                f"arch_options.blocks has {len(blocks)} stages, the limit is {LIMITS['stages']}"
            )
        for b in blocks:
            if isinstance(b, (int, float)) and not isinstance(b, bool) and b > LIMITS["blocks"]:
                raise ValueError(
                    f"arch_options.blocks holds {b!r} blocks in a stage, the limit is "
                    f"{LIMITS['blocks']}"
                )


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild, check and use a trained network (stored as JSON).

    Attributes
    ----------
    architecture
        One of :data:`ARCHITECTURE_NAMES`.
    kind
        Dataset kind it was trained on (:data:`~napari_reflao.datasets.DATASET_KINDS`).
    n_modes
        ``J``: Zernike modes ``Z1..ZJ`` per output path (Noll, RMS-normalised, radians).
    outputs
        Output paths in order: ``("exc", "det")`` or ``("det",)`` (or ``("exc",)``).
    preset
        ``"network1"``, ``"network2"``, ``"network3"`` or ``None``.
    input_shape
        ``(P, M, M)`` of the uint8 input stacks (planes, pixels, pixels).
    input_normalisation
        One of :data:`INPUT_NORMALISATIONS`.
    arch_options
        Keyword options of the architecture (JSON values).
    optical_params
        Plain dict of the optics the training data came from (forward model / dataset attrs).
    training
        Provenance: data source, configuration, epochs, seeds, software version.
    metrics
        Validation metrics (radians), e.g. ``{"val_mae": ...}``.
    software_version
        napari-reflao version that wrote the file.
    """

    architecture: str
    kind: str
    n_modes: int
    outputs: tuple[str, ...] = ("exc", "det")
    preset: str | None = None
    input_shape: tuple[int, int, int] = (3, 192, 192)
    input_normalisation: str = "divide_by_255"
    arch_options: dict[str, Any] = field(default_factory=dict)
    optical_params: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    software_version: str = __version__

    def __post_init__(self) -> None:
        if self.architecture not in ARCHITECTURE_NAMES:
            allowed = ", ".join(map(repr, ARCHITECTURE_NAMES))
            raise ValueError(f"unknown architecture {self.architecture!r}; allowed: {allowed}")
        if self.kind not in DATASET_KINDS:
            allowed = ", ".join(map(repr, DATASET_KINDS))
            raise ValueError(f"unknown dataset kind {self.kind!r}; allowed: {allowed}")
        n = self.n_modes
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n_modes must be an integer >= 2, got {n!r}")
        if n > LIMITS["n_modes"]:
            raise ValueError(f"n_modes = {n} exceeds the limit of {LIMITS['n_modes']} modes")
        object.__setattr__(self, "n_modes", int(n))
        outputs = tuple(self.outputs)
        if (
            not outputs
            or len(set(outputs)) != len(outputs)
            or any(o not in OUTPUT_PATHS for o in outputs)
            or list(outputs) != sorted(outputs, key=OUTPUT_PATHS.index)
        ):
            raise ValueError(
                f"outputs must be ('exc', 'det'), ('det',) or ('exc',), got {self.outputs!r}"
            )
        object.__setattr__(self, "outputs", outputs)
        if self.preset is not None:
            if self.preset not in PRESETS:
                allowed = ", ".join(map(repr, PRESETS))
                raise ValueError(f"unknown preset {self.preset!r}; allowed: {allowed}")
            p = PRESETS[self.preset]
            if (p.kind, p.outputs) != (self.kind, outputs):
                raise ValueError(
                    f"preset {self.preset!r} is kind {p.kind!r} with outputs {p.outputs}, "
                    f"not kind {self.kind!r} with outputs {outputs}"
                )
        object.__setattr__(self, "input_shape", _check_input_shape(self.input_shape))
        if self.input_normalisation not in INPUT_NORMALISATIONS:
            raise ValueError(
                f"unknown input normalisation {self.input_normalisation!r}; "
                f"allowed: {', '.join(INPUT_NORMALISATIONS)}"
            )
        for name in ("arch_options", "optical_params", "training", "metrics"):
            value = getattr(self, name)
            if not isinstance(value, dict):
                raise ValueError(f"ModelSpec.{name} must be a dict, got {type(value).__name__}")
            try:
                json.dumps(value, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"ModelSpec.{name} is not plain JSON data: {exc}") from None
        _check_arch_sizes(self.arch_options)

    @property
    def n_outputs(self) -> int:
        """Size of the network output, ``len(outputs) * n_modes``."""
        return len(self.outputs) * self.n_modes

    def with_(self, **changes: Any) -> ModelSpec:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict, with a format tag and version."""
        d = asdict(self)
        d["outputs"] = list(self.outputs)
        d["input_shape"] = list(self.input_shape)
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **d}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelSpec:
        """Inverse of :meth:`to_dict`; refuses other formats, newer versions and unknown keys."""
        if not isinstance(d, dict):
            raise ValueError("model metadata must be a JSON object")
        d = dict(d)
        fmt, version = d.pop("format", None), d.pop("format_version", None)
        d.pop("weights_sha256", None)
        if fmt != FORMAT_NAME:
            raise ValueError(f"not napari-reflao model metadata (format {fmt!r})")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise ValueError(
                f"model format version {version!r} is newer than this napari-reflao "
                f"understands ({FORMAT_VERSION}); update napari-reflao"
            )
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown keys in model metadata: {', '.join(unknown)}")
        for key in ("outputs", "input_shape"):
            if key in d and isinstance(d[key], list):
                d[key] = tuple(d[key])
        try:
            return cls(**d)
        except TypeError as exc:  # a missing required key
            raise ValueError(f"incomplete model metadata: {exc}") from None


def spec_for_preset(
    preset: str,
    n_modes: int = 28,
    architecture: str = "paper",
    input_shape: Sequence[int] = (3, 192, 192),
    **changes: Any,
) -> ModelSpec:
    """The :class:`ModelSpec` of a paper network (``"network1"``, ``"network2"``, ``"network3"``).

    Parameters
    ----------
    preset
        A key of :data:`PRESETS`.
    n_modes
        ``J``, modes per output path.
    architecture
        One of :data:`ARCHITECTURE_NAMES`.
    input_shape
        ``(P, M, M)``: camera planes and image size in pixels.
    **changes
        Other :class:`ModelSpec` fields (``arch_options``, ``optical_params``...).
    """
    if preset not in PRESETS:
        allowed = ", ".join(map(repr, PRESETS))
        raise ValueError(f"unknown preset {preset!r}; allowed: {allowed}")
    p = PRESETS[preset]
    return ModelSpec(
        architecture=architecture,
        kind=p.kind,
        n_modes=n_modes,
        outputs=p.outputs,
        preset=preset,
        input_shape=tuple(input_shape),  # type: ignore[arg-type]
        **changes,
    )
