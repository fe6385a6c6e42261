"""Sample data for napari's File > Open Sample: simulated focus stacks, straight from the optics.

The paper's planar-sample experiment (as ``reflao stack``): a mirror at focus under an
aberrating layer 0.5 mm above it, one seeded draw of the modulation recipe at ``scale`` 0.25,
the typical rig imperfections and camera noise; and the same rig without the layer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["aberrated_focus_stack", "focus_stack_layers", "unaberrated_focus_stack"]

SEED = 0
SCALE = 0.25
LAYER_DISTANCE_UM = 500.0
_PLANES = ("before focus", "at focus", "behind focus")


def focus_stack_layers(stack: np.ndarray, title: str, meta: dict[str, Any]) -> list[Any]:
    """Napari layer data: one image layer per plane, side by side."""
    m = stack.shape[-1]
    names = _PLANES if len(stack) == 3 else tuple(f"plane {k}" for k in range(len(stack)))
    return [
        (plane, {"name": f"{title}: {name}", "colormap": "gray", "contrast_limits": (0, 255),
                 "translate": (0, k * (m + 8)), "metadata": meta}, "image")
        for k, (name, plane) in enumerate(zip(names, stack, strict=True))
    ]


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
    """The three camera planes of a mirror under an aberrating layer (flat SLM)."""
    stack, meta = _render(True)
    return focus_stack_layers(stack, "aberrated stack", meta)


def unaberrated_focus_stack() -> list[Any]:
    """The three camera planes of a mirror at focus, no sample aberration (flat SLM)."""
    stack, meta = _render(False)
    return focus_stack_layers(stack, "unaberrated stack", meta)
