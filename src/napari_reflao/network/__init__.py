"""The networks: focus stack (3 camera planes, 8-bit) -> Zernike coefficients (radians).

Import from here, not from the underscore modules:

- :mod:`~napari_reflao.network.spec` (public, torch-free): the paper's presets
  (:data:`PRESETS`) and the model metadata :class:`ModelSpec`;
- ``_architectures``: :class:`PaperCNN`, :class:`ResNet`, :func:`build_model`;
- ``_files``: model files, :func:`save_model`, :func:`load_model`, the shipped models;
- ``_inference``: :func:`predict` and its input normalisation.

The names from :mod:`~napari_reflao.network.spec` are imported with the package; the others are
imported on first use (PEP 562), so that ``import napari_reflao.network.spec`` (the command
line's presets) does not import torch.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from napari_reflao.network.spec import (
    DEFAULT_MODELS,
    FORMAT_VERSION,
    INPUT_NORMALISATIONS,
    PRESETS,
    SHIPPED_MODELS,
    ModelSpec,
    Preset,
    spec_for_preset,
)

# public name -> the torch-dependent module that defines it
_LAZY = {
    "ARCHITECTURES": "_architectures",
    "PaperCNN": "_architectures",
    "ResNet": "_architectures",
    "build_from_spec": "_architectures",
    "build_model": "_architectures",
    "count_parameters": "_architectures",
    "UncertaintyHead": "_architectures",
    "attach_uncertainty": "_architectures",
    "penultimate_features": "_architectures",
    "uncertainty_head": "_architectures",
    "load_uncertainty": "_files",
    "save_uncertainty": "_files",
    "ModelFileError": "_files",
    "load_model": "_files",
    "resolve_model_path": "_files",
    "save_model": "_files",
    "normalise_input": "_inference",
    "predict": "_inference",
    "split_outputs": "_inference",
}

__all__ = [
    "ARCHITECTURES",
    "DEFAULT_MODELS",
    "FORMAT_VERSION",
    "INPUT_NORMALISATIONS",
    "PRESETS",
    "SHIPPED_MODELS",
    "ModelFileError",
    "ModelSpec",
    "PaperCNN",
    "Preset",
    "ResNet",
    "UncertaintyHead",
    "attach_uncertainty",
    "build_from_spec",
    "build_model",
    "count_parameters",
    "load_model",
    "load_uncertainty",
    "normalise_input",
    "penultimate_features",
    "predict",
    "resolve_model_path",
    "save_model",
    "save_uncertainty",
    "spec_for_preset",
    "split_outputs",
    "uncertainty_head",
]

if TYPE_CHECKING:  # what the lazy names are, for type checkers and editors
    from napari_reflao.network._architectures import (
        ARCHITECTURES,
        PaperCNN,
        ResNet,
        UncertaintyHead,
        attach_uncertainty,
        build_from_spec,
        build_model,
        count_parameters,
        penultimate_features,
        uncertainty_head,
    )
    from napari_reflao.network._files import (
        ModelFileError,
        load_model,
        load_uncertainty,
        resolve_model_path,
        save_model,
        save_uncertainty,
    )
    from napari_reflao.network._inference import normalise_input, predict, split_outputs


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
