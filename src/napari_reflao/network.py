"""The networks: focus stack (3 camera planes, 8-bit) -> Zernike coefficients (radians).

Architectures (selectable by name, :data:`ARCHITECTURES`):

``"paper"``
    The CNN of the paper's Methods, layer by layer (:class:`PaperCNN`): conv 64 11x11 stride 4
    + batch norm + ReLU; conv 64 5x5 stride 2 + batch norm + ReLU; conv 128 3x3 + ReLU + 2x2
    max pool; conv 192 3x3 + ReLU + 2x2 max pool; dense 3072 with sigmoid and 0.3 dropout;
    linear output. The paper does not state the padding; the default ``padding="valid"`` (no
    padding, Keras' default) maps 192 x 192 to 46, 21, 19 -> 9, 7 -> 3, i.e. 192 x 3 x 3 =
    1728 features into the dense layer. ``padding="same"`` (zero padding ``k // 2``) maps
    192 -> 48, 24, 24 -> 12, 12 -> 6 (6912 features) and also works for small test inputs
    (valid padding needs at least 99 x 99 pixels).
``"resnet"``
    A stronger, deeper alternative (:class:`ResNet`, residual basic blocks as in ResNet-18,
    the kind of architecture the paper's Discussion suggests). Its head keeps a coarse spatial
    map (adaptive average pooling to ``head_pool x head_pool``) instead of a global average,
    because where light lands on the cameras (tip, tilt, coma) is information.

Presets (:data:`PRESETS`) tie an architecture's output to a dataset kind, as in the paper:
``network1`` (independent excitation and detection, outputs exc + det), ``network2``
(coupled, exc + det) and ``network3`` (detection only, e.g. guide stars; outputs det).

Input: ``(B, P, M, M)`` uint8 stacks (``P = 3`` planes, ``M = 192`` on the rig), divided by 255.
Output: ``len(outputs) * J`` values, the concatenation ``(exc Z1..ZJ, det Z1..ZJ)`` (or
``det Z1..ZJ``) in radians. The piston columns are part of the output, as in the paper, but
carry no information; :func:`predict` sets them to 0.

Model files (DESIGN §5): a directory with ``model.safetensors`` (the weights; the metadata is
also embedded in its header, so the file alone is self-describing) and ``model.json``
(:class:`ModelSpec` plus the SHA-256 of the weights file). :func:`load_model` never unpickles:
it reads safetensors only, checks the hash, and validates the architecture, ``J``, kind and
input shape against the metadata and the tensor shapes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from napari_reflao import __version__
from napari_reflao.datasets import DATASET_KINDS

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping, Sequence

__all__ = [
    "ARCHITECTURES",
    "FORMAT_VERSION",
    "INPUT_NORMALISATIONS",
    "PRESETS",
    "SHIPPED_MODELS",
    "ModelFileError",
    "ModelSpec",
    "PaperCNN",
    "Preset",
    "ResNet",
    "build_from_spec",
    "build_model",
    "count_parameters",
    "load_model",
    "normalise_input",
    "predict",
    "resolve_model_path",
    "save_model",
    "spec_for_preset",
    "split_outputs",
]

FORMAT_NAME = "napari-reflao-model"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
METADATA_FILE = "model.json"
_HEADER_KEY = "napari_reflao.model"  # safetensors header metadata entry holding the spec JSON

INPUT_NORMALISATIONS: tuple[str, ...] = ("divide_by_255",)
"""Supported input normalisations; ``"divide_by_255"``: ``x = uint8 / 255`` in ``[0, 1]``."""

OUTPUT_PATHS: tuple[str, ...] = ("exc", "det")

SHIPPED_MODELS: tuple[str, ...] = ("network2", "network3")
"""Names of the models shipped with the package, under ``napari_reflao/models/<name>/``."""


class ModelFileError(ValueError):
    """A model file is missing, truncated, tampered with, or does not match what was asked for."""


# ----------------------------------------------------------------------------- architectures
def _conv_out(size: int, kernel: int, stride: int, pad: int) -> int:
    return (size + 2 * pad - kernel) // stride + 1


class PaperCNN(nn.Module):
    """The paper's CNN (Methods, "Data processing and neural network approach").

    Parameters
    ----------
    n_outputs
        Size of the linear output layer (``J`` for detection only, ``2J`` for exc + det).
    input_shape
        ``(P, M, M)``: camera planes and image size (the paper: ``(3, 192, 192)``).
    padding
        ``"valid"`` (no padding; default, Keras' default) or ``"same"`` (``k // 2`` zeros).
    dense
        Width of the hidden dense layer (the paper: 3072).
    dropout
        Dropout probability after the dense layer (the paper: 0.3).

    Notes
    -----
    Layer sequence: ``Conv(64, 11, s4) BN ReLU | Conv(64, 5, s2) BN ReLU | Conv(128, 3) ReLU
    MaxPool(2) | Conv(192, 3) ReLU MaxPool(2) | Flatten | Linear(3072) Sigmoid Dropout(0.3) |
    Linear(n_outputs)``. The input is expected as floats in ``[0, 1]``
    (see :func:`normalise_input`).
    """

    def __init__(
        self,
        n_outputs: int,
        input_shape: Sequence[int] = (3, 192, 192),
        *,
        padding: str = "valid",
        dense: int = 3072,
        dropout: float = 0.3,
    ) -> None:
        super().__init__()
        if padding not in ("valid", "same"):
            raise ValueError(f"padding must be 'valid' or 'same', got {padding!r}")
        planes, height, width = _check_input_shape(input_shape)
        self.padding = padding

        def pad(k: int) -> int:
            return k // 2 if padding == "same" else 0

        self.features = nn.Sequential(
            nn.Conv2d(planes, 64, 11, stride=4, padding=pad(11)),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, 5, stride=2, padding=pad(5)),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 128, 3, padding=pad(3)),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(128, 192, 3, padding=pad(3)),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
        )
        sizes = []
        for h in (height, width):
            h = _conv_out(h, 11, 4, pad(11))
            h = _conv_out(h, 5, 2, pad(5))
            h = _conv_out(h, 3, 1, pad(3)) // 2
            h = _conv_out(h, 3, 1, pad(3)) // 2
            sizes.append(h)
        if min(sizes) < 1:
            raise ValueError(
                f"input {height}x{width} is too small for the paper CNN with padding={padding!r} "
                "(valid padding needs at least 99x99 pixels); use padding='same' or larger images"
            )
        self.feature_shape = (192, sizes[0], sizes[1])
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(192 * sizes[0] * sizes[1], dense),
            nn.Sigmoid(),
            nn.Dropout(dropout),
            nn.Linear(dense, n_outputs),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Coefficients ``(B, n_outputs)`` (radians) from normalised stacks ``(B, P, M, M)``."""
        y: torch.Tensor = self.head(self.features(x))
        return y


class _BasicBlock(nn.Module):
    """Two 3x3 conv + BN layers with an identity (or 1x1 projection) shortcut."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        out: torch.Tensor = self.relu(y + self.shortcut(x))
        return out


class ResNet(nn.Module):
    """A small residual network (ResNet-18 layout by default).

    Parameters
    ----------
    n_outputs
        Size of the linear output layer.
    input_shape
        ``(P, M, M)``.
    width
        Channels of the first stage; stage ``k`` has ``width * 2^k``.
    blocks
        Basic blocks per stage (default ``(2, 2, 2, 2)``: ResNet-18).
    head_pool
        Side of the adaptive average pool before the output layer (keeps coarse position).
    dropout
        Dropout probability before the output layer.

    Notes
    -----
    Stem: conv 7x7 stride 2 + BN + ReLU + 3x3 max pool stride 2 (192 -> 48); each later stage
    halves the image: 48, 24, 12, 6 for 192 x 192 inputs.
    """

    def __init__(
        self,
        n_outputs: int,
        input_shape: Sequence[int] = (3, 192, 192),
        *,
        width: int = 32,
        blocks: Sequence[int] = (2, 2, 2, 2),
        head_pool: int = 3,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        planes, _, _ = _check_input_shape(input_shape)
        if not (isinstance(width, int) and width >= 1):
            raise ValueError(f"width must be an integer >= 1, got {width!r}")
        blocks = tuple(int(b) for b in blocks)
        if not blocks or min(blocks) < 1:
            raise ValueError(f"blocks must be a non-empty list of integers >= 1, got {blocks!r}")
        if not (isinstance(head_pool, int) and head_pool >= 1):
            raise ValueError(f"head_pool must be an integer >= 1, got {head_pool!r}")
        layers: list[nn.Module] = [
            nn.Conv2d(planes, width, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        ]
        cin = width
        for k, n in enumerate(blocks):
            cout = width * 2**k
            for i in range(n):
                layers.append(_BasicBlock(cin, cout, 2 if (i == 0 and k > 0) else 1))
                cin = cout
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(
            nn.AdaptiveAvgPool2d(head_pool),
            nn.Flatten(),
            nn.Dropout(dropout),
            nn.Linear(cin * head_pool * head_pool, n_outputs),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Coefficients ``(B, n_outputs)`` (radians) from normalised stacks ``(B, P, M, M)``."""
        y: torch.Tensor = self.head(self.features(x))
        return y


ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {"paper": PaperCNN, "resnet": ResNet}
"""Architecture name -> module class ``(n_outputs, input_shape, **options)``."""


def _check_input_shape(shape: Sequence[int]) -> tuple[int, int, int]:
    try:
        t = tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"input_shape must be (planes, height, width), got {shape!r}") from None
    if len(t) != 3 or min(t) < 1 or any(int(s) != s for s in shape):
        raise ValueError(f"input_shape must be three positive integers (P, M, M), got {shape!r}")
    return t[0], t[1], t[2]


