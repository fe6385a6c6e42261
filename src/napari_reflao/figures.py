"""Matplotlib figures for reports, the demo and the command line (Agg, files only, Qt-free).

- :func:`focus_stack_figure` -- a focus stack with the pupil phases that produced it
  (``reflao stack``).
- :func:`histogram_figure` -- a network's error histograms against random pairing
  (``reflao evaluate``).
- :func:`matrix_figure` -- a correspondence matrix (``reflao calibrate matrix``).
- :func:`demo_figure` -- the demo's before / after panel (``reflao demo``).

:func:`histogram_figure` uses matplotlib's object API with the Agg canvas (no pyplot, no global
backend change: safe inside napari) and returns the figure; the others write a file through
pyplot on the Agg backend, unless a backend was chosen before.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pathlib import Path

    from matplotlib.figure import Figure

    from napari_reflao.evaluation import EvaluationReport
    from napari_reflao.optics import ForwardModel, Sample

__all__ = ["demo_figure", "focus_stack_figure", "histogram_figure", "matrix_figure"]


def _pyplot() -> Any:
    """Matplotlib's pyplot on the Agg backend, unless a backend was chosen before."""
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


def histogram_figure(
    report: EvaluationReport,
    path: str | os.PathLike[str] | None = None,
    *,
    bins: int = 50,
    title: str | None = None,
) -> Figure:
    """The paper's error histograms: per-sample MAE vs random pairing, one panel per path.

    Parameters
    ----------
    report
        From :func:`~napari_reflao.evaluation.evaluate_predictions` /
        :func:`~napari_reflao.evaluation.evaluate_model`.
    path
        Where to save the figure (PNG, PDF, SVG... by extension); ``None``: not saved.
    bins
        Histogram bins (shared by both histograms of a panel).
    title
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = report.paths()
    fig = Figure(figsize=(4.2 * len(panels), 3.4), layout="constrained")
    FigureCanvasAgg(fig)
    names = {"exc": "excitation", "det": "detection"}
    for k, p in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        finite = p.random_pairing_mae[np.isfinite(p.random_pairing_mae)]
        hi = max(float(p.mae.max()), float(finite.max()) if finite.size else 0.0, 1e-6)
        edges = np.linspace(0.0, hi * 1.02, bins + 1).tolist()
        if finite.size:
            ax.hist(finite, bins=edges, color="0.6", alpha=0.8, label="random pairing")
        ax.hist(p.mae, bins=edges, color="C0", alpha=0.6, label="prediction")
        ax.axvline(float(np.median(p.mae)), color="C0", lw=1, ls="--")
        ax.set_xlabel("MAE per sample (rad)")
        ax.set_ylabel("samples")
        ax.set_title(f"{names[p.path]}: median {np.median(p.mae):.3f} rad")
        ax.legend(frameon=False, fontsize="small")
    fig.suptitle(title or f"{report.n_samples} held-out samples, Z2..Z{report.n_modes}")
    if path is not None:
        fig.savefig(os.fspath(path), dpi=120)
    return fig


def matrix_figure(matrix: np.ndarray, path: str | Path, title: str = "") -> None:
    """Write a heatmap of a correspondence matrix (PNG), modes Z2..ZJ.

    Parameters
    ----------
    matrix
        ``(J, J)`` correspondence matrix ``d = M e`` (radians per radian).
    path
        Output PNG path.
    title
        Figure title (default "excitation -> detection correspondence").
    """
    plt = _pyplot()
    m = np.asarray(matrix)[1:, 1:]
    j = m.shape[0] + 1
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(m, cmap="RdBu_r", vmin=-1.2, vmax=1.2,
                   extent=(1.5, j + 0.5, j + 0.5, 1.5))
    ax.set_xlabel("excitation mode (Noll j)")
    ax.set_ylabel("detection mode (Noll j)")
    ax.set_title(title or "excitation -> detection correspondence")
    fig.colorbar(im, ax=ax, label="d_i / e_j")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def demo_figure(
    path: str | Path,
    model: ForwardModel,
    sample: Sample,
    layer_rad: np.ndarray,
    correction_rad: np.ndarray,
    strehl: tuple[float, float],
    two_photon: tuple[float, float],
    summary: str = "",
) -> None:
    """Write the demo's before / after figure (PNG).

    Top: the excitation focus at the sample before and after the correction, and a line
    profile through both; bottom: two-photon images of twelve beads before and after, and the
    sample's excitation aberration against the estimate (the negated correction).

    Every image has a colour bar and its peak value in its title. The two focus images each
    have their own scale (the "before" focus is too faint to see on the "after" one's); the two
    bead images share one, so that their brightness compares honestly, and the titles say so.

    Parameters
    ----------
    path
        Output PNG path.
    model, sample
        The bench's true optics and sample (:class:`~napari_reflao.truth.BenchTruth`).
    layer_rad
        The sample's aberration, ``(28,)`` Zernike coefficients (radians).
    correction_rad
        The excitation correction displayed, ``(28,)`` radians.
    strehl, two_photon
        (before, after) Strehl ratios and two-photon signals, for the titles.
    summary
        The figure's headline: the method and every frame the instrument took (camera and
        two-photon frames, rig time); empty for none.
    """
    plt = _pyplot()
    from napari_reflao.optics.metrics import bead_image, excitation_psf

    s0, s1 = strehl
    t0, t1 = two_photon
    u = model.camera_coords
    u = u[np.abs(u) <= 6]
    lam = model.params.lambda_over_na_um
    psf0 = excitation_psf(model, np.zeros(28), sample, coords=u)
    psf1 = excitation_psf(model, correction_rad, sample, coords=u)
    rng = np.random.default_rng(1)
    beads = rng.uniform(-10, 10, (12, 2))
    img0 = bead_image(model, np.zeros(28), beads, 24.0, 0.25, sample)
    img1 = bead_image(model, correction_rad, beads, 24.0, 0.25, sample)
    vmax = max(img0.max(), img1.max(), 1e-9)
    fig, ax = plt.subplots(2, 3, figsize=(13.5, 8.2))
    ext = (u[0] * lam, u[-1] * lam, u[-1] * lam, u[0] * lam)
    focus_label = "I / I_diffraction-limited"
    for a, psf, title in ((ax[0, 0], psf0, f"focus at the sample, before: Strehl {s0:.2f}"),
                          (ax[0, 1], psf1, f"after correction: Strehl {s1:.2f}")):
        im = a.imshow(psf, cmap="magma", extent=ext, vmin=0, vmax=max(psf.max(), 1e-9))
        a.set_title(f"{title}\nown scale (not shared), peak {psf.max():.2f}", fontsize=10)
        fig.colorbar(im, ax=a, fraction=0.046, pad=0.03, label=focus_label)
    mid = len(u) // 2
    ax[0, 2].plot(u * lam, psf0[mid], label="before")
    ax[0, 2].plot(u * lam, psf1[mid], label="after")
    ax[0, 2].set_xlabel("x (um)")
    ax[0, 2].set_ylabel(focus_label)
    ax[0, 2].legend()
    ax[0, 2].set_title("line profile through the focus")
    e = 12.0
    for a, img, title, other in (
        (ax[1, 0], img0, f"two-photon beads, before: signal {t0:.2f}", "after"),
        (ax[1, 1], img1, f"after: signal {t1:.2f}, gain {t1 / max(t0, 1e-12):.1f}x", "before"),
    ):
        im = a.imshow(img, cmap="gray", vmin=0, vmax=vmax, extent=(-e, e, e, -e))
        a.set_title(f"{title}\nscale shared with '{other}', peak {img.max():.2f}", fontsize=10)
        fig.colorbar(im, ax=a, fraction=0.046, pad=0.03, label="signal / unaberrated bead peak")
    j = np.arange(2, 29)
    ax[1, 2].bar(j - 0.2, layer_rad[1:], width=0.4, label="sample (layer)")
    ax[1, 2].bar(j + 0.2, -correction_rad[1:], width=0.4, label="estimated (-correction)")
    ax[1, 2].set_xlabel("Noll index j")
    ax[1, 2].set_ylabel("rad")
    ax[1, 2].legend()
    ax[1, 2].set_title("excitation aberration")
    for a in (ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1]):
        a.set_xlabel("x (um)")
    if summary:
        fig.suptitle(summary, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
