"""The end-to-end demo on the simulated microscope (``reflao demo``): aberrate, sense, correct.

1. Load ``mm_config/reflao_sim.cfg`` into a ``UniMMCore`` (the embedded simulated rig).
2. Draw a seeded random sample: by default the paper's planar-sample experiment, a mirror under
   an aberrating layer 0.5 mm above it (the paper's recipe at ``scale`` 0.25); with
   ``guide_star=True`` guide stars and beads in agarose under the layer.
3. Acquire reflected focus stacks through the devices (at 1-3 axial positions), predict with
   the shipped network (``network2`` for the mirror, ``network3`` for guide stars), display the
   excitation correction on the SLM.
4. Validate by two-photon physics on the same simulated sample: Strehl ratio and two-photon
   signal of the excitation focus before and after, bead images, line profiles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["BenchMetrics", "DemoResult", "default_config_path", "run_demo", "set_bench_sample"]


def default_config_path() -> Path:
    """``mm_config/reflao_sim.cfg`` of the source checkout, else the copy shipped in the package."""
    here = Path(__file__).resolve()
    for candidate in (
        here.parents[2] / "mm_config" / "reflao_sim.cfg",
        here.parent / "mm_config" / "reflao_sim.cfg",
    ):
        if candidate.exists():
            return candidate
    raise FileNotFoundError(
        "mm_config/reflao_sim.cfg not found next to the package; pass --config PATH"
    )


def set_bench_sample(
    microscope: Any, *, guide_star: bool, scale: float, seed: int, layer_distance_um: float
) -> None:
    """Put the seeded random layer on the simulated bench through its device properties.

    Through the properties (as a Micro-Manager user would), not by assigning ``bench.sample``:
    the bench device rebuilds its sample from them whenever one changes (e.g. ``MirrorZ_um``
    during ``snap_stacks``), so a sample set any other way would be lost mid-measurement.
    """
    if not microscope.bench:
        raise ValueError("this config has no simulated bench to put a sample on")
    core, label = microscope.core, microscope.bench
    core.setProperty(label, "Reflector", "Beads in agarose" if guide_star else "Beads on mirror")
    core.setProperty(label, "AberrationSeed", int(seed))
    core.setProperty(label, "LayerDistance_um", float(layer_distance_um))
    core.setProperty(label, "AberrationScale", float(scale))


class BenchMetrics:
    """Two-photon validation on a simulated bench: the excitation focus its sample really gives.

    The reflector does not change the excitation focus, so the sample's aberration (layer and
    pupil-plane phases) is evaluated on a mirror with the bench's true optics.
    """

    def __init__(self, bench: Any, n_modes: int = 28) -> None:
        from napari_reflao.optics import ForwardModel, Sample

        s = bench.sample
        self.model = ForwardModel(bench.params, bench.imperfections, n_modes)
        self.sample = Sample(layer_rad=s.layer_rad, layer_distance_um=s.layer_distance_um,
                             exc_rad=s.exc_rad, det_rad=s.det_rad)

    def __call__(self, exc_rad: Any) -> tuple[float, float]:
        """(Strehl ratio, two-photon signal of a plane) with ``exc_rad`` on the excitation half."""
        from napari_reflao.optics.metrics import excitation_strehl, two_photon_signal

        return (float(excitation_strehl(self.model, exc_rad, self.sample)),
                float(two_photon_signal(self.model, exc_rad, self.sample)))


@dataclass
class DemoResult:
    """Summary of one demo run (all plain numbers; radians for phases)."""

    mode: str
    seed: int
    scale: float
    layer_distance_um: float
    strehl_before: float
    strehl_after: float
    two_photon_before: float
    two_photon_after: float
    rms_before_rad: float
    rms_after_rad: float
    residual_rms_even_rad: float
    residual_rms_odd_rad: float
    frames_used: int
    stacks_used: int
    elapsed_s: float
    model: str
    figures: list[str]

    @property
    def two_photon_gain(self) -> float:
        """Two-photon signal after / before."""
        return self.two_photon_after / max(self.two_photon_before, 1e-12)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (includes ``two_photon_gain``)."""
        from dataclasses import asdict

        d = asdict(self)
        d["two_photon_gain"] = self.two_photon_gain
        return d


