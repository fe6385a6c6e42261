"""Matplotlib figures for reports and the command line (Agg backend, files only, no GUI)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pathlib import Path

__all__ = ["focus_stack_figure"]


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def focus_stack_figure(
    stack: np.ndarray,
    phases_rad: dict[str, np.ndarray],
    path: str | Path,
    *,
    title: str = "",
    plane_labels: tuple[str, ...] = ("before focus", "at focus", "behind focus"),
    focus_intensity: np.ndarray | None = None,
) -> None:
    """Write a PNG of a focus stack with the pupil phases that produced it.

    Parameters
    ----------
    stack
        Camera images ``(P, M, M)`` (uint8 counts).
    phases_rad
        Named pupil phase maps ``(N, N)`` in radians (e.g. the layer phase, SLM halves), shown
        wrapped to ``[-pi, pi)`` with a cyclic colormap.
    path
        Output PNG path.
    title
        Figure title.
    plane_labels
        One label per camera plane.
    focus_intensity
        Optional excitation intensity at the sample (normalised; shown with its own colour bar).
    """
    plt = _pyplot()
    n_top = stack.shape[0]
    n_bottom = len(phases_rad) + (focus_intensity is not None)
    cols = max(n_top, n_bottom)
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 6.6), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for k in range(n_top):
        ax = axes[0, k]
        im = ax.imshow(stack[k], cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"camera {k + 1}: {plane_labels[k] if k < len(plane_labels) else ''}")
        fig.colorbar(im, ax=ax, fraction=0.046, label="counts")
    k = 0
    for name, phi in phases_rad.items():
        ax = axes[1, k]
        wrapped = np.angle(np.exp(1j * np.asarray(phi)))
        mask = np.asarray(phi) != 0
        im = ax.imshow(np.where(mask, wrapped, np.nan), cmap="twilight", vmin=-np.pi, vmax=np.pi)
        ax.set_title(name)
        fig.colorbar(im, ax=ax, fraction=0.046, label="phase (rad)")
        k += 1
    if focus_intensity is not None:
        ax = axes[1, k]
        im = ax.imshow(focus_intensity, cmap="magma")
        ax.set_title("excitation focus at the sample")
        fig.colorbar(im, ax=ax, fraction=0.046, label="I / I_diffraction-limited")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
