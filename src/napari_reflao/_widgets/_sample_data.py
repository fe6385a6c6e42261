"""Sample data for napari's File > Open Sample: simulated focus stacks, straight from the optics.

The paper's planar-sample experiment (as ``reflao stack``): a mirror at focus under an
aberrating layer 0.5 mm above it, one seeded draw of the modulation recipe at ``scale`` 0.25,
the typical rig imperfections and camera noise; and the same rig without the layer. Each is one
image layer holding the ``(3, M, M)`` stack (the slider walks the planes: before, at and behind
focus), as the Correction widget predicts from.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PLANES", "aberrated_focus_stack", "focus_stack_layer", "unaberrated_focus_stack"]

SEED = 0
SCALE = 0.25
LAYER_DISTANCE_UM = 500.0
PLANES = ("before focus", "at focus", "behind focus")


def focus_stack_layer(
    stack: np.ndarray, name: str, meta: dict[str, Any], col: float = 0.0
) -> list[Any]:
    """Napari layer data: one image layer of the ``(3, M, M)`` stack, its corner at ``col``.

    Shown with gamma 0.5 (the defocused planes are dim); the data are the raw counts.
    """
    meta = {**meta, "planes": list(PLANES[: len(stack)])}
    return [(stack, {"name": name, "colormap": "gray", "contrast_limits": (0, 255),
                     "gamma": 0.5, "translate": (0, 0, col), "metadata": meta}, "image")]


def _render(aberrated: bool) -> tuple[np.ndarray, dict[str, Any]]:
    from napari_reflao.datasets import recipe_coefficients
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample

    model = ForwardModel(OpticalParams(), Imperfections.typical(), precision="single")
    meta: dict[str, Any] = {"source": "napari-reflao simulated microscope",
                            "reflector": "mirror at focus", "imperfections": "typical"}
    if aberrated:
        layer = recipe_coefficients(np.random.default_rng(SEED), scale=SCALE)
        sample = Sample(layer_rad=layer, layer_distance_um=LAYER_DISTANCE_UM)
        meta.update(layer_rad=np.asarray(layer).tolist(), layer_distance_um=LAYER_DISTANCE_UM,
                    recipe_scale=SCALE, seed=SEED)
    else:
        sample = Sample()
    zeros = np.zeros(model.n_modes)
    stack = np.asarray(model.to_numpy(model.stacks(zeros, zeros, sample, rng=1)))
    return stack, meta


def aberrated_focus_stack() -> list[Any]:
    """The focus stack of a mirror under an aberrating layer (flat SLM), one layer."""
    stack, meta = _render(True)
    return focus_stack_layer(stack, "aberrated stack", meta)


def unaberrated_focus_stack() -> list[Any]:
    """The focus stack of a mirror at focus, no sample aberration (flat SLM), one layer."""
    stack, meta = _render(False)
    return focus_stack_layer(stack, "unaberrated stack", meta, col=stack.shape[-1] + 8)