def build_model(
    architecture: str,
    n_outputs: int,
    input_shape: Sequence[int] = (3, 192, 192),
    **options: Any,
) -> nn.Module:
    """A freshly initialised network by architecture name.

    Parameters
    ----------
    architecture
        A key of :data:`ARCHITECTURES` (``"paper"`` or ``"resnet"``).
    n_outputs
        Number of outputs (``len(outputs) * J``).
    input_shape
        ``(P, M, M)`` of the input stacks.
    **options
        Architecture options (e.g. ``padding="same"`` for the paper CNN, ``width=16`` for
        the ResNet).

    Returns
    -------
    torch.nn.Module
        In float32 on the CPU, in training mode.
    """
    if architecture not in ARCHITECTURES:
        allowed = ", ".join(map(repr, ARCHITECTURES))
        raise ValueError(f"unknown architecture {architecture!r}; allowed: {allowed}")
    if not (isinstance(n_outputs, int) and n_outputs >= 1):
        raise ValueError(f"n_outputs must be an integer >= 1, got {n_outputs!r}")
    try:
        return ARCHITECTURES[architecture](n_outputs, tuple(input_shape), **options)
    except TypeError as exc:  # an unknown option name
        raise ValueError(f"bad options for architecture {architecture!r}: {exc}") from None


