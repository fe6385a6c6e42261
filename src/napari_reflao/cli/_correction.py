"""``reflao demo``, ``reflao correct`` and ``reflao calibrate``: a microscope, corrected.

Each drives the microscope of a Micro-Manager config (the simulated rig by default).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from napari_reflao._util import noll_ranges
from napari_reflao.cli._common import (
    EXIT_OK,
    Progress,
    Subcommand,
    add_layer_options,
    finite_float,
    float_at_least,
    int_at_least,
    output_dir,
    print_json,
    progress_wanted,
)
from napari_reflao.network.spec import DEFAULT_MODELS

LEAST_HYBRID_FRAMES = 12
"""The least ``--max-frames`` of any ``--method hybrid`` on the simulated rig (3 camera planes):
:func:`~napari_reflao.correction.hybrid_min_frames` of the mirror's hybrid with the diversity
search (1 + 3 + 3 + 1 guard and stack frames, 4 for its first round); the model search needs
20, the curvature search 21, curvature+diversity 25, the modal 31, guide stars 32 (curvature).
A budget above it that a run still cannot hold is refused by the run itself, naming its least,
before the first frame. (Not computed here: building
the parser imports no optics; tests/correction/test_gate.py checks the number.)"""


SEARCH_CHOICES = ("auto", "curvature", "modal", "model", "diversity", "curvature+diversity")
"""``--search``'s choices: :data:`~napari_reflao.correction.SEARCHES`, written out so that building
the parser imports no optics (tests/correction/test_gate.py checks they are the same)."""

def _add_config_option(p: Any) -> None:
    p.add_argument("--config", default=None, metavar="CFG",
                   help="Micro-Manager config (default mm_config/reflao_sim.cfg)")


def _demo_options(p: argparse.ArgumentParser) -> None:
    add_layer_options(p, "layer strength: the paper's recipe times S", "reflector")
    p.add_argument("--guide-star", action="store_true",
                   help="guide stars and beads in agarose (network3) instead of a mirror")
    p.add_argument("--model", default=None, metavar="M",
                   help="model file or shipped name (default network2, or network3-range with "
                        "--guide-star)")
    _add_config_option(p)
    p.add_argument("--z-offsets-um", type=finite_float, nargs="*", default=[-2.0, 0.0, 2.0],
                   metavar="Z", help="--method network: reflector positions whose predictions "
                   "are averaged (default -2 0 2; none: one stack at focus)")
    p.add_argument("--method", choices=("auto", "network", "hybrid"), default="auto",
                   help="auto (default): the best on the benchmark for the hardware present "
                        "(mirror + two-photon detector: hybrid; else network); network: the "
                        "network alone (mirror mode: the even modes only)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="refine every network estimate by fitting the forward model to the "
                        "stacks already taken (default on; --no-refine: the network alone)")
    p.add_argument("--search", choices=SEARCH_CHOICES, default="auto",
                   help="the hybrid's two-photon search (default auto: curvature+diversity on "
                        "a mirror, curvature for guide stars; as reflao correct --search)")
    p.add_argument("--out", default="out/demo", metavar="DIR", type=output_dir("--out"),
                   help="folder of the figure, demo-mirror.png or demo-guide-star.png: one per "
                        "mode (default out/demo)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _cmd_demo(args: argparse.Namespace) -> int:
    """The end-to-end AO demo on the simulated microscope (the main job).

    Loads mm_config/reflao_sim.cfg into UniMMCore, draws a seeded random sample aberration (a mirror
    under an aberrating layer 0.5 mm above it, the paper's recipe at --scale; --guide-star: guide
    stars and beads in agarose under the layer), acquires reflected focus stacks through the
    devices, predicts with the shipped network, corrects the excitation on the SLM and validates by
    two-photon physics: prints Strehl ratio and two-photon signal before/after and writes a figure
    named after the mode (OUT/demo-mirror.png, OUT/demo-guide-star.png). In mirror mode the default
    (--method auto) is the hybrid correction when the config has a two-photon detector (the
    simulated rig does): the network for the even modes, two-photon frames for the odd ones a mirror
    hides; every frame is counted.
    """
    from napari_reflao.demo import run_demo

    with Progress(progress_wanted(args), desc="demo", unit="step") as progress:
        res = run_demo(
            seed=args.seed,
            scale=args.scale,
            layer_distance_um=args.layer_distance_um,
            guide_star=args.guide_star,
            model=args.model,
            config=args.config,
            z_offsets_um=tuple(args.z_offsets_um),
            out=args.out,
            progress=progress,
            method=args.method,
            refine=args.refine,
            search=args.search,
        )
    d = res.to_dict()
    if args.json:
        print_json(d)
    else:
        print(
            f"simulated AO ({res.mode}, model {res.model}): layer {res.layer_distance_um:g} um "
            f"above the reflector, recipe x {res.scale:g}, seed {res.seed}\n"
            f"  Strehl ratio       {res.strehl_before:.3f} -> {res.strehl_after:.3f}\n"
            f"  two-photon signal  {res.two_photon_before:.3f} -> {res.two_photon_after:.3f} "
            f"(gain {res.two_photon_gain:.1f}x)\n"
            f"  RMS wavefront      {res.rms_before_rad:.2f} -> {res.rms_after_rad:.2f} rad "
            f"(residual even {res.residual_rms_even_rad:.2f}, odd {res.residual_rms_odd_rad:.2f})\n"
            f"  focus stacks used  {res.stacks_used} ({res.frames_used} camera frames)\n"
            f"  two-photon frames  {res.two_photon_frames}\n"
            f"  frames in all      {res.frames_total} ({res.rig_time_s:.1f} s on a rig at 100 ms "
            "a two-photon frame)\n"
            + _demo_modes_text(res)
            + f"  target             {_demo_target_text(res)}\n"
            f"  figure             {', '.join(res.figures) or '-'}\n"
            f"  elapsed            {res.elapsed_s:.1f} s"
        )
    return EXIT_OK


def _demo_modes_text(res: Any) -> str:
    """Which modes the network set, which were searched or left alone (lines, or "")."""
    refined = ("  estimate           the network's, refined by fitting the forward model to the "
               "stacks (--no-refine: the network alone)\n" if res.refined else "")
    return refined + _demo_method_text(res)


def _demo_method_text(res: Any) -> str:
    """The method line(s) of the demo's report."""
    if res.method == "hybrid" and res.mode == "guide_star":
        return ("  method             hybrid: the network's closed loop watching the two-photon "
                f"signal, then {noll_ranges(res.searched)} searched on two-photon frames "
                f"({res.search})\n")
    if res.method == "hybrid":
        how = {"curvature+diversity": "a curvature round, the bead images fitted, curvature "
               "rounds"}.get(res.search, res.search)
        return ("  method             hybrid: the network for the even modes, the odd ones "
                f"searched on two-photon frames ({' '.join(f'Z{j}' for j in res.searched)}; "
                f"{how})\n")
    if res.left_alone:
        return ("  method             network alone; left alone (a reflected stack cannot see "
                f"them): {' '.join(f'Z{j}' for j in res.left_alone)}\n")
    return f"  method             {res.method}\n"


