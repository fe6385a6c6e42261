"""The end-to-end demo on the simulated microscope (``reflao demo``): aberrate, sense, correct.

1. Load ``mm_config/reflao_sim.cfg`` into a ``UniMMCore`` (the embedded simulated rig).
2. Draw a seeded random sample: by default the paper's planar-sample experiment, a mirror under
   an aberrating layer 0.5 mm above it (the paper's recipe at ``scale`` 0.25); with
   ``guide_star=True`` guide stars and beads in agarose under the layer.
3. Acquire reflected focus stacks through the devices (at 1-3 axial positions), predict with
   the shipped network (``network2`` for the mirror, ``network3-range`` for guide stars:
   :data:`~napari_reflao.network.DEFAULT_MODELS`), display the
   excitation correction on the SLM. With the config's two-photon detector (the default) the
   correction is the hybrid: in mirror mode it searches the odd modes a mirror hides on
   two-photon frames; for guide stars the network's closed loop watches the two-photon signal
   and a short search on it takes the focus past the network's precision.
4. Validate by two-photon physics on the same simulated sample
   (:class:`~napari_reflao.truth.BenchTruth`): Strehl ratio and two-photon signal of the
   excitation focus before and after, bead images, line profiles
   (:func:`~napari_reflao.figures.demo_figure`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.network.spec import DEFAULT_MODELS

if TYPE_CHECKING:
    from collections.abc import Callable

__all__ = ["DEMO_METHODS", "DemoResult", "choose_method", "default_config_path", "run_demo",
           "set_bench_sample"]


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
    method: str = "network"
    two_photon_frames: int = 0
    rig_time_s: float = 0.0
    left_alone: list[int] = field(default_factory=list)
    searched: list[int] = field(default_factory=list)
    refined: bool = False
    search: str = ""

    @property
    def two_photon_gain(self) -> float:
        """Two-photon signal after / before."""
        return self.two_photon_after / max(self.two_photon_before, 1e-12)

    @property
    def frames_total(self) -> int:
        """Every frame: camera frames (``frames_used``) plus two-photon frames."""
        return self.frames_used + self.two_photon_frames

    @property
    def target_frames(self) -> int | None:
        """The most frames the target allows (``None``: no cap).

        45 on a mirror (issue 16) and, refined, on guide stars too (issue 25); no cap for guide
        stars with the network alone (issue 15 asks for the signal at every strength).
        """
        return TARGET_FRAMES if self.mode == "mirror" or self.refined else None

    @property
    def meets_target(self) -> bool:
        """Two-photon signal >= 0.8 after, with at most :attr:`target_frames` frames in all."""
        cap = self.target_frames
        return (self.two_photon_after >= TARGET_TWO_PHOTON
                and (cap is None or self.frames_total <= cap))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (includes ``two_photon_gain``, ``frames_total``, the target)."""
        from dataclasses import asdict

        d = asdict(self)
        d["two_photon_gain"] = self.two_photon_gain
        d["frames_total"] = self.frames_total
        d["meets_target"] = self.meets_target
        d["target_frames"] = self.target_frames
        return d


TARGET_TWO_PHOTON = 0.8
TARGET_FRAMES = 45
DEMO_METHODS = ("auto", "network", "hybrid")