# ----------------------------------------------------------------------------- presets / spec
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
"""The three networks of the paper."""


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild, check and use a trained network (stored as JSON).

    Attributes
    ----------
    architecture
        Key of :data:`ARCHITECTURES`.
    kind
        Dataset kind it was trained on (:data:`~napari_reflao.datasets.DATASET_KINDS`).
    n_modes
        ``J``: Zernike modes ``Z1..ZJ`` per output path (Noll, RMS-normalised, radians).
    outputs
        Output paths in order: ``("exc", "det")`` or ``("det",)`` (or ``("exc",)``).
    preset
        ``"network1"``, ``"network2"``, ``"network3"`` or ``None``.
    input_shape
        ``(P, M, M)`` of the uint8 input stacks.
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
        if self.architecture not in ARCHITECTURES:
            allowed = ", ".join(map(repr, ARCHITECTURES))
            raise ValueError(f"unknown architecture {self.architecture!r}; allowed: {allowed}")
        if self.kind not in DATASET_KINDS:
            allowed = ", ".join(map(repr, DATASET_KINDS))
            raise ValueError(f"unknown dataset kind {self.kind!r}; allowed: {allowed}")
        n = self.n_modes
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n_modes must be an integer >= 2, got {n!r}")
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
        A key of :data:`ARCHITECTURES`.
    input_shape
        ``(P, M, M)``.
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