def run_demo(
    *,
    seed: int = 0,
    scale: float = 0.25,
    layer_distance_um: float = 500.0,
    guide_star: bool = False,
    model: str | None = None,
    config: str | Path | None = None,
    z_offsets_um: tuple[float, ...] = (-2.0, 0.0, 2.0),
    out: str | Path | None = "out/demo",
    figures: bool = True,
) -> DemoResult:
    """Run the simulated AO experiment end to end; see the module docstring.

    Parameters
    ----------
    seed
        Seed of the sample aberration (integer >= 0).
    scale
        Strength of the layer: the paper's recipe times ``scale`` (0.25: 1.5 rad RMS).
    layer_distance_um
        Distance of the aberrating layer above the reflector (micrometres).
    guide_star
        Guide stars and beads in agarose (Network 3, detection prediction mapped to the
        excitation path as for a point scatterer) instead of a mirror (Network 2).
    model
        Model file or shipped name; default ``network3`` for guide stars, else ``network2``.
    config
        Micro-Manager config; default the simulated rig.
    z_offsets_um
        Axial positions of the reflector for the stacks whose predictions are averaged.
    out
        Folder for the figures (``None``: no files).
    figures
        Write figures to ``out``.
    """
    from napari_reflao.acquisition import from_config
    from napari_reflao.correction import Corrector
    from napari_reflao.devices import bench_of
    from napari_reflao.optics import parity_vector

    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    t0 = time.perf_counter()
    name = model or ("network3" if guide_star else "network2")
    mic = from_config(config if config is not None else default_config_path())
    try:
        bench = bench_of(mic.core)
        set_bench_sample(mic, guide_star=guide_star, scale=scale, seed=seed,
                         layer_distance_um=layer_distance_um)
        layer = bench.sample.layer_rad
        if layer is None:  # scale 0: no layer
            layer = np.zeros(28)
        corrector = Corrector.from_model(
            mic, name, mode="guide_star" if guide_star else "mirror", mapping="point"
        )
        offsets = tuple(z_offsets_um) if z_offsets_um else None
        estimate = corrector.correct(list(offsets) if offsets else None)
        stacks_used = max(1, estimate.n_stacks)
        correction = corrector.exc_rad.copy()
        # two-photon validation on the same sample, with the bench's true optics
        metrics = BenchMetrics(bench)
        truth, sample = metrics.model, metrics.sample
        s_before, t_before = metrics(np.zeros(28))
        s_after, t_after = metrics(correction)
        residual = layer + correction
        par = parity_vector(28)
        even = np.sqrt(np.sum(residual[1:][par[1:] > 0] ** 2))
        odd = np.sqrt(np.sum(residual[1:][par[1:] < 0] ** 2))
        written: list[str] = []
        if figures and out is not None:
            written = _figures(Path(out), truth, sample, layer, correction, estimate,
                               s_before, s_after, t_before, t_after)
        return DemoResult(
            mode="guide_star" if guide_star else "mirror",
            seed=seed,
            scale=scale,
            layer_distance_um=layer_distance_um,
            strehl_before=s_before,
            strehl_after=s_after,
            two_photon_before=t_before,
            two_photon_after=t_after,
            rms_before_rad=float(np.sqrt(np.sum(layer[1:] ** 2))),
            rms_after_rad=float(np.sqrt(np.sum(residual[1:] ** 2))),
            residual_rms_even_rad=float(even),
            residual_rms_odd_rad=float(odd),
            frames_used=stacks_used * mic.n_planes,
            stacks_used=stacks_used,
            elapsed_s=time.perf_counter() - t0,
            model=str(name),
            figures=written,
        )
    finally:
        mic.close()


def _figures(out: Path, model: Any, sample: Any, layer: np.ndarray, correction: np.ndarray,
             estimate: Any, s0: float, s1: float, t0: float, t1: float) -> list[str]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from napari_reflao.optics.metrics import bead_image, excitation_psf

    out.mkdir(parents=True, exist_ok=True)
    u = model.camera_coords
    u = u[np.abs(u) <= 6]
    lam = model.params.lambda_over_na_um
    psf0 = excitation_psf(model, np.zeros(28), sample, coords=u)
    psf1 = excitation_psf(model, correction, sample, coords=u)
    rng = np.random.default_rng(1)
    beads = rng.uniform(-10, 10, (12, 2))
    img0 = bead_image(model, np.zeros(28), beads, 24.0, 0.25, sample)
    img1 = bead_image(model, correction, beads, 24.0, 0.25, sample)
    vmax = max(img0.max(), img1.max())
    fig, ax = plt.subplots(2, 3, figsize=(12, 7.5))
    ext = (u[0] * lam, u[-1] * lam, u[-1] * lam, u[0] * lam)
    ax[0, 0].imshow(psf0, cmap="magma", extent=ext, vmin=0, vmax=max(psf0.max(), 1e-9))
    ax[0, 0].set_title(f"focus at the sample, before (Strehl {s0:.2f})")
    ax[0, 1].imshow(psf1, cmap="magma", extent=ext, vmin=0, vmax=max(psf1.max(), 1e-9))
    ax[0, 1].set_title(f"after correction (Strehl {s1:.2f})")
    mid = len(u) // 2
    ax[0, 2].plot(u * lam, psf0[mid], label="before")
    ax[0, 2].plot(u * lam, psf1[mid], label="after")
    ax[0, 2].set_xlabel("x (um)")
    ax[0, 2].set_ylabel("I / I_diffraction-limited")
    ax[0, 2].legend()
    ax[0, 2].set_title("line profile through the focus")
    e = 12.0
    ax[1, 0].imshow(img0, cmap="gray", vmin=0, vmax=vmax, extent=(-e, e, e, -e))
    ax[1, 0].set_title(f"two-photon beads, before (signal {t0:.2f})")
    ax[1, 1].imshow(img1, cmap="gray", vmin=0, vmax=vmax, extent=(-e, e, e, -e))
    ax[1, 1].set_title(f"after (signal {t1:.2f}, gain {t1 / max(t0, 1e-12):.1f}x)")
    j = np.arange(2, 29)
    ax[1, 2].bar(j - 0.2, layer[1:], width=0.4, label="sample (layer)")
    ax[1, 2].bar(j + 0.2, -correction[1:], width=0.4, label="estimated (-correction)")
    ax[1, 2].set_xlabel("Noll index j")
    ax[1, 2].set_ylabel("rad")
    ax[1, 2].legend()
    ax[1, 2].set_title("excitation aberration")
    for a in (ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1]):
        a.set_xlabel("x (um)")
    fig.tight_layout()
    path = out / "demo.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [str(path)]