def _demo_target_text(res: Any) -> str:
    """The target of the mode (issue 16 on a mirror, issue 15 for guide stars): met or missed."""
    from napari_reflao.demo import TARGET_TWO_PHOTON

    goal = f"two-photon signal >= {TARGET_TWO_PHOTON:g}"
    if res.target_frames is not None:
        goal += f" with <= {res.target_frames} frames"
    if res.meets_target:
        return f"{goal}: met ({res.two_photon_after:.2f} with {res.frames_total} frames)"
    return (f"{goal}: missed ({res.two_photon_after:.2f} with {res.frames_total} frames)")


def _correct_options(p: argparse.ArgumentParser) -> None:
    _add_config_option(p)
    p.add_argument("--method", choices=("network", "sensorless", "hybrid"), default="network",
                   help="network (default), sensorless (needs a two-photon detector) or hybrid "
                        "(needs a two-photon detector; mirror: network + search of the odd "
                        "modes, --guide-star: watched loop + search of Z4-Z21; "
                        "docs/correction.md)")
    p.add_argument("--all-modes", action="store_true",
                   help="--method network in mirror mode: apply every mode, also the odd ones "
                        "a reflected stack cannot see (default: leave them as they are)")
    p.add_argument("--uncertainty-threshold", type=_threshold, default=1.0, metavar="X",
                   help="with a network that has a variance head (reflao train-uncertainty): "
                        "leave alone a mode whose sigma exceeds X times its estimate (default "
                        "1; 0 or none: apply every mode)")
    p.add_argument("--no-uncertainty-gate", action="store_true",
                   help="apply every mode whatever its uncertainty (--uncertainty-threshold 0)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="--method network / hybrid: refine every network estimate by fitting "
                        "the forward model to the stacks already taken (no extra frame; "
                        "default on; docs/correction.md)")
    p.add_argument("--max-frames", type=int_at_least(LEAST_HYBRID_FRAMES), default=None,
                   metavar="F",
                   help="--method hybrid: camera and two-photon frames in all (default 45; "
                        "--guide-star --no-refine: no cap, about 27 camera + 65 two-photon; at "
                        f"least {LEAST_HYBRID_FRAMES}, and what the run names: 21 on a mirror, "
                        "32 for guide stars with the curvature search)")
    p.add_argument("--search", choices=SEARCH_CHOICES, default="auto",
                   help="--method hybrid: the search (default auto: curvature+diversity on a "
                        "mirror, curvature for guide stars; curvature: N+2 frames a round "
                        "with a calibrated curvature; diversity: the excitation phase fitted "
                        "to the two-photon bead images, 2 frames a round; curvature+diversity: "
                        "one curvature round, the fit, then curvature rounds with the frames "
                        "left; docs/correction.md)")
    p.add_argument("--min-gain", type=float_at_least(0), default=None, metavar="F",
                   help="--method hybrid --guide-star: end the search after a round that raised "
                        "the signal by less than F (e.g. 0.02: one round where the loop left "
                        "little; default: all --rounds)")
    p.add_argument("--model", default=None, metavar="M",
                   help="model file or shipped name (default network2, or network3-range with "
                        "--guide-star)")
    p.add_argument("--guide-star", action="store_true",
                   help="guide-star mode: detection prediction mapped to the excitation path")
    p.add_argument("--mapping", choices=("point", "matrix", "mirror"), default="point",
                   help="guide-star mapping (docs/correction.md; default point)")
    p.add_argument("--matrix", default=None, metavar="FILE",
                   help="correspondence matrix for --mapping matrix (reflao calibrate matrix)")
    p.add_argument("--z-offsets-um", type=finite_float, nargs="*", default=None, metavar="Z",
                   help="average the predictions of stacks at these reflector offsets "
                        "(--method hybrid --guide-star: default -2 0 2)")
    p.add_argument("--closed-loop", type=int_at_least(0), default=0, metavar="N",
                   help="up to N closed-loop iterations (default 0: one correction; "
                        "--method hybrid --guide-star: the watched loop's, default 3)")
    p.add_argument("--watch-signal", action="store_true",
                   help="--closed-loop: measure the two-photon signal (one frame) before the "
                        "loop and after every update, take back an update that lowers it and "
                        "stop there (needs a two-photon detector)")
    p.add_argument("--rounds", type=int_at_least(1), default=None, metavar="R",
                   help="--method sensorless: rounds of 2N+1 measurements (default 2); "
                        "--method hybrid: rounds of its search (default 3)")
    p.add_argument("--sample-seed", type=int, default=None, metavar="K",
                   help="simulated rig: first put a random layer (seed K) 0.5 mm above the "
                        "reflector on the bench (default: when the bench holds no aberration, "
                        "the demo's sample, seed 0)")
    p.add_argument("--sample-scale", type=float_at_least(0), default=None, metavar="S",
                   help="simulated rig: strength of that layer (recipe x S, default 0.25; "
                        "0: no aberration)")
    p.add_argument("--rig", default=None, metavar="PROFILE",
                   help="the rig profile: its system correction is shown beneath every "
                        "pattern and the refinement models the rig (reflao calibrate rig writes "
                        "one; default: <config stem>.rig.json beside the config when there is "
                        "one; none: the typical rig the networks assume)")
    p.add_argument("--revert-if-worse", action="store_true",
                   help="--method network: if the stacks acquired after the correction predict "
                        "a larger residual than before it, display what the SLM showed before "
                        "(default: keep the correction and warn)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _threshold(text: str) -> float | None:
    """``--uncertainty-threshold``: a number >= 0, ``0`` / ``none`` / ``off`` for no gate."""
    if text.strip().lower() in ("none", "off"):
        return None
    value = float_at_least(0)(text)
    return None if value == 0 else value


def _uncertainty_record(corr: Any) -> dict[str, Any]:
    """The sigmas of the estimate the correction applied, and the modes the gate left alone."""
    est = corr.last_applied
    # a sigma that is not finite (a broken head; the gate off, or it would have refused) is null
    sig = {k: None if v is None else [float(x) if math.isfinite(x) else None for x in v]
           for k, v in (("exc_sigma_rad", getattr(est, "exc_sigma_rad", None)),
                        ("det_sigma_rad", getattr(est, "det_sigma_rad", None)))}
    gated = corr.gated_modes(est) if est is not None else {"exc": (), "det": ()}
    return {**sig, "uncertainty_threshold": corr.uncertainty_threshold,
            "uncertain_modes": list(gated["exc"]), "uncertain_modes_det": list(gated["det"])}


def _open_microscope(config: str | None) -> Any:
    """The microscope of ``config`` (default: the simulated rig); the caller closes it."""
    from napari_reflao.acquisition import from_config
    from napari_reflao.demo import default_config_path

    return from_config(config if config is not None else default_config_path())


def _bench_or_none(mic: Any) -> Any:
    try:
        from napari_reflao.devices import bench_of

        return bench_of(mic.core)
    except RuntimeError:  # no simulated bench in this config: a real rig
        return None


# the sample `reflao demo` draws by default (its --seed, --scale, --layer-distance-um)
_DEMO_SAMPLE: dict[str, Any] = {"seed": 0, "scale": 0.25, "layer_distance_um": 500.0}


def _put_sample(mic: Any, bench: Any, args: argparse.Namespace) -> dict[str, Any] | None:
    """Put the sample of ``correct`` on the simulated bench; a description of it.

    ``--sample-seed`` / ``--sample-scale`` draw that layer. Without them, a bench that holds no
    aberration (the default config's: correcting it can only make it worse) gets the demo's
    sample, and says so; an aberration the config put on the bench is kept. A real rig
    (``bench`` is ``None``) has the sample under its objective: ``None``.
    """
    import numpy as np

    given = args.sample_seed is not None or args.sample_scale is not None
    if bench is None:
        if given:
            raise ValueError("--sample-seed and --sample-scale need the simulated rig (a bench "
                             "device): on a real rig the sample is what lies under the objective")
        return None
    from napari_reflao.demo import set_bench_sample

    s = bench.sample
    aberrated = any(c is not None and np.any(np.asarray(c) != 0)
                    for c in (s.layer_rad, s.exc_rad, s.det_rad))
    if aberrated and not given:
        return {"source": "bench", "reflector": mic.core.getProperty(mic.bench, "Reflector")}
    seed = _DEMO_SAMPLE["seed"] if args.sample_seed is None else args.sample_seed
    scale = _DEMO_SAMPLE["scale"] if args.sample_scale is None else args.sample_scale
    set_bench_sample(mic, guide_star=args.guide_star, scale=scale, seed=seed,
                     layer_distance_um=_DEMO_SAMPLE["layer_distance_um"])
    return {"source": "options" if given else "default", "seed": seed, "scale": scale,
            "layer_distance_um": _DEMO_SAMPLE["layer_distance_um"],
            "reflector": mic.core.getProperty(mic.bench, "Reflector")}


_REFLECTORS = {"Mirror": "a mirror", "Beads on mirror": "beads on a mirror",
               "Beads in agarose": "guide stars and beads in agarose"}


def _sample_text(sample: dict[str, Any]) -> str:
    """One line on the sample ``correct`` worked on (simulated rig)."""
    reflector = _REFLECTORS.get(sample["reflector"], sample["reflector"])
    if sample["source"] == "bench":
        return f"sample: the aberration the config put on the bench ({reflector})"
    layer = (f"a layer {sample['layer_distance_um']:g} um above {reflector}, recipe x "
             f"{sample['scale']:g}, seed {sample['seed']}" if sample["scale"] > 0 else
             f"{reflector}, no aberration (--sample-scale 0)")
    if sample["source"] == "default":
        return (f"sample: the bench held no aberration, so the demo's sample was put on it: "
                f"{layer} (choose one with --sample-seed K --sample-scale S; 0: none)")
    return f"sample: {layer}"


def _residual_rad(c: Any) -> float:
    """RMS over Z2..ZJ (radians) of an estimate: the aberration the network still sees."""
    import numpy as np

    return float(np.sqrt(np.sum(np.asarray(c, dtype=float)[1:] ** 2)))


def _refinement_record(corr: Any) -> dict[str, Any]:
    """What the refinement of the estimate displayed last did (``{"refined": False}``: none)."""
    est = corr.last_applied
    fit = None if est is None else est.refinement
    if fit is None:
        return {"refined": False}
    return {"refined": True, "refinement": {
        "iterations": fit.iterations, "stopped_by": fit.stopped_by,
        "reduced_chi2": round(float(fit.reduced_chi2), 3),
        "start_reduced_chi2": round(float(fit.start_reduced_chi2), 3),
        "seen_modes": list(fit.seen_modes(corr.refine_max_sigma_rad)),
        "elapsed_s": round(float(fit.elapsed_s), 3)}}


def _check_correction(corr: Any, z: Any, before_rad: float) -> dict[str, Any]:
    """Acquire again after a correction: its predicted residual against the one before it.

    The stacks are the instrument's own signal (any rig): a residual that grew says the
    correction made things worse.
    """
    est = corr.estimate(corr.acquire(z))
    return {"predicted_residual_before_rad": before_rad,
            "predicted_residual_after_rad": _residual_rad(est.exc_rad),
            "check_stacks": max(1, est.n_stacks)}


def _cmd_correct(args: argparse.Namespace) -> int:
    """Estimate the aberration and correct the excitation on the SLM (any rig config).

    Loads a Micro-Manager config, acquires reflected focus stacks, predicts with a network (mirror
    mode: network1/2; --guide-star: network3 mapped to the excitation path) and displays the negated
    excitation prediction on the SLM (mirror mode: only the even modes a reflected stack can see,
    unless --all-modes); or runs classical modal sensorless AO on the config's two-photon detector
    (--method sensorless), or the hybrid (--method hybrid): on a mirror one network shot for the
    even modes and a short search of the odd ones on the two-photon detector; on guide stars the
    network's closed loop watching the two-photon signal, then a short search of Z4-Z21 on it. Every
    camera and two-photon frame is counted, with the time a real rig needs for them.
    """
    import time

    import numpy as np

    t0 = time.perf_counter()
    if args.watch_signal and (args.method != "network" or args.closed_loop == 0):
        raise ValueError("--watch-signal watches a closed loop: use it with --method network "
                         "--closed-loop N")
    if args.revert_if_worse and args.method != "network":
        raise ValueError("--revert-if-worse applies to --method network: its check is the "
                         "predicted residual of the reflected stacks")
    if args.min_gain is not None and not (args.method == "hybrid" and args.guide_star
                                          and args.search in ("auto", "curvature")):
        raise ValueError("--min-gain ends the curvature search of --method hybrid --guide-star "
                         "early: use it with those (and --search curvature or auto, the "
                         "default)")
    if args.method == "sensorless" and (args.no_uncertainty_gate
                                        or args.uncertainty_threshold != 1.0):
        raise ValueError("--uncertainty-threshold and --no-uncertainty-gate gate a network's "
                         "modes; --method sensorless uses no network: leave them out")
    gate = None if args.no_uncertainty_gate else args.uncertainty_threshold
    if args.matrix is not None and not (args.guide_star and args.mapping == "matrix"):
        raise ValueError("--matrix is the correspondence matrix of --guide-star --mapping "
                         "matrix: use it with those, or leave it out")
    if args.guide_star and args.mapping == "matrix" and args.matrix is None:
        raise ValueError("--mapping matrix needs the calibrated correspondence matrix: "
                         "--matrix FILE (reflao calibrate matrix writes one)")
    if args.method == "sensorless" and args.refine is not None:
        raise ValueError("--refine / --no-refine refine a network's estimate; --method "
                         "sensorless uses no network: leave them out")
    refine = args.refine is not False
    from napari_reflao.cli._rig import load_rig_option

    rig_profile, rig_path = load_rig_option(args.rig, args.config)
    # every method shows the profile's system correction; the refinement also models the rig
    system_profile = rig_profile
    if rig_profile is not None and (args.method == "sensorless" or not refine):
        rig_profile = None
    matrix = None
    if args.matrix is not None:  # read and checked (conditioning too) before the rig opens
        from napari_reflao.correction import load_matrix

        matrix = load_matrix(args.matrix)
    mic = _open_microscope(args.config)
    try:
        bench = _bench_or_none(mic)
        sample = _put_sample(mic, bench, args)
        warnings: list[str] = []
        truth = None
        if bench is not None:
            from napari_reflao.truth import BenchTruth

            truth = BenchTruth(bench)

        out: dict[str, Any] = {"method": args.method, "rig_profile": rig_path}
        if system_profile is not None:
            mic.use_rig(system_profile)  # the rig's own excitation aberration, cancelled
            out["system_correction_rms_rad"] = float(np.sqrt(np.sum(
                system_profile.system_correction_rad ** 2)))
        if sample is not None:
            out["sample"] = sample
        counted = mic.counts  # every frame from here on is the correction's
        watch = args.watch_signal
        if args.method in ("sensorless", "hybrid") or watch:
            if mic.two_photon is None:
                what = "--watch-signal" if watch else f"--method {args.method}"
                instead = "leave out --watch-signal" if watch else "use --method network"
                raise ValueError(
                    f"{what} needs a two-photon detector in the config (a "
                    "laser-scanning two-photon image delivered as a camera labelled "
                    f"'TwoPhoton', see docs/hardware.md); without one {instead}"
                )
            from napari_reflao.correction import TwoPhotonSignal

            signal = TwoPhotonSignal(mic)
            out["two_photon_detector"] = mic.two_photon
        if args.method == "sensorless":
            from napari_reflao.correction import check_correction, modal_sensorless

            res = modal_sensorless(signal, 28, bias_rad=0.5,
                                   rounds=2 if args.rounds is None else args.rounds)
            check_correction(res.correction_rad, None, layout=mic.layout)  # the gate, as always
            mic.display(res.correction_rad, mic.det_rad)  # it may end on a rejected probe
            correction = res.correction_rad
            out.update(measurements=res.measurements, stacks_used=0)
        elif args.method == "hybrid":
            from napari_reflao.correction import Corrector, hybrid_correct, loop_and_search

            corr = Corrector.from_model(
                mic, args.model or DEFAULT_MODELS["guide_star" if args.guide_star else "mirror"],
                mode="guide_star" if args.guide_star else "mirror", mapping=args.mapping,
                matrix=matrix, uncertainty_threshold=gate, refine=refine, rig=rig_profile,
            )
            rounds = 3 if args.rounds is None else args.rounds
            if args.guide_star:  # every mode is seen: the watched loop, then a short search
                hyb = loop_and_search(
                    corr, signal,
                    loop_iterations=args.closed_loop or (2 if args.search == "diversity" else 3),
                    z_offsets_um=(-2.0, 0.0, 2.0) if args.z_offsets_um is None
                    else args.z_offsets_um or None,
                    search=args.search, rounds=rounds, min_gain=args.min_gain,
                    max_frames=args.max_frames if args.max_frames is not None
                    else 45 if refine else None)
                assert hyb.loop is not None
                out.update(iterations=hyb.loop.iterations, stopped_by=hyb.loop.stopped_by,
                           signal_history=hyb.loop.signal_history)
            else:
                hyb = hybrid_correct(corr, signal, z_offsets_um=args.z_offsets_um or None,
                                     search=args.search, rounds=rounds,
                                     max_frames=45 if args.max_frames is None
                                     else args.max_frames)
            correction = hyb.correction_rad
            out.update(stacks_used=hyb.counts.stacks, measurements=hyb.search.measurements,
                       network_modes=list(hyb.network_modes),
                       search_modes=list(hyb.search_modes), search=hyb.search_name,
                       metric_history=hyb.metric_history,
                       **({} if hyb.note is None else {"search_note": hyb.note}))
            # of the network's modes, those its last update left alone (too uncertain)
            out.update(_uncertainty_record(corr))
            out.update(_refinement_record(corr))
        else:
            from napari_reflao.correction import Corrector, visible_modes

            mode = "guide_star" if args.guide_star else "mirror"
            # mirror mode: one stack cannot see the odd modes, and applying the network's guess
            # of them adds error (docs/correction.md): leave them, and say so
            modes = None if args.all_modes or mode != "mirror" else visible_modes(mode)
            corr = Corrector.from_model(
                mic, args.model or DEFAULT_MODELS["guide_star" if args.guide_star else "mirror"],
                mode=mode, mapping=args.mapping, matrix=matrix, modes=modes,
                uncertainty_threshold=gate, refine=refine, rig=rig_profile,
            )
            if modes is not None:
                out["left_alone"] = [j for j in range(2, corr.n_modes + 1) if j not in modes]
            z = args.z_offsets_um or None
            start = (corr.exc_rad, corr.det_rad)  # what --revert-if-worse puts back
            if args.closed_loop > 0:
                with Progress(progress_wanted(args), desc="closed loop",
                              unit="iteration") as progress:
                    loop = corr.closed_loop(args.closed_loop, z_offsets_um=z, progress=progress,
                                            signal=signal.snap if watch else None)
                out.update(stacks_used=loop.stacks_used, iterations=loop.iterations,
                           predicted_residual_rms_rad=loop.residual_rms_rad,
                           stopped_by=loop.stopped_by)
                if watch:
                    out.update(signal_history=loop.signal_history,
                               signal_measurements=loop.signal_measurements)
                first = loop.residual_rms_rad[0]
            else:
                est = corr.correct(z)
                out.update(stacks_used=max(1, est.n_stacks))
                first = _residual_rad(est.exc_rad)
            correction = corr.exc_rad
            out.update(_uncertainty_record(corr))
            out.update(_refinement_record(corr))
            if out["uncertain_modes"] and corr.last_applied is not None:
                out["left_alone"] = list(corr.left_alone(corr.last_applied))  # gated ones too
            out.update(_check_correction(corr, z, first), reverted=False)
            if out["predicted_residual_after_rad"] > first:
                undo = ("it is taken off again (--revert-if-worse): the SLM shows what it "
                        "showed before" if args.revert_if_worse else
                        "it stays on the SLM (--revert-if-worse takes such a correction off)")
                warnings.append(
                    f"the predicted residual grew from {first:.3f} to "
                    f"{out['predicted_residual_after_rad']:.3f} rad RMS after the correction "
                    f"(the reflected stacks say it made the focus worse): {undo}"
                )
                if args.revert_if_worse:
                    mic.display(*start)
                    out["reverted"] = True
        out["correction_rad"] = [float(v) for v in correction]
        if truth is not None:
            before, after = truth(None), truth(mic.exc_shown(correction))  # what the SLM shows
            out.update(strehl_before=before.strehl, strehl_after=after.strehl,
                       two_photon_before=before.two_photon, two_photon_after=after.two_photon)
            if after.strehl < before.strehl:
                kept = "taken off again" if out.get("reverted") else "displayed"
                warnings.append(
                    f"on the simulated rig the bench's true optics say the correction "
                    f"({kept}) lowers the Strehl ratio from {before.strehl:.3f} to "
                    f"{after.strehl:.3f}"
                )
        used = mic.counts - counted
        out.update(camera_frames=used.camera_frames, two_photon_frames=used.two_photon_frames,
                   frames=used.frames, rig_time_s=mic.rig_time_s(used),
                   counts=used.to_dict(mic.timing))
        out["warnings"] = warnings
        out["elapsed_s"] = time.perf_counter() - t0
    finally:
        mic.close()
    for warning in warnings:  # on stderr whatever the output, so a pipe does not hide them
        print(f"reflao correct: warning: {warning}", file=sys.stderr)
    if args.json:
        print_json(out)
    else:
        if sample is not None:
            print(_sample_text(sample))
        if out.get("reverted"):
            print(f"correction ({out['method']}) computed, then taken off the SLM again:")
        else:
            print(f"correction ({out['method']}) displayed on the excitation half:")
        print("  Z2..Z28 rad: " + " ".join(f"{v:+.2f}" for v in out["correction_rad"][1:]))
        if "predicted_residual_after_rad" in out:
            print(f"  predicted residual {out['predicted_residual_before_rad']:.3f} -> "
                  f"{out['predicted_residual_after_rad']:.3f} rad RMS (from the reflected "
                  "stacks)")
        if out.get("refined"):
            r = out["refinement"]
            print(f"  refined (the forward model fitted to the stacks, --no-refine: the network "
                  f"alone): reduced chi2 {r['start_reduced_chi2']:.2f} -> "
                  f"{r['reduced_chi2']:.2f} in {r['iterations']} iterations, "
                  f"{r['elapsed_s']:.2f} s; modes it saw: {noll_ranges(r['seen_modes'])}")
        if "signal_history" in out:
            kept = " -> ".join(f"{v:.3g}" for v in out["signal_history"])
            back = (" (one more update lowered it and was taken back)"
                    if out["stopped_by"] == "signal" else "")
            print(f"  two-photon signal watched: {kept} counts/px over {out['iterations']} "
                  f"kept updates{back}")
        if "strehl_before" in out:
            print(f"  Strehl {out['strehl_before']:.3f} -> {out['strehl_after']:.3f}, "
                  f"two-photon signal {out['two_photon_before']:.3f} -> "
                  f"{out['two_photon_after']:.3f} (simulated rig)")
        unsure = set(out.get("uncertain_modes") or [])
        blind = [j for j in out.get("left_alone") or [] if j not in unsure]
        if blind:
            print("  left alone (a reflected stack cannot see them; --method hybrid measures "
                  "them on a two-photon detector, --all-modes applies the network's guess): "
                  + " ".join(f"Z{j}" for j in blind))
        if unsure:
            which = ("the network's last kept update left alone" if "search_modes" in out
                     else "left alone")
            print(f"  {which} (uncertain: sigma > {out['uncertainty_threshold']:g} x "
                  "|estimate|; --no-uncertainty-gate applies them): "
                  + noll_ranges(sorted(unsure)))
        if "search_modes" in out:
            print(f"  from the network: {noll_ranges(out['network_modes'])}; searched on the "
                  f"two-photon signal: {noll_ranges(out['search_modes'])} ({out['search']})")
            if "search_note" in out:
                print(f"  note: {out['search_note']}")
            m = out["metric_history"]  # guide stars: the loop's kept signals, then the search
            first = out["signal_history"][-1] if "signal_history" in out else m[0]
            print(f"  two-photon signal over the search: {first:.3g} -> {m[-1]:.3g} counts/px")
        check = f" (+{out['check_stacks']} to check it)" if "check_stacks" in out else ""
        n = out.get("stacks_used", 0)
        t = out["counts"]["timing_ms"]
        print(f"  {n} focus stack{'s' if n != 1 else ''}{check}: {out['camera_frames']} camera "
              f"frames; {out['two_photon_frames']} two-photon frames; {out['frames']} frames in "
              f"all, {out['rig_time_s']:.1f} s on a rig ({t['two_photon_frame_ms']:g} ms a "
              f"two-photon frame, {t['settle_ms']:g} ms SLM settle); {out['elapsed_s']:.1f} s "
              "here")
    return EXIT_OK


def _calibrate_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=("centre", "matrix", "rig"))
    _add_config_option(p)
    p.add_argument("--start", default=None, metavar="PROFILE",
                   help="rig: the profile to start from and the centre of the fit's prior "
                        "(default the typical rig)")
    p.add_argument("--profile", dest="out_file", default=None, metavar="FILE",
                   help="rig: where to write the profile (default <config stem>.rig.json "
                        "beside the config, where `reflao correct` finds it; "
                        "out/calibration/ for a shipped config)")
    p.add_argument("--fit", nargs="+", default=None, metavar="NAME",
                   help="rig: fit only these parameters (`reflao rig show` lists the names), "
                        "e.g. after moving only the cameras; the others keep the start's")
    p.add_argument("--pattern-modes", nargs="+", type=int, default=None, metavar="J",
                   help="rig: the Zernike modes of the designed patterns (default 4-11; fewer: "
                        "fewer stacks, a faster and less precise fit)")
    p.add_argument("--no-excitation", dest="excitation", action="store_false",
                   help="rig: skip measuring the excitation beam's own static aberration with "
                        "the two-photon search (measured by default when the config has a "
                        "two-photon detector and beads sit on the mirror)")
    p.add_argument("--half", choices=("exc", "det"), default="exc", help="centre: which half")
    p.add_argument("--model", default="network3", metavar="M",
                   help="matrix: detection network (default network3)")
    p.add_argument("-k", "--modulations", type=int_at_least(28), default=200, metavar="K",
                   help="matrix: number of random modulations, at least the 28 modes a path "
                        "(default 200; the paper: 10000)")
    p.add_argument("--out", default="out/calibration", metavar="DIR", type=output_dir("--out"),
                   help="matrix: folder for matrix.json and matrix.png (default out/calibration)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _cmd_calibrate(args: argparse.Namespace) -> int:
    """SLM-half centring, the excitation<->detection correspondence matrix, or the rig profile.

    centre: move a centre-symmetric pattern on one SLM half until the reflected focus is
    point-symmetric (sets the SLM device's centre properties). matrix: display K random excitation
    modulations on a mirror, read them with a detection network (network3), fit the J x J matrix,
    save it (JSON) and its figure. rig: display 43 known patterns on a mirror at the focus (37
    fitted, 6 held out), fit the rig profile (registrations, SLM distance, beam, camera planes,
    static aberrations) with its uncertainties, check it on the held-out patterns, then (with a
    two-photon detector and beads on the mirror) measure the excitation beam's own static
    aberration with the two-photon search, and write it beside the config, where `reflao
    correct` finds it and shows its system correction (docs/hardware.md).
    """
    import time
    from dataclasses import asdict
    from pathlib import Path

    from napari_reflao.correction import centre_slm_half, measure_correspondence, save_matrix
    from napari_reflao.figures import matrix_figure

    t0 = time.perf_counter()
    if args.what != "rig" and (args.start is not None or args.out_file is not None
                               or args.fit is not None or args.pattern_modes is not None
                               or not args.excitation):
        raise ValueError("--start, --profile, --fit, --pattern-modes and --no-excitation are "
                         "options of `reflao calibrate rig`")
    mic = _open_microscope(args.config)
    try:
        if args.what == "rig":
            from napari_reflao.cli._rig import calibrate_rig_command

            args.progress = progress_wanted(args)
            out = calibrate_rig_command(args, mic)
        elif args.what == "centre":
            with Progress(progress_wanted(args), desc=f"centre {args.half}",
                          unit="stack") as progress:
                out: dict[str, Any] = asdict(centre_slm_half(mic, args.half, progress=progress))
        else:
            from napari_reflao.network import load_model, predict, resolve_model_path

            net, spec = load_model(resolve_model_path(args.model))
            if spec.kind != "detection":
                raise ValueError(
                    f"{args.model} was trained on {spec.kind!r} data; the correspondence is read "
                    "by a detection-only network (network3, trained on detection modulations)"
                )

            def predict_det(stacks: Any) -> Any:
                return predict(net, spec, stacks)["det"]

            with Progress(progress_wanted(args), desc="matrix", unit="stack") as progress:
                m, _, _ = measure_correspondence(mic, predict_det, args.modulations,
                                                 n_modes=spec.n_modes, progress=progress)
            folder = Path(args.out)
            folder.mkdir(parents=True, exist_ok=True)
            path = save_matrix(m, folder / "matrix.json", {"model": str(args.model),
                                                           "modulations": args.modulations})
            matrix_figure(m, folder / "matrix.png")
            out = {"matrix": str(path), "figure": str(folder / "matrix.png"),
                   "diagonal": [float(v) for v in m.diagonal()]}
    finally:
        mic.close()
    out["elapsed_s"] = time.perf_counter() - t0
    if args.json:
        print_json(out)
    else:
        print(_calibration_text(args, out))
    return EXIT_OK


def _calibration_text(args: argparse.Namespace, out: dict[str, Any]) -> str:
    """The table of ``calibrate``: pixels to 0.1 px, ratios to 0.01, with their units."""
    if args.what == "rig":
        from napari_reflao.cli._rig import calibration_text

        return calibration_text(out)
    if args.what == "centre":
        half = "excitation" if out["half"] == "exc" else "detection"
        (x, y), (dx, dy) = out["centre_px"], out["moved_px"]
        return (
            f"SLM centring of the {half} half: {out['stacks_used']} focus stacks, "
            f"{out['elapsed_s']:.1f} s\n"
            f"  pupil centre  x {x:.1f} px, y {y:.1f} px (SLM pixels in the half's window; "
            "set on the SLM device)\n"
            f"  moved by      x {dx:+.1f} px, y {dy:+.1f} px\n"
            f"  asymmetry     {out['asymmetry_before']:.3f} -> {out['asymmetry_after']:.3f} "
            "(of the in-focus image; 0 = point-symmetric)"
        )
    diagonal = out["diagonal"][1:]
    rows = [" ".join(f"{v:+.2f}" for v in diagonal[k:k + 14]) for k in range(0, len(diagonal), 14)]
    return "\n".join([
        f"correspondence matrix from {args.modulations} excitation modulations read by "
        f"{args.model}, {out['elapsed_s']:.1f} s",
        f"  matrix        {out['matrix']}",
        f"  figure        {out['figure']}",
        f"  diagonal      Z2..Z{len(diagonal) + 1}, detection rad per excitation rad (a "
        "mirror's: +1 for even m, -1 for odd m):",
        *(f"                {row}" for row in rows),
    ])


COMMANDS = (
    Subcommand("demo", _demo_options, _cmd_demo),
    Subcommand("correct", _correct_options, _cmd_correct),
    Subcommand("calibrate", _calibrate_options, _cmd_calibrate),
)
"""The subcommands of this group, in the order ``reflao --help`` lists them."""
