"""napari-reflao: adaptive optics from reflected light and deep neural networks.

The names a script needs, from one place::

    import napari_reflao as ra

    mic = ra.from_config("mm_config/reflao_sim.cfg")   # the microscope (SLM + 3 cameras)
    corr = ra.Corrector.from_model(mic, "network2")     # estimate -> correct on the SLM
    corr.correct(z_offsets_um=[-2, 0, 2])

Each name is imported on first use (PEP 562), so ``import napari_reflao`` stays cheap and pulls
in neither torch nor Qt; the subpackages (``optics``, ``slm``, ``devices``, ``acquisition``,
``datasets``, ``network``, ``training``, ``evaluation``, ``correction``) hold the rest.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> the package that defines it
_FACE = {
    "ForwardModel": "napari_reflao.optics",
    "OpticalParams": "napari_reflao.optics",
    "Imperfections": "napari_reflao.optics",
    "Sample": "napari_reflao.optics",
    "Microscope": "napari_reflao.acquisition",
    "from_config": "napari_reflao.acquisition",
    "generate_dataset": "napari_reflao.datasets",
    "open_store": "napari_reflao.datasets",
    "TrainConfig": "napari_reflao.training",
    "train": "napari_reflao.training",
    "load_model": "napari_reflao.network",
    "predict": "napari_reflao.network",
    "evaluate_model": "napari_reflao.evaluation",
    "Corrector": "napari_reflao.correction",
    "modal_sensorless": "napari_reflao.correction",
}

__all__ = [
    "Corrector",
    "ForwardModel",
    "Imperfections",
    "Microscope",
    "OpticalParams",
    "Sample",
    "TrainConfig",
    "__version__",
    "evaluate_model",
    "from_config",
    "generate_dataset",
    "load_model",
    "modal_sensorless",
    "open_store",
    "predict",
    "train",
]

if TYPE_CHECKING:
    from napari_reflao.acquisition import Microscope, from_config
    from napari_reflao.correction import Corrector, modal_sensorless
    from napari_reflao.datasets import generate_dataset, open_store
    from napari_reflao.evaluation import evaluate_model
    from napari_reflao.network import load_model, predict
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample
    from napari_reflao.training import TrainConfig, train


def __getattr__(name: str) -> Any:
    module = _FACE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