def build_from_spec(spec: ModelSpec) -> nn.Module:
    """A freshly initialised network for ``spec`` (float32, CPU)."""
    return build_model(spec.architecture, spec.n_outputs, spec.input_shape, **spec.arch_options)


# ----------------------------------------------------------------------------- model files
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _state_tensors(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}


def _unwrap(model: nn.Module) -> nn.Module:
    """The plain module inside DistributedDataParallel / DataParallel."""
    inner = getattr(model, "module", None)
    return inner if isinstance(inner, nn.Module) else model


def save_model(model: nn.Module, spec: ModelSpec, path: str | os.PathLike[str]) -> Path:
    """Write a model directory: ``model.safetensors`` + ``model.json``.

    Parameters
    ----------
    model
        The network (a DistributedDataParallel wrapper is unwrapped).
    spec
        Its metadata; checked against the module's tensor shapes before anything is written.
    path
        Target directory; created, or replaced as a whole (the new files are written next to
        it first, so a crash never leaves a half-written model).

    Returns
    -------
    pathlib.Path
        The model directory.
    """
    from safetensors.torch import save_file

    model = _unwrap(model)
    tensors = _state_tensors(model)
    _check_tensors(spec, {k: tuple(v.shape) for k, v in tensors.items()}, "the module")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = spec.to_dict()
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        weights = tmp / WEIGHTS_FILE
        save_file(tensors, str(weights), metadata={_HEADER_KEY: json.dumps(meta)})
        meta["weights_sha256"] = _sha256(weights)
        (tmp / METADATA_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n")
        if path.exists():
            if not (path / METADATA_FILE).is_file() and any(path.iterdir()):
                raise ValueError(f"{path} exists and is not a model directory; not replacing it")
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def _check_tensors(spec: ModelSpec, shapes: Mapping[str, tuple[int, ...]], where: str) -> None:
    """Refuse tensors that do not fit the network described by ``spec``."""
    try:
        expected = {k: tuple(v.shape) for k, v in build_from_spec(spec).state_dict().items()}
    except ValueError as exc:
        raise ModelFileError(f"cannot build the network described by the metadata: {exc}") from None
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    if missing or unexpected:
        raise ModelFileError(
            f"the tensors of {where} are not those of architecture {spec.architecture!r} "
            f"(missing: {', '.join(missing[:4]) or 'none'}; "
            f"unexpected: {', '.join(unexpected[:4]) or 'none'})"
        )
    bad = [k for k in expected if expected[k] != tuple(shapes[k])]
    if bad:
        k = bad[0]
        hint = ""
        last = list(expected)[-1]
        if last in bad:
            hint = (
                f"; the output layer has {shapes[last][0]} outputs but the metadata says "
                f"{spec.n_outputs} ({len(spec.outputs)} x J={spec.n_modes})"
            )
        raise ModelFileError(
            f"tensor {k!r} of {where} has shape {tuple(shapes[k])} but architecture "
            f"{spec.architecture!r} with input shape {spec.input_shape} needs {expected[k]}"
            f"{hint}"
        )


def _read_metadata(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ModelFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{path} is not valid JSON (truncated or edited?): {exc}") from None
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path} does not hold a JSON object")
    return meta


def load_model(
    path: str | os.PathLike[str],
    *,
    architecture: str | None = None,
    n_modes: int | None = None,
    kind: str | None = None,
    input_shape: Sequence[int] | None = None,
    device: str | torch.device | None = None,
) -> tuple[nn.Module, ModelSpec]:
    """Load a model directory (or a single ``.safetensors`` file written by :func:`save_model`).

    Parameters
    ----------
    path
        Model directory, a single model ``.safetensors`` file, or a shipped model name
        (:data:`SHIPPED_MODELS`, see :func:`resolve_model_path`).
    architecture, n_modes, kind, input_shape
        What the caller expects; a model that differs is refused with a :class:`ModelFileError`.
    device
        Where to put the module (default CPU).

    Returns
    -------
    (module, spec)
        The network in evaluation mode and its metadata.

    Raises
    ------
    ModelFileError
        Missing, truncated or tampered files (the SHA-256 recorded in ``model.json`` does not
        match), metadata that does not match the tensors, or a model other than expected.
        Nothing is ever unpickled.
    """
    from safetensors import SafetensorError, safe_open

    path = resolve_model_path(path)
    if path.is_dir():
        meta_path, weights = path / METADATA_FILE, path / WEIGHTS_FILE
        if not meta_path.is_file() or not weights.is_file():
            raise ModelFileError(
                f"{path} is not a model directory (needs {METADATA_FILE} and {WEIGHTS_FILE})"
            )
        meta = _read_metadata(meta_path)
        recorded = meta.get("weights_sha256")
        if not isinstance(recorded, str):
            raise ModelFileError(f"{meta_path} has no weights_sha256 entry")
        if _sha256(weights) != recorded:
            raise ModelFileError(
                f"{weights} does not match the SHA-256 recorded in {METADATA_FILE}: the file is "
                "truncated, modified or belongs to another model; refusing to load it"
            )
    elif path.is_file():
        weights, meta = path, {}
    else:
        raise ModelFileError(f"no model at {path}")
    try:
        with safe_open(str(weights), framework="pt") as f:
            header = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
            tensors = {k: f.get_tensor(k) for k in shapes}
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ModelFileError(
            f"{weights} is not a readable safetensors file (truncated or corrupted?): {exc}"
        ) from None
    embedded = header.get(_HEADER_KEY)
    if not meta:
        if embedded is None:
            raise ModelFileError(f"{weights} carries no napari-reflao metadata")
        try:
            meta = json.loads(embedded)
        except json.JSONDecodeError as exc:
            raise ModelFileError(
                f"the metadata embedded in {weights} is corrupted: {exc}"
            ) from None
    try:
        spec = ModelSpec.from_dict(meta)
    except ValueError as exc:
        raise ModelFileError(f"invalid model metadata in {path}: {exc}") from None
    if embedded is not None:
        try:
            inner = ModelSpec.from_dict(json.loads(embedded))
        except (ValueError, json.JSONDecodeError):
            inner = None
        if inner != spec:
            raise ModelFileError(
                f"{METADATA_FILE} and the metadata embedded in {WEIGHTS_FILE} disagree in {path}"
            )
    expect = {"architecture": architecture, "n_modes": n_modes, "kind": kind}
    for name, want in expect.items():
        have = getattr(spec, name)
        if want is not None and want != have:
            raise ModelFileError(f"model {path} has {name}={have!r}, expected {want!r}")
    if input_shape is not None and tuple(int(s) for s in input_shape) != spec.input_shape:
        raise ModelFileError(
            f"model {path} takes input shape {spec.input_shape}, expected {tuple(input_shape)}"
        )
    _check_tensors(spec, shapes, str(weights))
    module = build_from_spec(spec)
    expected = module.state_dict()
    for k, t in tensors.items():
        if t.dtype != expected[k].dtype:
            raise ModelFileError(
                f"tensor {k!r} in {weights} has dtype {t.dtype}, expected {expected[k].dtype}"
            )
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ModelFileError(f"tensor {k!r} in {weights} contains NaN or inf")
    module.load_state_dict(tensors, strict=True)
    module.eval()
    if device is not None:
        module.to(device)
    return module, spec


def resolve_model_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A model path, or the directory of a shipped model (:data:`SHIPPED_MODELS`).

    Parameters
    ----------
    name_or_path
        An existing file or directory, or ``"network2"`` / ``"network3"`` (resolved to
        ``napari_reflao/models/<name>/`` inside the installed package).

    Raises
    ------
    ModelFileError
        A shipped name whose model is not installed.
    """
    p = Path(name_or_path)
    if p.exists() or str(name_or_path) not in SHIPPED_MODELS:
        return p
    name = str(name_or_path)
    shipped = Path(str(resources.files("napari_reflao"))) / "models" / name
    if not (shipped / METADATA_FILE).is_file():
        raise ModelFileError(
            f"the shipped model {name!r} is not installed (expected {shipped}); train one with "
            f"`reflao train --preset {name}` and pass its model directory instead"
        )
    return shipped


# ----------------------------------------------------------------------------- inference
def normalise_input(
    stacks: np.ndarray | torch.Tensor, spec: ModelSpec, device: Any = None
) -> torch.Tensor:
    """uint8 stacks ``(B, P, M, M)`` -> float32 network input on ``device``.

    Parameters
    ----------
    stacks
        8-bit camera stacks (numpy or torch), shape ``(B,) + spec.input_shape``.
    spec
        The model's metadata (input shape and normalisation).
    device
        torch device of the result.
    """
    t = torch.as_tensor(stacks)
    if t.dtype != torch.uint8:
        raise ValueError(
            f"stacks must be uint8 camera images (the network was trained on 8-bit images), "
            f"got dtype {t.dtype}"
        )
    if t.ndim != 4 or tuple(t.shape[1:]) != spec.input_shape:
        raise ValueError(
            f"stacks must have shape (B, {', '.join(map(str, spec.input_shape))}), "
            f"got {tuple(t.shape)}"
        )
    t = t.to(device) if device is not None else t
    return t.to(torch.float32).mul_(1.0 / 255.0)


def split_outputs(y: np.ndarray, spec: ModelSpec) -> dict[str, np.ndarray | None]:
    """Raw outputs ``(B, len(outputs) * J)`` -> ``{"exc", "det"}`` arrays, piston 0 (radians)."""
    j = spec.n_modes
    out: dict[str, np.ndarray | None] = {"exc": None, "det": None}
    for i, name in enumerate(spec.outputs):
        part = np.array(y[:, i * j : (i + 1) * j], dtype=np.float32)
        part[:, 0] = 0.0
        out[name] = part
    return out


def predict(
    model: nn.Module,
    spec: ModelSpec,
    stacks: np.ndarray | torch.Tensor,
    *,
    batch_size: int = 64,
    device: Any = None,
) -> dict[str, np.ndarray | None]:
    """Excitation and detection aberrations predicted from focus stacks (radians).

    Parameters
    ----------
    model, spec
        As returned by :func:`load_model` (the module is switched to evaluation mode).
    stacks
        uint8 stacks ``(B, P, M, M)`` or a single ``(P, M, M)`` stack.
    batch_size
        Stacks per forward pass.
    device
        Where to run (default: the module's device).

    Returns
    -------
    dict
        ``{"exc": (B, J) or None, "det": (B, J) or None}`` float32 Zernike coefficients
        ``Z1..ZJ`` in radians, piston column 0; ``None`` for a path the model does not output.
        A single stack gives ``(1, J)`` arrays.
    """
    model = _unwrap(model)
    if device is None:
        try:
            device = next(model.parameters()).device
        except StopIteration:  # pragma: no cover - every architecture has parameters
            device = torch.device("cpu")
    t = torch.as_tensor(stacks)
    if t.ndim == 3:
        t = t[None]
    if not (isinstance(batch_size, int) and batch_size >= 1):
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    model.eval()
    chunks = []
    with torch.inference_mode():
        for s in range(0, t.shape[0], batch_size):
            x = normalise_input(t[s : s + batch_size], spec, device)
            chunks.append(model(x).float().cpu().numpy())
    y = np.concatenate(chunks) if chunks else np.zeros((0, spec.n_outputs), np.float32)
    return split_outputs(y, spec)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
