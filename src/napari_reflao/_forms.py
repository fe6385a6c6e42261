"""The widgets' parameters, each from the one place a script sets it (Qt-free).

A :class:`Param` takes its default from the dataclass field or function parameter that a script
sets -- ``TrainConfig.epochs``, ``generate_dataset(scale=...)``, ``Corrector.apply(gain=...)`` --
and its limits and help from that field's metadata (``field(default=..., metadata={"min": 1,
"help": ...})``, as :class:`~napari_reflao.training.TrainConfig` declares them). Functions whose
packages declare no limits get theirs from the tables below, next to the call they describe.
The widgets build their magicgui forms from these (``napari_reflao._widgets._form``), and a test
checks that the ``reflao`` command line agrees on every parameter the two share.

Metadata keys: ``min`` / ``max`` (inclusive), ``gt`` / ``lt`` (exclusive), ``help``, ``choices``
(values, or ``(label, value)`` pairs), ``label``. A form adds the widget's own range (``max``
where the API has none), ``step`` and ``off``: the widget value that stands for ``None`` (a
patience of 0 is "no early stopping").
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable

__all__ = [
    "Param",
    "arg_param",
    "calibration_params",
    "centring_params",
    "correction_params",
    "dataset_params",
    "field_param",
    "training_params",
]

_LIMIT_KEYS = ("min", "max", "gt", "lt")
SET_AFTER = ("adaptive_step",)
"""Widget options that are attributes of a magicgui widget, set once it exists."""


@dataclass(frozen=True)
class Param:
    """One parameter of a form: what a script passes, and how a widget shows it.

    Attributes
    ----------
    name
        The keyword a script passes (``epochs``, ``n_samples``).
    annotation
        Its type in the form (``int``, ``float``, ``str``, ``bool``, ``Path``).
    default
        The script's default (``None`` where ``None`` means "off" or "the default").
    label, help
        What the form says (help is the tooltip).
    min, max, gt, lt
        The API's limits: inclusive ``min`` / ``max``, exclusive ``gt`` / ``lt``.
    step
        The widget's step (also the least value above an exclusive ``gt``).
    choices
        Allowed values, or ``(label, value)`` pairs.
    off
        The widget value standing for ``None`` (``0`` for a patience that is off).
    required
        The script must pass it (no default in the API): ``default`` is the form's own.
    widget
        Further magicgui options (``{"mode": "d"}`` for a folder, a widget's own ``max``).
    """

    name: str
    annotation: Any
    default: Any
    label: str = ""
    help: str = ""
    min: float | None = None
    max: float | None = None
    gt: float | None = None
    lt: float | None = None
    step: float | None = None
    choices: tuple[Any, ...] | None = None
    off: Any = None
    required: bool = False
    widget: dict[str, Any] = field(default_factory=dict)

    @property
    def gui_default(self) -> Any:
        """The default as the widget shows it (``off`` for ``None``)."""
        return self.off if self.default is None and self.off is not None else self.default

    @property
    def values(self) -> tuple[Any, ...] | None:
        """The allowed values (the choices without their labels)."""
        if self.choices is None:
            return None
        return tuple(c[1] if isinstance(c, tuple) else c for c in self.choices)

    def to_api(self, value: Any) -> Any:
        """The widget's value as the script's (``None`` for ``off``)."""
        if self.off is not None and value == self.off:
            return None
        return value

    def widget_range(self) -> tuple[float | None, float | None]:
        """``(lowest, highest)`` value the widget offers: the API's limits, or the widget's own.

        An exclusive ``gt`` becomes ``gt + step``; ``off`` (below the API's lowest) is offered too.
        """
        lo = self.widget.get("min", self.min)
        if lo is None and self.gt is not None:
            lo = self.gt + (self.step or 1)
        hi = self.widget.get("max", self.max)
        if hi is None and self.lt is not None:
            hi = self.lt - (self.step or 1)
        if self.off is not None and lo is not None:
            lo = min(lo, self.off)
        return lo, hi

    def accepts(self, value: Any) -> bool:
        """Whether the API's limits and choices allow ``value`` (``None``: where it means off)."""
        if value is None:
            return self.off is not None or self.default is None
        if self.values is not None:
            return value in self.values
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                return False
            return not ((self.min is not None and value < self.min)
                        or (self.max is not None and value > self.max)
                        or (self.gt is not None and value <= self.gt)
                        or (self.lt is not None and value >= self.lt))
        return True

    def options(self) -> dict[str, Any]:
        """The magicgui options of the widget (``param_options`` of a FunctionGui)."""
        opts: dict[str, Any] = {"label": self.label or self.name.replace("_", " ").capitalize()}
        if self.help:
            opts["tooltip"] = self.help
        if self.choices is not None:
            opts["choices"] = [c if isinstance(c, tuple) else (str(c), c) for c in self.choices]
        elif self.annotation in (int, float):
            lo, hi = self.widget_range()
            opts["min"] = lo if lo is not None else -(2**31 - 1)
            opts["max"] = hi if hi is not None else 2**31 - 1
            if self.step is not None:
                opts["step"] = self.step
        opts.update({k: v for k, v in self.widget.items() if k not in ("min", "max", *SET_AFTER)})
        return opts


def _strip_optional(annotation: Any) -> Any:
    """``int`` of ``int | None``; other annotations as they are."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if type(None) in typing.get_args(annotation) and len(args) == 1:
        return args[0]
    return annotation


def field_param(cls: type, name: str, **form: Any) -> Param:
    """The parameter of a dataclass field: its default, type and metadata; ``form`` adds to them."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    if "default" in form:  # a field the form types differently (JSON text for a dict)
        default: Any = form.pop("default")
    elif f.default is not dataclasses.MISSING:
        default = f.default
    else:
        default = f.default_factory()  # type: ignore[operator]  # stub: may be MISSING
    hints = typing.get_type_hints(cls)
    meta = {k: v for k, v in f.metadata.items() if k in (*_LIMIT_KEYS, "help", "choices", "label")}
    if "choices" in meta:
        meta["choices"] = tuple(meta["choices"])
    meta.update(form)
    return Param(name, meta.pop("annotation", _strip_optional(hints[name])), default, **meta)


def arg_param(func: Callable[..., Any], name: str, **spec: Any) -> Param:
    """The parameter ``name`` of a function: its default from the signature, the rest from ``spec``.

    ``spec["default"]`` stands in for a required parameter (:attr:`Param.required`); the type
    is the default's unless
    ``spec["annotation"]`` says otherwise.
    """
    p = inspect.signature(func).parameters[name]
    if p.default is inspect.Parameter.empty:
        default = spec.pop("default")
        spec["required"] = True
    elif "default" in spec:
        raise TypeError(f"{name} has a default in the signature: the form takes that one")
    else:
        default = p.default
    annotation = spec.pop("annotation", type(default) if default is not None else str)
    return Param(name, annotation, default, **spec)


# ----------------------------------------------------------------------------- the forms
def training_params() -> list[Param]:
    """The Training widget's form: :class:`~napari_reflao.training.TrainConfig` fields.

    ``arch_options`` is typed as JSON text; the dataset and the run folder are ``train``'s
    ``data`` and ``out``.
    """
    from napari_reflao.network.spec import ARCHITECTURE_NAMES, PRESETS
    from napari_reflao.training import TrainConfig

    folder = {"mode": "d"}
    return [
        Param("dataset", Path, "", label="Dataset", widget=folder,
              help="dataset store (a .zarr folder; StoreSource)"),
        field_param(TrainConfig, "preset", choices=tuple(PRESETS)),
        field_param(TrainConfig, "architecture", choices=tuple(ARCHITECTURE_NAMES)),
        field_param(TrainConfig, "arch_options", annotation=str, default="", label="Options",
                    help='architecture options as JSON, e.g. {"dense": 512}'),
        field_param(TrainConfig, "epochs", widget={"max": 100_000}),
        field_param(TrainConfig, "batch_size", widget={"max": 4096}),
        field_param(TrainConfig, "lr", label="Learning rate", step=1e-6,
                    widget={"max": 1.0, "adaptive_step": True}),
        field_param(TrainConfig, "patience", off=0, widget={"max": 1000}),
        field_param(TrainConfig, "precision"),
        field_param(TrainConfig, "ema_decay", label="Weight average", off=0.0, step=1e-4,
                    widget={"max": 0.9999}),
        Param("out", Path, "", label="Run folder", widget=folder,
              help="run folder: checkpoint, best model (<run>/model) and history"),
    ]


DATASET_KIND_HELP = {
    "independent": "excitation and detection drawn independently (Network 1)",
    "coupled": "detection = excitation ± 30 % (Network 2, mirror)",
    "detection": "detection only (Network 3, guide stars)",
}


def dataset_params() -> list[Param]:
    """The Dataset widget's form: the keywords of :func:`napari_reflao.datasets.iter_generate`."""
    from napari_reflao.datasets import DATASET_KINDS, DEFAULT_CHUNK_SIZE, iter_generate

    kinds = tuple(DATASET_KINDS)
    return [
        arg_param(iter_generate, "kind", default=kinds[0], choices=kinds,
                  help="; ".join(f"{k}: {DATASET_KIND_HELP.get(k, k)}" for k in kinds)),
        arg_param(iter_generate, "n_samples", default=1000, annotation=int, label="Samples",
                  min=1, widget={"max": 10_000_000}),
        arg_param(iter_generate, "scale", label="Recipe scale", min=0.0, step=0.05,
                  widget={"max": 3.0},
                  help="recipe scale: 1 = the paper's recipe (5.98 rad RMS, needs a 256-pixel "
                       "pupil grid)"),
        arg_param(iter_generate, "seed", min=0, widget={"max": 2**31 - 1},
                  help="dataset seed: sample i depends only on (seed, i)"),
        arg_param(iter_generate, "n_modes", label="Modes J", min=2, widget={"max": 66},
                  help="Zernike modes per path J (Z1..ZJ)"),
        arg_param(iter_generate, "chunk_size", annotation=int, label="Chunk", min=1,
                  off=DEFAULT_CHUNK_SIZE, widget={"max": 100_000},
                  help=f"samples per atomic append (resume granularity; default "
                       f"{DEFAULT_CHUNK_SIZE})"),
        arg_param(iter_generate, "backend", annotation=str, off="direct",
                  choices=(("direct simulation", "direct"), ("microscope (devices)", "devices")),
                  help="direct: the forward model, no devices; microscope: the loaded config"),
        arg_param(iter_generate, "path", default="", annotation=Path, label="Output",
                  widget={"mode": "d"}, help="the zarr store's folder"),
        arg_param(iter_generate, "overwrite", label="overwrite an existing store"),
    ]


METHOD_LABELS = {"auto": "auto: best for this rig", "network": "network alone"}


def correction_params() -> list[Param]:
    """The Correction widget's form: :class:`~napari_reflao.correction.Corrector`'s keywords."""
    from napari_reflao.correction import Corrector
    from napari_reflao.demo import DEMO_METHODS
    from napari_reflao.network.spec import SHIPPED_MODELS

    return [
        arg_param(Corrector.from_model, "model", annotation=str,
                  help="a model folder, or a shipped model name ("
                       + ", ".join(SHIPPED_MODELS) + ")"),
        arg_param(Corrector.__init__, "mode",
                  choices=(("mirror (network 1/2)", "mirror"),
                           ("guide star (network 3)", "guide_star"))),
        arg_param(Corrector.__init__, "mapping", label="Mapping",
                  choices=(("point (identity)", "point"), ("matrix (Calibration)", "matrix"),
                           ("mirror (even modes)", "mirror")),
                  help="guide-star mode: how the detection prediction maps onto the excitation "
                       "path (docs/correction.md)"),
        Param("method", str, "auto",  # `reflao demo --method`'s default (run_demo's: network)
              choices=tuple((METHOD_LABELS.get(m, m), m) for m in DEMO_METHODS),
              help="what Correct runs. auto: the hybrid when the config has a two-photon "
                   "detector, else the network alone. hybrid: on a mirror the network for the "
                   "even modes and a two-photon search of the odd ones; on guide stars the "
                   "network's closed loop watching the two-photon signal (Iterations), then a "
                   "two-photon search of Z4-Z21. network alone: in mirror mode only the even "
                   "modes a stack can see"),
        arg_param(Corrector.apply, "gain", gt=0.0, max=1.5, step=0.05,
                  help="fraction of the prediction applied, in (0, 1.5]"),
        arg_param(Corrector.closed_loop, "max_iterations", label="Iterations", min=1,
                  widget={"max": 100}, help="closed loop: at most this many corrections"),
        Param("watch_signal", bool, False, label="watch the two-photon signal",  # --watch-signal
              help="closed loop: one two-photon frame before the loop and after every update; "
                   "an update that lowers the signal is taken back and ends the loop (needs a "
                   "two-photon detector)"),
        arg_param(Corrector.__init__, "uncertainty_threshold", annotation=float,
                  label="Uncertainty gate", gt=0.0, step=0.1, off=0.0, widget={"max": 100.0},
                  help="with a network that has a variance head (the shipped ones): leave alone "
                       "a mode whose sigma exceeds this times its estimate (default 1); 0: off, "
                       "every mode applied (reflao correct --uncertainty-threshold)"),
        Param("refine", bool, True, label="refine with the forward model",  # --refine
              help="fit the forward model to the stacks already taken, started from the "
                   "network's estimate (no extra frame; about a second a fit): the aberration "
                   "a stack holds, beyond what the network reads (reflao correct --refine; "
                   "docs/correction.md)"),
        arg_param(Corrector.apply, "detection", label="correct detection too",
                  help="Apply: also correct the detection half. The closed loop always corrects "
                       "it in mirror mode with a network that predicts it (network 1/2), so that "
                       "each stack stays like the ones the network was trained on."),
    ]


def centring_params() -> list[Param]:
    """The Calibration widget's centring form: :func:`~napari_reflao.correction.centre_slm_half`."""
    from napari_reflao.correction import centre_slm_half

    return [
        arg_param(centre_slm_half, "half",
                  choices=(("excitation (left)", "exc"), ("detection (right)", "det"))),
        arg_param(centre_slm_half, "search_px", label="Search ± (px)", gt=0.0, step=1.0,
                  widget={"max": 500.0}, help="half-width of the scan"),
        arg_param(centre_slm_half, "steps", label="Steps per line", min=3, step=2,
                  widget={"max": 51}, help="positions per scan line (odd)"),
        arg_param(centre_slm_half, "rounds", min=1, widget={"max": 10}),
        arg_param(centre_slm_half, "amplitude_rad", label="Pattern (rad)", gt=0.0, step=0.1,
                  widget={"max": 50.0}, help="amplitude of the centre-symmetric pattern"),
    ]


def calibration_params() -> list[Param]:
    """The correspondence form: :func:`~napari_reflao.correction.measure_correspondence`."""
    from napari_reflao.correction import measure_correspondence

    return [
        Param("model", str, "network3", label="Network 3",
              help="a detection network (preset network3): model folder or name"),
        arg_param(measure_correspondence, "n_modulations", label="Modulations", min=28,
                  widget={"max": 100_000},
                  help="random excitation modulations (at least J = 28; the paper: 10000)"),
        arg_param(measure_correspondence, "scale", label="Recipe scale", gt=0.0, step=0.01,
                  widget={"max": 3.0}),
        arg_param(measure_correspondence, "seed", min=0, widget={"max": 2**31 - 1}),
    ]
