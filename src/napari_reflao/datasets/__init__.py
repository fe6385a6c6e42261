"""Training data: random modulation recipes (and, later, dataset generation and storage).

Import from here, not from the underscore modules.
"""

from napari_reflao.datasets._recipes import (
    DATASET_KINDS,
    draw_modulation,
    draw_modulations,
    recipe_coefficients,
    recipe_rms,
)

__all__ = [
    "DATASET_KINDS",
    "draw_modulation",
    "draw_modulations",
    "recipe_coefficients",
    "recipe_rms",
]
