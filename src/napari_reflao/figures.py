"""Matplotlib figures for reports, the demo and the command line (Agg, files only, Qt-free).

- :func:`focus_stack_figure` -- a focus stack with the pupil phases that produced it
  (``reflao stack``).
- :func:`histogram_figure` -- a network's error histograms against random pairing
  (``reflao evaluate``).
- :func:`matrix_figure` -- a correspondence matrix (``reflao calibrate matrix``).
- :func:`demo_figure` -- the demo's before / after panel (``reflao demo``).
- :func:`reflected_focus_figure` -- focus stacks on a mirror: even modes double, odd modes
  cancel, strong odd modes in a layer near the mirror do not (the paper's Fig. 1c-e;
  ``scripts/paper_figures.sh``).
- :func:`predictions_figure` -- target against predicted phase masks of held-out samples at
  the 10th, 50th and 90th percentile of the MAE, per network (the paper's Fig. 5, top and
  centre; ``scripts/paper_figures.sh``).

:func:`histogram_figure` uses matplotlib's object API with the Agg canvas (no pyplot, no global
backend change: safe inside napari) and returns the figure; the others write a file through
pyplot on the Agg backend, unless a backend was chosen before.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from pathlib import Path

    from matplotlib.figure import Figure

    from napari_reflao.evaluation import EvaluationReport
    from napari_reflao.optics import ForwardModel, Sample

__all__ = [
    "ReflectedFocusCase",
    "demo_figure",
    "focus_stack_figure",
    "histogram_figure",
    "matrix_figure",
    "percentile_samples",
    "predictions_figure",
    "reflected_focus_cases",
    "reflected_focus_figure",
]



def _save(fig: Any, path: Any, *, dpi: int) -> None:
    """Write a figure atomically: a reader sees the old image or the new one, never a torn one.

    The format is the suffix's (PNG by default); the file gets the umask's permissions.
    """
    import io

    from napari_reflao._util import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format=os.fspath(path).rsplit(".", 1)[-1].lower()
                if "." in os.path.basename(os.fspath(path)) else "png", dpi=dpi)
    atomic_write_bytes(os.fspath(path), buf.getvalue())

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
    _save(fig, path, dpi=90)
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
        Figure title (default: the model's preset or kind, the number of samples and, for
        simulated samples, their seed).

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
    info = report.info or {}
    name = info.get("preset") or report.model_kind
    data = info.get("data")
    seed = f", seed {data['seed']}" if isinstance(data, dict) and "seed" in data else ""
    fig.suptitle(title or (f"{name + ': ' if name else ''}{report.n_samples} held-out samples"
                           f"{seed}\nMAE over Z2..Z{report.n_modes}"))
    if path is not None:
        _save(fig, path, dpi=120)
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
    _save(fig, path, dpi=90)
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
    _save(fig, path, dpi=90)
    plt.close(fig)


# ----------------------------------------------------------- the paper's figures (issue 17)


@dataclass(frozen=True)
class ReflectedFocusCase:
    """One column of :func:`reflected_focus_figure`: a focus stack on a mirror.

    Attributes
    ----------
    name
        Short key (``"unaberrated"``, ``"even_both_passes"``...).
    title
        What produced the stack: mode, amplitude (radians) and where it sits.
    stack
        Noise-free camera intensities ``(P, M, M)``, normalised so that the unaberrated
        in-focus peak is 1 (:meth:`~napari_reflao.optics.ForwardModel.intensity_stack`).
    difference
        ``max |I - I_0| / max I_0`` over the stack, ``I_0`` the unaberrated stack
        (dimensionless; 0: indistinguishable from no aberration).
    """

    name: str
    title: str
    stack: np.ndarray
    difference: float


def reflected_focus_cases(
    model: ForwardModel | None = None,
    *,
    even_mode: int = 11,
    even_rad: float = 0.5,
    odd_mode: int = 7,
    odd_rad: float = 0.8,
    layer_weak_rad: float = 0.3,
    layer_strong_rad: float = 4.0,
    layer_distance_um: float = 500.0,
) -> list[ReflectedFocusCase]:
    """Focus stacks on a mirror that show what reflection does to even and odd modes.

    In order: no aberration; an even mode in both passes (the sample's phase on the way down
    and up); the same even mode at twice the amplitude on the detection SLM alone (the stack
    it equals: doubled); an odd mode in both passes (equals no aberration: cancelled); the same
    odd mode on the detection SLM alone (what cancelled); a weak and a strong odd mode in a thin
    layer ``layer_distance_um`` above the mirror (the weak one cancels, the strong one does
    not). The paper's Fig. 1c-e.

    Parameters
    ----------
    model
        The forward model; default the ideal instrument (:meth:`Imperfections.none`) with the
        default :class:`~napari_reflao.optics.OpticalParams` and enough modes for the cases.
    even_mode, odd_mode
        Noll indices of an even-``m`` and an odd-``m`` mode.
    even_rad, odd_rad
        Their amplitudes in the pupil-plane cases (radians, per pass).
    layer_weak_rad, layer_strong_rad
        Amplitudes of ``odd_mode`` in the layer (radians, per pass).
    layer_distance_um
        Distance of the layer from the mirror (micrometres; the paper's 0.5 mm).

    Returns
    -------
    list of ReflectedFocusCase
        The unaberrated case first.
    """
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample, parity

    if parity(even_mode) != 1 or parity(odd_mode) != -1:
        raise ValueError(f"Z{even_mode} must have even m and Z{odd_mode} odd m")
    if model is None:
        model = ForwardModel(OpticalParams(), Imperfections.none(),
                             n_modes=max(even_mode, odd_mode))
    n = model.n_modes
    if max(even_mode, odd_mode) > n:
        raise ValueError(f"the model has {n} modes, the cases need Z{max(even_mode, odd_mode)}")

    def mode(j: int, a: float) -> np.ndarray:
        c = np.zeros(n)
        c[j - 1] = a
        return c

    e, o = mode(even_mode, even_rad), mode(odd_mode, odd_rad)
    mm = f"{layer_distance_um / 1000:g} mm"
    cases = [
        ("unaberrated", "no aberration", None, None, Sample()),
        ("even_both_passes", f"Z{even_mode} {even_rad:g} rad,\nboth passes (sample)",
         None, None, Sample(exc_rad=e, det_rad=e)),
        ("even_doubled_once", f"Z{even_mode} {2 * even_rad:g} rad,\ndetection SLM only",
         None, 2 * e, Sample()),
        ("odd_both_passes", f"Z{odd_mode} {odd_rad:g} rad,\nboth passes (sample)",
         None, None, Sample(exc_rad=o, det_rad=o)),
        ("odd_once", f"Z{odd_mode} {odd_rad:g} rad,\ndetection SLM only", None, o, Sample()),
        ("layer_weak", f"Z{odd_mode} {layer_weak_rad:g} rad in a layer\n{mm} above the mirror",
         None, None, Sample(layer_rad=mode(odd_mode, layer_weak_rad),
                            layer_distance_um=layer_distance_um)),
        ("layer_strong",
         f"Z{odd_mode} {layer_strong_rad:g} rad in a layer\n{mm} above the mirror",
         None, None, Sample(layer_rad=mode(odd_mode, layer_strong_rad),
                            layer_distance_um=layer_distance_um)),
    ]
    out: list[ReflectedFocusCase] = []
    clean: np.ndarray | None = None
    for name, title, exc, det, sample in cases:
        stack = np.asarray(model.intensity_stack(exc, det, sample), dtype=np.float64)
        if clean is None:
            clean = stack
        diff = float(np.abs(stack - clean).max() / clean.max())
        out.append(ReflectedFocusCase(name, title, stack, diff))
    return out


def reflected_focus_figure(
    path: str | os.PathLike[str],
    model: ForwardModel | None = None,
    *,
    half_width_lambda_na: float = 3.0,
    **cases: Any,
) -> list[ReflectedFocusCase]:
    """Write a PNG of focus stacks on a mirror: even modes double, odd modes cancel.

    One column per case of :func:`reflected_focus_cases`, one row per camera plane (defocus
    ``-delta, 0, +delta`` of the return path); each row shares one colour scale (intensity
    relative to the unaberrated in-focus peak), so equal stacks look equal. Each column's
    title gives the mode, its amplitude (radians), and ``max |I - I_0| / max I_0`` against the
    unaberrated stack; the doubled even case also gives its difference to the detection-SLM
    stack it equals.

    Parameters
    ----------
    path
        Output PNG path.
    model
        The forward model (default: see :func:`reflected_focus_cases`).
    half_width_lambda_na
        Half-width of the shown camera field, in units of ``lambda / NA``.
    **cases
        Passed to :func:`reflected_focus_cases` (modes, amplitudes, layer distance).

    Returns
    -------
    list of ReflectedFocusCase
        The stacks drawn (full camera field) and their differences.
    """
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams

    if model is None:
        model = ForwardModel(OpticalParams(), Imperfections.none(), n_modes=28)
    found = reflected_focus_cases(model, **cases)
    by_name = {c.name: c for c in found}
    doubled = float(np.abs(by_name["even_both_passes"].stack
                           - by_name["even_doubled_once"].stack).max())
    plt = _pyplot()
    u = np.asarray(model.camera_coords)
    keep = np.abs(u) <= half_width_lambda_na
    lam = model.params.lambda_over_na_um
    ext = (u[keep][0] * lam, u[keep][-1] * lam, u[keep][-1] * lam, u[keep][0] * lam)
    planes = model.params.defocus_planes_rad
    n_planes, cols = found[0].stack.shape[0], len(found)
    fig, axes = plt.subplots(n_planes, cols, figsize=(2.25 * cols + 1.2, 2.3 * n_planes + 1.3),
                             squeeze=False, layout="constrained")
    for row in range(n_planes):
        crops = [c.stack[row][np.ix_(keep, keep)] for c in found]
        vmax = max(float(c.max()) for c in crops)
        im = None
        for col, (case, crop) in enumerate(zip(found, crops, strict=True)):
            ax = axes[row, col]
            im = ax.imshow(crop, cmap="magma", vmin=0, vmax=vmax, extent=ext,
                           interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                note = f"diff {case.difference:.2g}"
                if case.name == "even_both_passes":
                    note += f"\n(= next column to {doubled:.0e})"
                ax.set_title(f"{case.title}\n{note}", fontsize=8.5)
            if col == 0:
                ax.set_ylabel(f"return defocus\n{planes[row]:+g} rad Z4", fontsize=9)
        fig.colorbar(im, ax=axes[row, :].tolist(), fraction=0.02, pad=0.01,
                     label="I (1: unaberrated\non-axis peak)")
    tick = float(np.floor(ext[1]))
    axes[-1, 0].set_xticks([-tick, 0.0, tick])
    axes[-1, 0].set_xlabel("x (um)")
    fig.suptitle(
        "Focus stacks reflected by a mirror (ideal instrument). diff = max |I - I0| / max I0 "
        "against the unaberrated stack;\neven modes double on reflection, odd modes cancel, a "
        "strong odd mode in a layer near the mirror cancels incompletely", fontsize=10,
    )
    _save(fig, path, dpi=100)
    plt.close(fig)
    return found


def percentile_samples(mae: np.ndarray, percentiles: Sequence[float]) -> list[int]:
    """Indices of the samples whose error ranks at the given percentiles.

    Parameters
    ----------
    mae
        Per-sample errors ``(n,)`` (e.g. radians).
    percentiles
        Percentiles in ``[0, 100]``.

    Returns
    -------
    list of int
        For each percentile ``q``, the sample at rank ``round(q / 100 * (n - 1))`` of the
        errors sorted in increasing order (a real sample, not an interpolated error).
    """
    e = np.asarray(mae, dtype=np.float64)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"mae must be a non-empty 1-D array, got shape {e.shape}")
    order = np.argsort(e, kind="stable")
    out = []
    for q in percentiles:
        if not 0 <= q <= 100:
            raise ValueError(f"percentiles must lie in [0, 100], got {q}")
        out.append(int(order[round(q / 100 * (e.size - 1))]))
    return out


def predictions_figure(
    path: str | os.PathLike[str],
    predictions: Mapping[str, tuple[Mapping[str, np.ndarray | None], np.ndarray]],
    *,
    percentiles: Sequence[float] = (10, 50, 90),
    pupil_size_px: int = 96,
) -> dict[str, dict[str, list[dict[str, float]]]]:
    """Write a PNG of target against predicted phase masks at percentiles of the error.

    One row per network and output path (excitation, detection); for each percentile a pair
    of pupil phase maps, target and prediction, of the held-out sample whose per-sample MAE
    (over ``Z2..ZJ``, as :func:`~napari_reflao.evaluation.evaluate_predictions`) ranks at that
    percentile for that path (:func:`percentile_samples`). The phase is not wrapped; each row
    shares one symmetric colour scale. The paper's Fig. 5, top and centre rows.

    Parameters
    ----------
    path
        Output PNG path.
    predictions
        ``{network name: (predicted, targets)}``: ``predicted`` is ``{"exc": (n, J) or None,
        "det": (n, J) or None}`` and ``targets`` ``(n, 2, J)`` (rows exc, det), radians.
    percentiles
        Percentiles of the per-sample MAE to show (default the 10th, median and 90th).
    pupil_size_px
        Pupil grid of the drawn maps (pixels).

    Returns
    -------
    dict
        ``{network: {path: [{"percentile", "sample", "mae_rad"}, ...]}}``: what was drawn.
    """
    from napari_reflao.evaluation import evaluate_predictions
    from napari_reflao.optics import phase_map, pupil_disk

    names = {"exc": "excitation", "det": "detection"}
    rows: list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]] = []
    drawn: dict[str, dict[str, list[dict[str, float]]]] = {}
    for net, (predicted, targets) in predictions.items():
        t = np.asarray(targets, dtype=np.float64)
        report = evaluate_predictions(predicted, t)
        drawn[net] = {}
        for row, p in enumerate(("exc", "det")):
            ev = getattr(report, p)
            if ev is None:
                continue
            idx = percentile_samples(ev.mae, percentiles)
            drawn[net][p] = [{"percentile": float(q), "sample": int(i),
                              "mae_rad": float(ev.mae[i])}
                             for q, i in zip(percentiles, idx, strict=True)]
            pred = np.asarray(predicted[p], dtype=np.float64)
            rows.append((net, p, t[idx, row], pred[idx], ev.mae[idx]))
    if not rows:
        raise ValueError("no predictions to draw")
    plt = _pyplot()
    disk = pupil_disk(pupil_size_px)
    cols = 2 * len(percentiles)
    fig, axes = plt.subplots(len(rows), cols, figsize=(1.75 * cols + 1.6, 1.95 * len(rows) + 0.9),
                             squeeze=False, layout="constrained")
    for r, (net, p, tgt, pred, mae) in enumerate(rows):
        maps_t = phase_map(tgt, pupil_size_px)
        maps_p = phase_map(pred, pupil_size_px)
        # the 99th percentile of |phase|: a few rim pixels would otherwise pale the whole row
        lim = max(float(np.percentile(np.abs(np.concatenate([maps_t[:, disk],
                                                              maps_p[:, disk]])), 99)), 1e-6)
        im = None
        for k, q in enumerate(percentiles):
            for c, maps in enumerate((maps_t, maps_p)):
                ax = axes[r, 2 * k + c]
                im = ax.imshow(np.where(disk, maps[k], np.nan), cmap="RdBu_r", vmin=-lim,
                               vmax=lim)
                ax.set_xticks([])
                ax.set_yticks([])
                for side in ax.spines.values():
                    side.set_visible(False)
                if c == 0:
                    ax.set_title(f"p{q:g}, sample {drawn[net][p][k]['sample']}\ntarget",
                                 fontsize=8.5)
                else:
                    ax.set_title(f"predicted\nMAE {mae[k]:.3f} rad", fontsize=8.5)
            if k == 0:
                axes[r, 0].set_ylabel(f"{net}\n{names[p]}", fontsize=9)
        fig.colorbar(im, ax=axes[r, :].tolist(), fraction=0.02, pad=0.01, extend="both",
                     label="phase (rad)")
    n_samples = {net: len(np.asarray(t)) for net, (_, t) in predictions.items()}
    sizes = ", ".join(f"{k} {v}" for k, v in n_samples.items())
    fig.suptitle(
        f"Held-out samples at percentiles {' / '.join(f'{q:g}' for q in percentiles)} of each "
        f"path's MAE over Z2..Z{rows[0][2].shape[-1]} (of {sizes} samples)\nphase not "
        "wrapped; colour scale per row, clipped at its 99th percentile of |phase|", fontsize=10,
    )
    _save(fig, path, dpi=100)
    plt.close(fig)
    return drawn
