"""``reflao sensing`` and ``reflao stack``: the simulated optics on their own, no network."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from napari_reflao.cli._common import (
    EXIT_OK,
    Subcommand,
    add_layer_options,
    command_record,
    finite_float,
    float_above,
    float_at_least,
    output_dir,
    print_json,
)

if TYPE_CHECKING:
    import argparse


def _sensing_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--modes", type=int, default=15, metavar="J",
                   help="Zernike modes per SLM half, Z1..ZJ (default 15)")
    p.add_argument("--pupil-size", type=int, default=64, metavar="N",
                   help="pupil grid in pixels (even, >= 16; default 64)")
    p.add_argument("--camera-size", type=int, default=96, metavar="M",
                   help="camera crop in pixels, at 1/4 lambda/NA (even; <= 2 N; default 96)")
    imp = p.add_mutually_exclusive_group()
    imp.add_argument("--ideal", dest="imperfections", action="store_const", const="ideal",
                     help="no imperfections: registered halves, conjugate SLM")
    imp.add_argument("--typical", dest="imperfections", action="store_const", const="typical",
                     help="a real rig's imperfections (default)")
    p.set_defaults(imperfections="typical")
    p.add_argument("--layer-distance-um", type=float_above(0), default=None, metavar="L",
                   help="add a random aberrating layer L micrometres above the mirror")
    p.add_argument("--layer-scale", type=float_at_least(0), default=None, metavar="S",
                   help="layer strength, radians RMS (default 2 with --layer-distance-um; "
                        "alone: a pupil-plane layer)")
    p.add_argument("--seed", type=int, default=0, metavar="K",
                   help="seed of the operating point and the layer (default 0)")
    p.add_argument("--scale", type=float_at_least(0), default=0.0, metavar="S",
                   help="operating point: random exc and det aberrations of S radians RMS each "
                        "(default 0: the corrected state)")
    p.add_argument("--threshold", type=finite_float, default=None, metavar="T",
                   help="separability from which a mode counts as separable (default 0.1)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def _cmd_sensing(args: argparse.Namespace) -> int:
    """Which excitation/detection modes a setup can separate (Jacobian analysis).

    Jacobian of the noise-free camera stack with respect to the excitation and detection SLM
    coefficients, at one operating point: singular values, null space, and per mode its sensitivity,
    separability and Cramer-Rao bound, per inversion parity, and what they show: full rank means
    every mode is distinguishable in principle; a mode counts as separable only when 1/separability,
    the noise amplification the other unknowns cause, is at most 1/threshold (10x). Larger grids and
    more modes are slower: the default (64 px pupil, 96 px camera, 15 modes) takes about a second;
    --pupil-size 128 --camera-size 192 --modes 28 a few seconds.
    """
    import numpy as np

    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample
    from napari_reflao.optics.sensing import DEFAULT_THRESHOLD, sensing_analysis

    if args.modes < 2:
        raise ValueError(f"--modes must be >= 2 (piston alone is invisible), got {args.modes}")
    params = OpticalParams(pupil_size_px=args.pupil_size, camera_size_px=args.camera_size)
    ideal = args.imperfections == "ideal"
    imperfections = Imperfections.none() if ideal else Imperfections.typical()
    model = ForwardModel(params, imperfections, args.modes)
    # independent streams: the layer does not change with --scale, nor exc/det with the layer
    rng_exc, rng_det, rng_layer = np.random.default_rng(args.seed).spawn(3)
    exc = _random_coefficients(rng_exc, args.modes, args.scale)
    det = _random_coefficients(rng_det, args.modes, args.scale)
    sample = Sample()
    if args.layer_distance_um is not None or args.layer_scale is not None:
        scale = 2.0 if args.layer_scale is None else args.layer_scale
        layer = _random_coefficients(rng_layer, args.modes, scale)
        sample = Sample(layer_rad=layer, layer_distance_um=args.layer_distance_um)
    threshold = DEFAULT_THRESHOLD if args.threshold is None else args.threshold
    report = sensing_analysis(model, exc, det, sample, threshold=threshold)
    if args.json:
        out = report.to_dict()
        out["conclusion"] = report.conclusion()  # the table's last paragraph, in words
        out["command"] = command_record(args)
        print_json(out)
    else:
        print(report.to_text())
    return EXIT_OK


def _random_coefficients(rng: Any, n_modes: int, rms_rad: float) -> Any:
    """Gaussian draw over modes 2..J scaled to ``rms_rad`` radians RMS (piston 0)."""
    import numpy as np

    c = np.zeros(n_modes)
    if rms_rad > 0 and n_modes > 1:
        c[1:] = rng.standard_normal(n_modes - 1)
        c *= rms_rad / np.linalg.norm(c)
    return c


def _stack_options(p: argparse.ArgumentParser) -> None:
    add_layer_options(p, "strength of the paper's recipe for the layer", "mirror")
    p.add_argument("--pupil-size", type=int, default=128, metavar="N",
                   help="pupil grid in pixels (default 128; 384-512 for --scale 1)")
    p.add_argument("--ideal", action="store_true",
                   help="an ideal instrument (default: a real rig's imperfections)")
    p.add_argument("--out", default="out/stack", metavar="DIR", type=output_dir("--out"),
                   help="output folder for stack.png and stack.npy (default out/stack)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _cmd_stack(args: argparse.Namespace) -> int:
    """Simulate one reflected focus stack through a random aberrating layer.

    The simulated microscope on its own: a seeded random sample aberration (the paper's
    planar-sample experiment: a mirror under an aberrating layer, default 0.5 mm above it, the
    paper's recipe at --scale) is rendered into the three camera images; prints the excitation
    Strehl ratio and two-photon signal and writes a figure.
    """
    import time
    from pathlib import Path

    import numpy as np

    from napari_reflao.datasets import recipe_coefficients
    from napari_reflao.figures import focus_stack_figure
    from napari_reflao.optics import (
        ForwardModel,
        Imperfections,
        OpticalParams,
        Sample,
        excitation_psf,
        excitation_strehl,
        phase_map,
        rms_wavefront,
        two_photon_signal,
    )

    t0 = time.perf_counter()
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    params = OpticalParams(pupil_size_px=args.pupil_size)
    imperfections = Imperfections.none() if args.ideal else Imperfections.typical()
    model = ForwardModel(params, imperfections)
    layer = recipe_coefficients(np.random.default_rng(args.seed), n_modes=28, scale=args.scale)
    sample = Sample(layer_rad=layer, layer_distance_um=args.layer_distance_um)
    flat = np.zeros(28)
    stack = model.stacks(flat, flat, sample, rng=args.seed)
    clean = model.stacks(flat, flat, Sample(), rng=args.seed)
    strehl = float(excitation_strehl(model, flat, sample))
    tp = float(two_photon_signal(model, flat, sample))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "stack.npy", stack)
    u = model.camera_coords
    focus = excitation_psf(model, flat, sample, coords=u[np.abs(u) <= 8])
    focus_stack_figure(
        stack,
        {"layer phase (pupil)": phase_map(layer, params.pupil_size_px)},
        out / "stack.png",
        title=(
            f"layer {args.layer_distance_um:g} um above a mirror, recipe x {args.scale:g} "
            f"(seed {args.seed}): Strehl {strehl:.3f}, two-photon signal {tp:.3f}"
        ),
        focus_intensity=focus,
    )
    summary = {
        "seed": args.seed,
        "scale": args.scale,
        "layer_distance_um": args.layer_distance_um,
        "layer_rms_rad": float(rms_wavefront(layer)),
        "strehl": strehl,
        "two_photon_signal": tp,
        "stack_shape": list(stack.shape),
        "stack_max_counts": int(stack.max()),
        "unaberrated_in_focus_peak_fraction": float(stack[1].max() / max(1, clean[1].max())),
        "figure": str(out / "stack.png"),
        "stack": str(out / "stack.npy"),
        "elapsed_s": time.perf_counter() - t0,
    }
    if args.json:
        print_json(summary)
    else:
        print(
            f"simulated reflected focus stack {tuple(stack.shape)} uint8 through a layer "
            f"{args.layer_distance_um:g} um above a mirror (recipe x {args.scale:g}, seed "
            f"{args.seed}, layer RMS {summary['layer_rms_rad']:.2f} rad)\n"
            f"  excitation Strehl ratio  {strehl:.3f}\n"
            f"  two-photon signal        {tp:.3f} (of diffraction-limited)\n"
            f"  figure                   {summary['figure']}\n"
            f"  stack                    {summary['stack']}\n"
            f"  elapsed                  {summary['elapsed_s']:.1f} s"
        )
    return EXIT_OK


COMMANDS = (
    Subcommand("sensing", _sensing_options, _cmd_sensing),
    Subcommand("stack", _stack_options, _cmd_stack),
)
"""The subcommands of this group, in the order ``reflao --help`` lists them."""