def choose_method(method: str, microscope: Any, guide_star: bool) -> str:
    """The correction the demo runs: ``"auto"`` is the best on the benchmark for the hardware.

    With a two-photon detector that is the hybrid: in mirror mode
    :func:`~napari_reflao.correction.hybrid_correct` (docs/benchmarks.md: 0.8-0.97 median
    two-photon signal after, where the network alone gives 0.3-0.6), for guide stars
    :func:`~napari_reflao.correction.loop_and_search` (docs/correction.md: 0.81-1.00 median
    up to 2.5 rad RMS, where the network's loop alone stops at 0.5-0.7 from 2.2 rad on).
    Without a detector, the network alone. ``guide_star`` names the mode; both modes choose
    alike, the caller runs the mode's hybrid.
    """
    if method not in DEMO_METHODS:
        raise ValueError(f"method must be one of {DEMO_METHODS}, got {method!r}")
    has_detector = getattr(microscope, "two_photon", None) is not None
    if method == "auto":
        return "hybrid" if has_detector else "network"
    if method == "hybrid" and not has_detector:
        raise ValueError("the hybrid correction needs a two-photon detector in the config "
                         "(a camera labelled 'TwoPhoton', docs/hardware.md)")
    return method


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
    progress: Callable[[int, int], Any] | None = None,
    method: str = "auto",
    refine: bool = True,
    search: str = "auto",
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
        Model file or shipped name; default :data:`~napari_reflao.network.DEFAULT_MODELS` of the
        mode (``network3-range`` for guide stars, ``network2`` for the mirror).
    config
        Micro-Manager config; default the simulated rig.
    z_offsets_um
        Axial positions of the reflector for the stacks whose predictions are averaged.
    out
        Folder for the figures (``None``: no files). The figure is named after the mode,
        ``demo-mirror.png`` or ``demo-guide-star.png``, so a run of the other mode into the
        same folder does not overwrite it.
    figures
        Write figures to ``out``.
    progress
        Called as ``progress(steps_done, steps)`` after each step: microscope and sample ready,
        network loaded, stacks acquired and the correction displayed, two-photon validation,
        figure written (4 steps without a figure, else 5).
    method
        ``"network"``: one shot of the network from the stacks at ``z_offsets_um``;
        in mirror mode it applies only the even modes a reflected stack can see and leaves the
        odd ones (``left_alone``). ``"hybrid"`` (needs the two-photon detector): in mirror mode
        :func:`~napari_reflao.correction.hybrid_correct` with its defaults (one stack per
        network shot, the odd modes searched on two-photon frames, <= 45 frames); for guide
        stars :func:`~napari_reflao.correction.loop_and_search` (a watched loop of network
        updates from the stacks at ``z_offsets_um``, then Z4-Z21 searched; refined: within 45
        frames in all, else up to 3 updates and 3 rounds).
        ``"auto"`` (default): the best on the benchmark for the hardware present
        (:func:`choose_method`; what ``reflao demo`` and the widget run).
    refine
        Refine every network estimate by fitting the forward model to the stacks already
        taken (``Corrector(refine=...)``, no extra frame; default on, as ``reflao correct``);
        ``False``: the network alone.
    search
        The hybrid's two-photon search (:data:`~napari_reflao.correction.SEARCHES`; default
        ``"auto"``: on a mirror one curvature round, the phase-diversity fit of the bead images
        and the curvature search with the frames left; for guide stars the curvature search).
    """
    from napari_reflao.acquisition import from_config
    from napari_reflao.correction import (
        Corrector,
        TwoPhotonSignal,
        hybrid_correct,
        loop_and_search,
        visible_modes,
    )
    from napari_reflao.devices import bench_of
    from napari_reflao.optics import parity_vector
    from napari_reflao.truth import BenchTruth

    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    t0 = time.perf_counter()
    mode = "guide_star" if guide_star else "mirror"
    name = model or DEFAULT_MODELS[mode]
    steps = 5 if figures and out is not None else 4
    done = 0

    def step() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, steps)

    mic = from_config(config if config is not None else default_config_path())
    try:
        bench = bench_of(mic.core)
        set_bench_sample(mic, guide_star=guide_star, scale=scale, seed=seed,
                         layer_distance_um=layer_distance_um)
        step()
        layer = bench.sample.layer_rad
        if layer is None:  # scale 0: no layer
            layer = np.zeros(28)
        chosen = choose_method(method, mic, guide_star)
        # mirror mode: a stack cannot see the odd modes; the network's guess of them adds error
        visible = None if guide_star or chosen == "hybrid" else visible_modes("mirror")
        corrector = Corrector.from_model(
            mic, name, mode="guide_star" if guide_star else "mirror", mapping="point",
            modes=visible, refine=bool(refine),
        )
        step()
        counted = mic.counts
        searched: list[int] = []
        search_ran = ""
        if chosen == "hybrid" and guide_star:
            # refined, two network updates and the search fit in the mirror's 45 frames and
            # reach >= 0.89 up to 2 rad (docs/correction.md); the network alone needs ~93
            hybrid = loop_and_search(corrector, TwoPhotonSignal(mic),
                                     z_offsets_um=list(z_offsets_um) if z_offsets_um else None,
                                     max_frames=TARGET_FRAMES if refine else None,
                                     search=search)
            searched = list(hybrid.search_modes)
            search_ran = hybrid.search_name
        elif chosen == "hybrid":
            hybrid = hybrid_correct(corrector, TwoPhotonSignal(mic), search=search)
            searched = list(hybrid.search_modes)
            search_ran = hybrid.search_name
        else:
            offsets = tuple(z_offsets_um) if z_offsets_um else None
            corrector.correct(list(offsets) if offsets else None)
        step()
        used = mic.counts - counted
        stacks_used = used.stacks
        correction = corrector.exc_rad
        # two-photon validation on the same sample, with the bench's true optics
        truth = BenchTruth(bench)
        before, after = truth(None), truth(correction)
        par = parity_vector(28)
        residual = after.residual_rad
        even = np.sqrt(np.sum(residual[1:][par[1:] > 0] ** 2))
        odd = np.sqrt(np.sum(residual[1:][par[1:] < 0] ** 2))
        step()
        written: list[str] = []
        if figures and out is not None:
            from napari_reflao.figures import demo_figure

            folder = Path(out)
            folder.mkdir(parents=True, exist_ok=True)
            figure = folder / f"demo-{mode.replace('_', '-')}.png"  # one per mode
            frames = (f"{used.camera_frames} camera + {used.two_photon_frames} two-photon frames"
                      f" = {used.camera_frames + used.two_photon_frames}, "
                      f"{mic.rig_time_s(used):.1f} s on a rig")
            demo_figure(figure, truth.model, truth.sample, layer, correction,
                        (before.strehl, after.strehl), (before.two_photon, after.two_photon),
                        summary=f"{mode.replace('_', ' ')}, {chosen} correction, seed {seed}: "
                                f"{frames}")
            written = [str(figure)]
            step()
        return DemoResult(
            mode=mode,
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
            frames_used=used.camera_frames,
            stacks_used=stacks_used,
            elapsed_s=time.perf_counter() - t0,
            model=str(name),
            figures=written,
            method=chosen,
            two_photon_frames=used.two_photon_frames,
            rig_time_s=mic.rig_time_s(used),
            left_alone=[] if visible is None else [j for j in range(2, 29) if j not in visible],
            searched=searched,
            refined=bool(refine),
            search=search_ran,
        )
    finally:
        mic.close()

