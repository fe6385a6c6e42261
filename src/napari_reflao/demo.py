"""The end-to-end demo on the simulated microscope (``reflao demo``): aberrate, sense, correct.

1. Load ``mm_config/reflao_sim.cfg`` into a ``UniMMCore`` (the embedded simulated rig).
2. Draw a seeded random sample: by default the paper's planar-sample experiment, a mirror under
   an aberrating layer 0.5 mm above it (the paper's recipe at ``scale`` 0.25); with
   ``guide_star=True`` guide stars and beads in agarose under the layer.
3. Acquire reflected focus stacks through the devices (at 1-3 axial positions), predict with
   the shipped network (``network2`` for the mirror, ``network3`` for guide stars), display the
   excitation correction on the SLM.
4. Validate by two-photon physics on the same simulated sample
   (:class:`~napari_reflao.truth.BenchTruth`): Strehl ratio and two-photon signal of the
   excitation focus before and after, bead images, line profiles
   (:func:`~napari_reflao.figures.demo_figure`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DemoResult", "default_config_path", "run_demo", "set_bench_sample"]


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
    from napari_reflao.truth import BenchTruth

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
        correction = corrector.exc_rad
        # two-photon validation on the same sample, with the bench's true optics
        truth = BenchTruth(bench)
        before, after = truth(None), truth(correction)
        par = parity_vector(28)
        residual = after.residual_rad
        even = np.sqrt(np.sum(residual[1:][par[1:] > 0] ** 2))
        odd = np.sqrt(np.sum(residual[1:][par[1:] < 0] ** 2))
        written: list[str] = []
        if figures and out is not None:
            from napari_reflao.figures import demo_figure

            folder = Path(out)
            folder.mkdir(parents=True, exist_ok=True)
            demo_figure(folder / "demo.png", truth.model, truth.sample, layer, correction,
                        (before.strehl, after.strehl), (before.two_photon, after.two_photon))
            written = [str(folder / "demo.png")]
        return DemoResult(
            mode="guide_star" if guide_star else "mirror",
            seed=seed,
            scale=scale,
            layer_distance_um=layer_distance_um,
            strehl_before=before.strehl,
            strehl_after=after.strehl,
            two_photon_before=before.two_photon,
            two_photon_after=after.two_photon,
            rms_before_rad=before.rms_rad,
            rms_after_rad=after.rms_rad,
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

