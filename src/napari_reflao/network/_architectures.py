"""The architectures: focus stack (3 camera planes) -> Zernike coefficients (radians).

Selectable by name (:data:`ARCHITECTURES`):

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

Both take normalised stacks ``(B, P, M, M)`` (floats in ``[0, 1]``) and output
``len(outputs) * J`` values in radians.
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import nn

from napari_reflao.network.spec import _check_input_shape

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from napari_reflao.network.spec import ModelSpec

__all__ = [
    "ARCHITECTURES",
    "PaperCNN",
    "ResNet",
    "UncertaintyHead",
    "attach_uncertainty",
    "build_from_spec",
    "build_model",
    "count_parameters",
    "penultimate_features",
    "uncertainty_head",
]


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
    (see :func:`~napari_reflao.network.normalise_input`).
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
"""Architecture name -> module class ``(n_outputs, input_shape, **options)``; the names are
:data:`~napari_reflao.network.spec.ARCHITECTURE_NAMES` (a test keeps the two in step)."""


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


def build_from_spec(spec: ModelSpec) -> nn.Module:
    """A freshly initialised network for ``spec`` (float32, CPU)."""
    return build_model(spec.architecture, spec.n_outputs, spec.input_shape, **spec.arch_options)


def _unwrap(model: nn.Module) -> nn.Module:
    """The plain module inside DistributedDataParallel / DataParallel."""
    inner = getattr(model, "module", None)
    return inner if isinstance(inner, nn.Module) else model


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def penultimate_features(model: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The features entering the output layer, and the output: ``(B, F)``, ``(B, n_outputs)``.

    Both architectures end in ``head = Sequential(..., Linear)``; the features are what the
    last linear layer sees (the paper CNN's 3072 sigmoid activations, the ResNet's pooled map).
    The output is computed from them with the same operations as ``model(x)``.
    """
    model = _unwrap(model)
    head = getattr(model, "head", None)
    if not (isinstance(head, nn.Sequential) and isinstance(head[-1], nn.Linear)):
        raise ValueError(f"{type(model).__name__} has no head ending in a linear output layer")
    h = cast("nn.Module", model.features)(x)
    for layer in list(head)[:-1]:
        h = layer(h)
    h = torch.flatten(h, 1)
    return h, head[-1](h)


class UncertaintyHead(nn.Module):
    """Per-output log-variance of a frozen network's prediction (a post-hoc variance head).

    Input: the network's penultimate features (:func:`penultimate_features`), standardised by
    stored statistics, and its outputs (their sign and size: a strong aberration is predicted
    less well). Output: ``log sigma^2`` per output (radians^2), clamped to a sane range; the
    standard deviation is ``sigma_scale * exp(log_var / 2)`` (:meth:`sigma`), ``sigma_scale`` a
    temperature per output fitted on a held-out calibration split.

    Parameters
    ----------
    n_features
        ``F``, width of the penultimate features.
    n_outputs
        Outputs of the network (``len(outputs) * J``).
    hidden
        Width of the two hidden layers.
    dropout
        Dropout after the first hidden layer (training only).
    """

    LOG_VAR_RANGE = (-16.0, 8.0)  # sigma from 3e-4 to 55 rad
    feature_mean: torch.Tensor  # buffers (register_buffer)
    feature_std: torch.Tensor
    sigma_scale: torch.Tensor

    def __init__(
        self, n_features: int, n_outputs: int, *, hidden: int = 256, dropout: float = 0.1
    ) -> None:
        super().__init__()
        for name, v in (("n_features", n_features), ("n_outputs", n_outputs), ("hidden", hidden)):
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        self.n_features, self.n_outputs, self.hidden = n_features, n_outputs, hidden
        self.register_buffer("feature_mean", torch.zeros(n_features))
        self.register_buffer("feature_std", torch.ones(n_features))
        self.register_buffer("sigma_scale", torch.ones(n_outputs))
        self.net = nn.Sequential(
            nn.Linear(n_features + 2 * n_outputs, hidden),
            nn.SiLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, n_outputs),
        )

    def forward(self, features: torch.Tensor, outputs: torch.Tensor) -> torch.Tensor:
        """``log sigma^2`` ``(B, n_outputs)`` from features ``(B, F)`` and outputs ``(B, n)``."""
        f = (features.float() - self.feature_mean) / self.feature_std
        y = outputs.float()
        z = self.net(torch.cat([f, y, y.abs()], dim=1))
        lo, hi = self.LOG_VAR_RANGE
        return torch.clamp(z, lo, hi)

    def sigma(self, log_var: torch.Tensor) -> torch.Tensor:
        """Calibrated standard deviation (radians) from :meth:`forward`'s log-variance."""
        return self.sigma_scale * torch.exp(0.5 * log_var)


# heads attached to networks, outside the network's own state_dict (a mean network saved or
# fine-tuned again keeps exactly its own tensors)
_HEADS: weakref.WeakKeyDictionary[nn.Module, UncertaintyHead] = weakref.WeakKeyDictionary()


def attach_uncertainty(model: nn.Module, head: UncertaintyHead | None) -> None:
    """Attach (``None``: detach) a variance head to ``model``; :func:`predict` then uses it."""
    model = _unwrap(model)
    if head is None:
        _HEADS.pop(model, None)
        return
    if not isinstance(head, UncertaintyHead):
        raise TypeError(f"head must be an UncertaintyHead, got {type(head).__name__}")
    _HEADS[model] = head


def uncertainty_head(model: nn.Module) -> UncertaintyHead | None:
    """The variance head attached to ``model``, or ``None``."""
    return _HEADS.get(_unwrap(model))
