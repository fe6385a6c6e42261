"""The ``reflao`` command line.

One subcommand per task. Each lives in two small functions, so others can be added in the same
style (``simulate``, ``train``, ``evaluate``, ``correct``, ``calibrate``, ``demo``, ``stack``):

- ``_add_<name>(subparsers)`` registers the subcommand and its options and sets
  ``func=_cmd_<name>``; append it to :data:`_SUBCOMMANDS`.
- ``_cmd_<name>(args) -> int`` does the work and returns the exit code. Heavy imports (numpy,
  the optics, torch) go inside it, so ``reflao --help`` stays fast.

Errors from bad input (``ValueError`` raised anywhere below a command) print one line
``reflao <cmd>: error: <message>`` on stderr and exit with code 2, as argparse does for bad
options; no traceback.

Examples
--------
>>> main(["sensing", "--ideal", "--modes", "6", "--pupil-size", "32", "--camera-size", "32"])
... # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING, Any

from napari_reflao import __version__

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

__all__ = ["main"]

EXIT_OK = 0
EXIT_USAGE = 2  # bad input, as argparse


# ----------------------------------------------------------------------------- shared helpers
def _positive_float(text: str) -> float:
    """Parse an option value: a finite number > 0."""
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _nonnegative_float(text: str) -> float:
    """Parse an option value: a finite number >= 0."""
    v = _finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _finite_float(text: str) -> float:
    """Parse an option value: a finite number."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return v


def _random_coefficients(rng: Any, n_modes: int, rms_rad: float) -> Any:
    """Gaussian draw over modes 2..J scaled to ``rms_rad`` radians RMS (piston 0)."""
    import numpy as np

    c = np.zeros(n_modes)
    if rms_rad > 0 and n_modes > 1:
        c[1:] = rng.standard_normal(n_modes - 1)
        c *= rms_rad / np.linalg.norm(c)
    return c


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, allow_nan=False))


# ----------------------------------------------------------------------------- sensing
def _add_sensing(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sensing",
        help="which excitation/detection modes a setup can separate (Jacobian analysis)",
        description=(
            "Jacobian of the noise-free camera stack with respect to the excitation and detection "
            "SLM coefficients, at one operating point: singular values, null space, and per mode "
            "its sensitivity, separability and Cramer-Rao bound, per inversion parity. "
            "Larger grids and more modes are slower: the default (64 px pupil, 96 px camera, "
            "15 modes) takes about a second; --pupil-size 128 --camera-size 192 --modes 28 a few "
            "seconds."
        ),
    )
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
    p.add_argument("--layer-distance-um", type=_positive_float, default=None, metavar="L",
                   help="add a random aberrating layer L micrometres above the mirror")
    p.add_argument("--layer-scale", type=_nonnegative_float, default=None, metavar="S",
                   help="layer strength, radians RMS (default 2 with --layer-distance-um; "
                        "alone: a pupil-plane layer)")
    p.add_argument("--seed", type=int, default=0, metavar="K",
                   help="seed of the operating point and the layer (default 0)")
    p.add_argument("--scale", type=_nonnegative_float, default=0.0, metavar="S",
                   help="operating point: random exc and det aberrations of S radians RMS each "
                        "(default 0: the corrected state)")
    p.add_argument("--threshold", type=_finite_float, default=None, metavar="T",
                   help="separability from which a mode counts as separable (default 0.1)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=_cmd_sensing)


def _cmd_sensing(args: argparse.Namespace) -> int:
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
        out["command"] = {
            "name": "sensing",
            "argv": {k: v for k, v in vars(args).items() if k not in ("func",)},
            "version": __version__,
        }
        _print_json(out)
    else:
        print(report.to_text())
    return EXIT_OK


# ----------------------------------------------------------------------------- stack
def _add_stack(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "stack",
        help="simulate one reflected focus stack through a random aberrating layer",
        description=(
            "The simulated microscope on its own: a seeded random sample aberration (the paper's "
            "planar-sample experiment: a mirror under an aberrating layer, default 0.5 mm above "
            "it, the paper's recipe at --scale) is rendered into the three camera images; prints "
            "the excitation Strehl ratio and two-photon signal and writes a figure."
        ),
    )
    p.add_argument("--seed", type=int, default=0, metavar="K", help="sample seed (default 0)")
    p.add_argument("--scale", type=_nonnegative_float, default=0.25, metavar="S",
                   help="strength of the paper's recipe for the layer (default 0.25)")
    p.add_argument("--layer-distance-um", type=_positive_float, default=500.0, metavar="L",
                   help="layer distance above the mirror, micrometres (default 500)")
    p.add_argument("--pupil-size", type=int, default=128, metavar="N",
                   help="pupil grid in pixels (default 128; 384-512 for --scale 1)")
    p.add_argument("--ideal", action="store_true",
                   help="an ideal instrument (default: a real rig's imperfections)")
    p.add_argument("--out", default="out/stack", metavar="DIR",
                   help="output folder for stack.png and stack.npy (default out/stack)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_stack)


def _cmd_stack(args: argparse.Namespace) -> int:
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
        _print_json(summary)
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


# ----------------------------------------------------------------------------- simulate
_DATASET_KINDS = ("independent", "coupled", "detection")  # = datasets.DATASET_KINDS (no import)


def _add_simulate(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="generate a training dataset (focus stacks + SLM coefficients) into a zarr store",
        description=(
            "Draw random excitation/detection modulations (the paper's recipe) and record the "
            "three-plane focus stack of each, into a resumable zarr v3 store (docs/datasets.md). "
            "--backend direct renders with the forward model (default optics: 128 px pupil, "
            "192 px cameras, typical imperfections, mirror, camera noise on); --backend devices "
            "drives the microscope of a Micro-Manager config. An interrupted run keeps every "
            "completed chunk; run again with --resume to finish it."
        ),
    )
    p.add_argument("--kind", required=True, choices=_DATASET_KINDS,
                   help="independent (Network 1), coupled (Network 2) or detection (Network 3)")
    p.add_argument("-n", "--n-samples", dest="n_samples", type=int, required=True, metavar="N",
                   help="samples in the dataset")
    p.add_argument("--out", required=True, metavar="PATH", help="directory of the zarr store")
    p.add_argument("--scale", type=_nonnegative_float, default=0.25, metavar="S",
                   help="recipe scale (1 = the paper's 1.5 pi / n, needs --pupil-size 384-512; "
                        "default 0.25)")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="dataset seed (default 0)")
    p.add_argument("--modes", type=int, default=28, metavar="J",
                   help="Zernike modes per path, Z1..ZJ (default 28)")
    p.add_argument("--coupling", type=_nonnegative_float, default=0.3, metavar="C",
                   help="--kind coupled: relative exc/det variation (default 0.3 = +/-30 %%)")
    p.add_argument("--backend", choices=("direct", "devices"), default="direct",
                   help="direct simulation (default) or the devices of --config")
    p.add_argument("--config", default=None, metavar="CFG",
                   help="--backend devices: Micro-Manager config file "
                        "(e.g. mm_config/reflao_sim.cfg)")
    p.add_argument("--batch-size", type=int, default=64, metavar="B",
                   help="direct backend: samples per forward-model call (default 64)")
    p.add_argument("--chunk-size", type=int, default=None, metavar="C",
                   help="samples per store chunk, one atomic append "
                        "(default 128; on resume the store's)")
    p.add_argument("--pupil-size", type=int, default=None, metavar="N",
                   help="direct backend: pupil grid in pixels (default 128)")
    p.add_argument("--camera-size", type=int, default=None, metavar="M",
                   help="direct backend: camera crop in pixels (default 192)")
    p.add_argument("--ideal", action="store_true",
                   help="direct backend: no imperfections (default: a real rig's, typical)")
    p.add_argument("--noiseless", action="store_true",
                   help="direct backend: no camera noise (default: photon and read noise)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the store at --out from its completed samples")
    again.add_argument("--overwrite", action="store_true",
                       help="replace an existing store at --out")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (path, counts, timings) and no progress bar")
    p.set_defaults(func=_cmd_simulate)


def _acquisition_from_config(config: str) -> Any:
    """Build the devices backend's acquisition object from a Micro-Manager config."""
    import importlib
    from pathlib import Path

    try:
        acquisition = importlib.import_module("napari_reflao.acquisition")
    except ModuleNotFoundError as exc:
        if exc.name != "napari_reflao.acquisition":
            raise
        raise ValueError(
            "--backend devices needs napari_reflao.acquisition, which this version of "
            "napari-reflao does not provide yet; use --backend direct"
        ) from None
    if not Path(config).is_file():
        raise ValueError(f"config file {config} does not exist")
    factory = getattr(acquisition, "from_config", None)
    if not callable(factory):
        raise ValueError(
            "napari_reflao.acquisition has no from_config(config) to build the devices backend "
            "from --config"
        )
    return factory(config)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from napari_reflao.datasets import generate_dataset

    options: dict[str, Any] = {}
    acquisition = None
    if args.backend == "devices":
        direct_only = [name for name, given in (
            ("--pupil-size", args.pupil_size is not None),
            ("--camera-size", args.camera_size is not None),
            ("--ideal", args.ideal), ("--noiseless", args.noiseless)) if given]
        if direct_only:
            raise ValueError(f"{', '.join(direct_only)}: direct backend only; the config "
                             "defines the devices' optics")
        if args.config is None:
            raise ValueError("--backend devices needs --config CFG (a Micro-Manager config file)")
        acquisition = _acquisition_from_config(args.config)
        options.update(acquisition=acquisition, config=args.config)
    else:
        if args.config is not None:
            raise ValueError("--config is only used with --backend devices")
        from napari_reflao.optics import CameraModel, Imperfections, OpticalParams

        sizes = {k: v for k, v in (("pupil_size_px", args.pupil_size),
                                   ("camera_size_px", args.camera_size)) if v is not None}
        options.update(
            params=OpticalParams(**sizes),
            imperfections=Imperfections.none() if args.ideal else Imperfections.typical(),
            camera=CameraModel(noise=False) if args.noiseless else CameraModel(),
        )

    bar: Any = None
    show_bar = not args.json and sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if not show_bar:
            return
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=done, unit="sample", desc="simulate", file=sys.stderr)
        bar.update(done - bar.n)

    try:
        report = generate_dataset(
            args.out, kind=args.kind, n_samples=args.n_samples, scale=args.scale,
            seed=args.seed, n_modes=args.modes, coupling=args.coupling,
            batch_size=args.batch_size, chunk_size=args.chunk_size, backend=args.backend,
            resume=args.resume, overwrite=args.overwrite, progress=progress, **options,
        )
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print(f"reflao simulate: completed chunks are kept in {args.out}; "
              "run again with --resume to finish", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
        close = getattr(acquisition, "close", None)
        if callable(close):  # unload the devices the config loaded
            close()
    out = report.to_dict()
    if args.json:
        out["command"] = {
            "name": "simulate",
            "argv": {k: v for k, v in vars(args).items() if k != "func"},
            "version": __version__,
        }
        _print_json(out)
    else:
        print(
            f"{out['path']}: {out['n_completed']}/{out['n_samples']} samples ({args.kind}); "
            f"{out['n_generated']} generated in {out['elapsed_s']:.1f} s "
            f"({out['samples_per_s']:.0f} samples/s)"
        )
    return EXIT_OK


# ----------------------------------------------------------------------------- train
_PRESETS = ("network1", "network2", "network3")  # = network.PRESETS (no torch import here)
_PRESET_KINDS = {"network1": "independent", "network2": "coupled", "network3": "detection"}


def _int_ge1(text: str) -> int:
    """Parse an option value: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return v


def _int_ge0(text: str) -> int:
    """Parse an option value: an integer >= 0."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _is_rank0() -> bool:
    """True unless this is a non-zero rank of a torchrun launch."""
    import os

    return os.environ.get("RANK", "0") == "0"


def _add_simulator_options(p: Any) -> None:
    """Options of the on-the-fly simulator (train --on-the-fly)."""
    p.add_argument("--modes", type=int, default=None, metavar="J",
                   help="on the fly: Zernike modes per path, Z1..ZJ (default 28)")
    p.add_argument("--scale", type=_nonnegative_float, default=None,
                   metavar="S", help="on the fly: recipe scale (default 0.25; 1 = the paper's "
                                     "literal recipe, needs a finer --pupil-size)")
    p.add_argument("--pupil-size", type=int, default=None, metavar="N",
                   help="on the fly: pupil grid in pixels (default 128)")
    p.add_argument("--camera-size", type=int, default=None, metavar="M",
                   help="on the fly: camera crop in pixels (default 192: the network input)")
    p.add_argument("--ideal", action="store_true",
                   help="on the fly: no imperfections (default: a real rig's, typical)")
    p.add_argument("--noiseless", action="store_true",
                   help="on the fly: no camera noise (default: photon and read noise)")


def _simulator_parts(args: argparse.Namespace) -> dict[str, Any]:
    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams

    sizes = {k: v for k, v in (("pupil_size_px", args.pupil_size),
                               ("camera_size_px", args.camera_size)) if v is not None}
    return {
        "params": OpticalParams(**sizes),
        "imperfections": Imperfections.none() if args.ideal else Imperfections.typical(),
        "camera": CameraModel(noise=False) if args.noiseless else CameraModel(),
    }


def _add_train(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a network (paper CNN or ResNet) on a dataset store or on the fly",
        description=(
            "Train Network 1, 2 or 3 of the paper (MAE loss, Adam, learning rate 1e-4 by "
            "default) on a zarr dataset store (--data, see `reflao simulate`) or on samples "
            "drawn on the fly from the simulator (--on-the-fly; a fixed validation set is "
            "rendered once). Writes OUT/checkpoint.safetensors every epoch, the best model by "
            "validation MAE to OUT/model/ (model.safetensors + model.json) and OUT/history.json. "
            "An interrupted run continues exactly with --resume. Several processes or GPUs: "
            "torchrun --nproc-per-node K -m napari_reflao.cli train ... (docs/networks.md)."
        ),
    )
    p.add_argument("--preset", required=True, choices=_PRESETS,
                   help="network1 (independent, exc+det), network2 (coupled, exc+det) or "
                        "network3 (detection only)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="STORE", help="zarr dataset store to train on")
    src.add_argument("--on-the-fly", action="store_true",
                     help="draw samples from the simulator while training (no store)")
    p.add_argument("--arch", choices=("paper", "resnet"), default="paper",
                   help="architecture: the paper's CNN (default) or a ResNet")
    p.add_argument("--padding", choices=("valid", "same"), default=None,
                   help="--arch paper: convolution padding (default valid; same for small images)")
    p.add_argument("--width", type=_int_ge1, default=None, metavar="W",
                   help="--arch resnet: channels of the first stage (default 32)")
    p.add_argument("--epochs", type=_int_ge1, default=10, metavar="E",
                   help="maximum epochs (default 10)")
    p.add_argument("--batch-size", type=_int_ge1, default=64, metavar="B",
                   help="samples per step and process (default 64)")
    p.add_argument("--lr", type=_positive_float, default=1e-4, metavar="LR",
                   help="Adam learning rate (default 1e-4, the paper's)")
    p.add_argument("--lr-decay", type=_positive_float, default=1.0, metavar="G",
                   help="multiply the learning rate by G every epoch (0 < G <= 1; default 1: "
                   "constant; may change on --resume)")
    p.add_argument("--lr-decay-start", type=_int_ge0, default=0, metavar="E",
                   help="epochs 0..E train at --lr, decay starts after epoch E (default 0)")
    p.add_argument("--min-lr", type=float, default=0.0, metavar="LR",
                   help="floor of the decayed learning rate (default 0)")
    p.add_argument("--patience", type=_int_ge0, default=5, metavar="P",
                   help="stop after P epochs without validation improvement (0: never; default 5)")
    p.add_argument("--steps-per-epoch", type=_int_ge1, default=None, metavar="S",
                   help="steps per epoch (default: one pass over the store; 1000 on the fly)")
    p.add_argument("--checkpoint-every", type=_int_ge1, default=None, metavar="K",
                   help="also checkpoint every K steps (default: every epoch only)")
    p.add_argument("--val-fraction", type=_positive_float, default=0.1, metavar="F",
                   help="--data: fraction of the store held out for validation (default 0.1)")
    p.add_argument("--val-size", type=_int_ge1, default=1024, metavar="N",
                   help="--on-the-fly: validation samples, rendered once (default 1024)")
    p.add_argument("--seed", type=_int_ge0, default=0, metavar="K",
                   help="seed of the weights, data order, split and stream (default 0)")
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="start from this model's weights (a model directory, or network2 / "
                        "network3): fine-tune instead of training from random weights")
    p.add_argument("--device", default=None, metavar="DEV",
                   help="cpu, cuda, cuda:1... (default: the GPU when there is one)")
    p.add_argument("--precision", choices=("float32", "bfloat16"), default="float32",
                   help="arithmetic of the training passes: bfloat16 is mixed precision, 2-3x "
                        "faster on CPUs with AVX-512 BF16/AMX and on Ampere+ GPUs; the weights "
                        "and saved models stay float32 (default float32)")
    p.add_argument("--ema", type=_positive_float, default=None, metavar="D",
                   help="keep a moving average of the weights, decay D per step (e.g. 0.999: "
                        "about the last 1000 steps); validation and the saved models use it")
    _add_simulator_options(p)
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default runs/<preset>-<arch>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object at the end and no progress")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from napari_reflao.training import (
        EpochProgress,
        SimulatorSource,
        StepProgress,
        StoreSource,
        TrainConfig,
        TrainingDone,
        train,
    )

    arch_options: dict[str, Any] = {}
    if args.padding is not None:
        if args.arch != "paper":
            raise ValueError("--padding applies to --arch paper only")
        arch_options["padding"] = args.padding
    if args.width is not None:
        if args.arch != "resnet":
            raise ValueError("--width applies to --arch resnet only")
        arch_options["width"] = args.width
    kind = _PRESET_KINDS[args.preset]
    if args.on_the_fly:
        data: Any = SimulatorSource(
            kind, 28 if args.modes is None else args.modes,
            scale=0.25 if args.scale is None else args.scale, seed=args.seed,
            val_size=args.val_size, **_simulator_parts(args),
        )
    else:
        given = [o for o, v in (("--modes", args.modes is not None),
                                ("--scale", args.scale is not None),
                                ("--pupil-size", args.pupil_size is not None),
                                ("--camera-size", args.camera_size is not None),
                                ("--ideal", args.ideal), ("--noiseless", args.noiseless)) if v]
        if given:
            raise ValueError(
                f"{', '.join(given)}: only with --on-the-fly (the store fixes the optics)"
            )
        if args.val_fraction >= 1:
            raise ValueError(f"--val-fraction must be < 1, got {args.val_fraction}")
        data = StoreSource(args.data, val_fraction=args.val_fraction, seed=args.seed)
    config = TrainConfig(
        preset=args.preset, architecture=args.arch, arch_options=arch_options,
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        lr_decay=args.lr_decay, lr_decay_start=args.lr_decay_start, min_lr=args.min_lr,
        patience=args.patience or None, seed=args.seed, steps_per_epoch=args.steps_per_epoch,
        checkpoint_every_steps=args.checkpoint_every, device=args.device, init_from=args.init,
        precision=args.precision, ema_decay=args.ema,
    )
    out = Path(args.out) if args.out is not None else Path("runs") / f"{args.preset}-{args.arch}"
    talk = _is_rank0() and not args.json
    bar: Any = None
    done: Any = None
    try:
        for event in train(config, data, out, resume=args.resume):
            if isinstance(event, StepProgress) and talk and sys.stderr.isatty():
                if bar is None:
                    from tqdm import tqdm

                    bar = tqdm(total=event.steps_per_epoch, initial=event.step - 1, unit="step",
                               desc=f"epoch {event.epoch + 1}/{config.epochs}", file=sys.stderr,
                               leave=False)
                bar.update(1)
                bar.set_postfix(loss=f"{event.train_loss:.3f}", rate=f"{event.samples_per_s:.0f}/s")
            elif isinstance(event, EpochProgress):
                if bar is not None:
                    bar.close()
                    bar = None
                if talk:
                    mark = " (best)" if event.improved else ""
                    stop = "; early stop" if event.stopped_early else ""
                    print(f"epoch {event.epoch + 1}/{event.epochs}: train {event.train_loss:.4f}, "
                          f"val MAE {event.val_mae_rad:.4f} rad{mark}, "
                          f"{event.samples_per_s:.0f} samples/s{stop}", flush=True)
            elif isinstance(event, TrainingDone):
                done = event
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        if _is_rank0():
            print(f"reflao train: the last checkpoint is kept in {out}; run again with --resume "
                  "to continue", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
    assert done is not None
    if not _is_rank0():
        return EXIT_OK
    summary = {
        "out": str(out), "model": done.model_path, "checkpoint": done.checkpoint_path,
        "preset": args.preset, "architecture": args.arch, "kind": kind,
        "epochs_completed": done.epochs_completed, "global_step": done.global_step,
        "best_val_mae_rad": done.best_val_mae_rad if math.isfinite(done.best_val_mae_rad) else None,
        "stopped_early": done.stopped_early, "history": done.history,
    }
    if args.json:
        summary["command"] = {"name": "train", "argv": {k: v for k, v in vars(args).items()
                                                        if k != "func"}, "version": __version__}
        _print_json(summary)
    else:
        best = summary["best_val_mae_rad"]
        print(f"best validation MAE {best:.4f} rad; model: {done.model_path}" if best is not None
              else f"nothing trained; run directory {out}")
    return EXIT_OK


# ----------------------------------------------------------------------------- evaluate
def _add_evaluate(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="error of a trained network on held-out data (MAE vs random pairing, per parity)",
        description=(
            "Per-sample mean absolute error (radians, modes Z2..ZJ) of a model's excitation and "
            "detection predictions on held-out data, against the error of a random pairing of "
            "predictions and targets (the paper's histograms), per mode and per inversion "
            "parity. --model is a model directory (OUT/model of `reflao train`) or a shipped "
            "model (network2, network3); --data a zarr store, or --simulate N renders N fresh "
            "samples with the optics recorded in the model."
        ),
    )
    p.add_argument("--model", required=True, metavar="M",
                   help="model directory or file, or a shipped model name (network2, network3)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="D", help="zarr dataset store of held-out samples")
    src.add_argument("--simulate", type=_int_ge1, metavar="N",
                     help="render N held-out samples with the model's recorded optics")
    p.add_argument("--seed", type=_int_ge0, default=1, metavar="K",
                   help="seed of --simulate's samples and of the random pairing (default 1; "
                        "keep it apart from the training seed)")
    p.add_argument("--limit", type=_int_ge1, default=None, metavar="N",
                   help="--data: evaluate the first N samples only")
    p.add_argument("--batch-size", type=_int_ge1, default=64, metavar="B",
                   help="samples per forward pass (default 64)")
    p.add_argument("--device", default=None, metavar="DEV", help="cpu, cuda... (default cpu)")
    p.add_argument("--figure", default=None, metavar="F.png",
                   help="write the error histograms to this image")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import torch

    from napari_reflao.evaluation import evaluate_model, histogram_figure
    from napari_reflao.network import load_model, resolve_model_path

    path = resolve_model_path(args.model)
    model, spec = load_model(path, device=args.device)
    info: dict[str, Any] = {"model": str(path), "preset": spec.preset,
                            "architecture": spec.architecture}
    if args.data is not None:
        from napari_reflao.datasets import iter_batches, open_store

        store = open_store(args.data)
        if store.n_modes != spec.n_modes:
            raise ValueError(f"the model predicts J={spec.n_modes} modes but {args.data} has "
                             f"J={store.n_modes}")
        if tuple(store.image_shape) != spec.input_shape:
            raise ValueError(f"the model takes stacks of shape {spec.input_shape} but {args.data} "
                             f"holds {tuple(store.image_shape)}")
        n = len(store) if args.limit is None else min(args.limit, len(store))
        batches: Any = iter_batches(store, args.batch_size, indices=range(n), shuffle=False)
        data_kind = store.kind
        info["data"] = str(args.data)
    else:
        from napari_reflao.training import SimulatorSource

        if not spec.optical_params.get("optics"):
            raise ValueError(f"{path} records no optics to simulate with; pass --data STORE")
        sim = SimulatorSource.from_optical_params(
            spec.optical_params, spec.kind, spec.n_modes, seed=args.seed, val_size=args.simulate,
        )
        sim.setup(torch.device(args.device or "cpu"), 0, 1)
        batches = sim.val_batches(args.batch_size)
        data_kind = spec.kind
        info["data"] = {"simulated": args.simulate, "seed": args.seed}
    report = evaluate_model(model, spec, batches, batch_size=args.batch_size,
                            seed=args.seed, data_kind=data_kind, info=info)
    if args.figure is not None:
        histogram_figure(report, args.figure)
    d = report.to_dict()
    if args.figure is not None:
        d["figure"] = args.figure
    if args.json:
        _print_json(d)
    else:
        print(f"{report.n_samples} samples ({data_kind}), model {path} "
              f"({spec.preset or spec.kind}, {spec.architecture}); "
              f"MAE over Z2..Z{spec.n_modes}, radians")
        print(f"  {'path':4}  {'MAE':>7}  {'median':>7}  {'random':>7}  {'zero':>7}  "
              f"{'even m':>7}  {'odd m':>7}")
        for name in ("exc", "det"):
            if d[f"mae_{name}"] is None:
                continue
            print(f"  {name:4}  {d[f'mae_{name}']:7.4f}  {d[f'median_mae_{name}']:7.4f}  "
                  f"{_fmt(d[f'random_pairing_mae_{name}'])}  "
                  f"{d[f'zero_prediction_mae_{name}']:7.4f}  "
                  f"{_fmt(d[f'mae_even_{name}'])}  {_fmt(d[f'mae_odd_{name}'])}")
        if args.figure is not None:
            print(f"  figure: {args.figure}")
    return EXIT_OK


def _fmt(v: float | None) -> str:
    return f"{v:7.4f}" if v is not None else f"{'-':>7}"


# ----------------------------------------------------------------------------- demo
def _add_demo(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the end-to-end AO demo on the simulated microscope (the main job)",
        description=(
            "Loads mm_config/reflao_sim.cfg into UniMMCore, draws a seeded random sample "
            "aberration (a mirror under an aberrating layer 0.5 mm above it, the paper's recipe "
            "at --scale; --guide-star: guide stars and beads in agarose under the layer), "
            "acquires reflected focus stacks through the devices, predicts with the shipped "
            "network, corrects the excitation on the SLM and validates by two-photon physics: "
            "prints Strehl ratio and two-photon signal before/after and writes figures."
        ),
    )
    p.add_argument("--seed", type=int, default=0, metavar="K", help="sample seed (default 0)")
    p.add_argument("--scale", type=_nonnegative_float, default=0.25, metavar="S",
                   help="layer strength: the paper's recipe times S (default 0.25)")
    p.add_argument("--layer-distance-um", type=_positive_float, default=500.0, metavar="L",
                   help="layer distance above the reflector, micrometres (default 500)")
    p.add_argument("--guide-star", action="store_true",
                   help="guide stars and beads in agarose (network3) instead of a mirror")
    p.add_argument("--model", default=None, metavar="M",
                   help="model file or shipped name (default network2, or network3)")
    p.add_argument("--config", default=None, metavar="CFG",
                   help="Micro-Manager config (default mm_config/reflao_sim.cfg)")
    p.add_argument("--z-offsets-um", type=_finite_float, nargs="*", default=[-2.0, 0.0, 2.0],
                   metavar="Z", help="reflector positions whose predictions are averaged "
                   "(default -2 0 2; none: one stack at focus)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="figures (default out/demo)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from napari_reflao.demo import run_demo

    res = run_demo(
        seed=args.seed,
        scale=args.scale,
        layer_distance_um=args.layer_distance_um,
        guide_star=args.guide_star,
        model=args.model,
        config=args.config,
        z_offsets_um=tuple(args.z_offsets_um),
        out=args.out,
    )
    d = res.to_dict()
    if args.json:
        _print_json(d)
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
            f"  figures            {', '.join(res.figures) or '-'}\n"
            f"  elapsed            {res.elapsed_s:.1f} s"
        )
    return EXIT_OK


# ----------------------------------------------------------------------------- correct
def _add_correct(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "correct",
        help="estimate the aberration and correct the excitation on the SLM (any rig config)",
        description=(
            "Loads a Micro-Manager config, acquires reflected focus stacks, predicts with a "
            "network (mirror mode: network1/2; --guide-star: network3 mapped to the excitation "
            "path) and displays the negated excitation prediction on the SLM; or runs classical "
            "modal sensorless AO (--method sensorless; on the simulated rig the two-photon "
            "signal is computed by the bench, on a real rig use the API with your PMT)."
        ),
    )
    p.add_argument("--config", default=None, metavar="CFG",
                   help="Micro-Manager config (default mm_config/reflao_sim.cfg)")
    p.add_argument("--method", choices=("network", "sensorless"), default="network")
    p.add_argument("--model", default=None, metavar="M",
                   help="model file or shipped name (default network2, or network3)")
    p.add_argument("--guide-star", action="store_true",
                   help="guide-star mode: detection prediction mapped to the excitation path")
    p.add_argument("--mapping", choices=("point", "matrix", "mirror"), default="point",
                   help="guide-star mapping (docs/correction.md; default point)")
    p.add_argument("--matrix", default=None, metavar="FILE",
                   help="correspondence matrix for --mapping matrix (reflao calibrate matrix)")
    p.add_argument("--z-offsets-um", type=_finite_float, nargs="*", default=None, metavar="Z",
                   help="average the predictions of stacks at these reflector offsets")
    p.add_argument("--closed-loop", type=int, default=0, metavar="N",
                   help="up to N closed-loop iterations (default 0: one correction)")
    p.add_argument("--rounds", type=int, default=2, metavar="R",
                   help="--method sensorless: rounds of 2N+1 measurements (default 2)")
    p.add_argument("--sample-seed", type=int, default=None, metavar="K",
                   help="simulated rig: first put a random layer (seed K) on the bench")
    p.add_argument("--sample-scale", type=_nonnegative_float, default=0.25, metavar="S",
                   help="simulated rig: strength of that layer (recipe x S, default 0.25)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_correct)


def _bench_or_none(mic: Any) -> Any:
    try:
        from napari_reflao.devices import bench_of

        return bench_of(mic.core)
    except RuntimeError:  # no simulated bench in this config: a real rig
        return None


def _cmd_correct(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from napari_reflao.acquisition import from_config
    from napari_reflao.demo import default_config_path

    t0 = time.perf_counter()
    mic = from_config(args.config if args.config is not None else default_config_path())
    try:
        bench = _bench_or_none(mic)
        if args.sample_seed is not None:
            if bench is None:
                raise ValueError("--sample-seed needs the simulated rig (a bench device)")
            from napari_reflao.demo import set_bench_sample

            set_bench_sample(mic, guide_star=args.guide_star, scale=args.sample_scale,
                             seed=args.sample_seed, layer_distance_um=500.0)
        truth = None
        if bench is not None:
            from napari_reflao.demo import BenchMetrics

            truth = BenchMetrics(bench)

        out: dict[str, Any] = {"method": args.method}
        if args.method == "sensorless":
            if truth is None:
                raise ValueError(
                    "modal sensorless AO needs a two-photon signal: the simulated rig computes "
                    "it; on a real rig call napari_reflao.sensorless.modal_sensorless(measure) "
                    "with your PMT signal"
                )
            from napari_reflao.sensorless import modal_sensorless

            def measure(c: Any) -> float:
                mic.display(c, None)
                return truth(c)[1]

            res = modal_sensorless(measure, 28, bias_rad=0.5, rounds=args.rounds)
            correction = res.correction_rad
            out.update(measurements=res.measurements, stacks_used=0)
        else:
            from napari_reflao.calibration import load_matrix
            from napari_reflao.correction import Corrector

            matrix = load_matrix(args.matrix) if args.matrix else None
            corr = Corrector.from_model(
                mic, args.model or ("network3" if args.guide_star else "network2"),
                mode="guide_star" if args.guide_star else "mirror", mapping=args.mapping,
                matrix=matrix,
            )
            z = args.z_offsets_um or None
            if args.closed_loop > 0:
                loop = corr.closed_loop(args.closed_loop, z_offsets_um=z)
                out.update(stacks_used=loop.stacks_used, iterations=loop.iterations,
                           predicted_residual_rms_rad=loop.residual_rms_rad)
            else:
                est = corr.correct(z)
                out.update(stacks_used=max(1, est.n_stacks))
            correction = corr.exc_rad
        out["correction_rad"] = [float(v) for v in correction]
        if truth is not None:
            (sb, tb), (sa, ta) = truth(np.zeros(28)), truth(correction)
            out.update(strehl_before=sb, strehl_after=sa, two_photon_before=tb,
                       two_photon_after=ta)
        out["elapsed_s"] = time.perf_counter() - t0
    finally:
        mic.close()
    if args.json:
        _print_json(out)
    else:
        print(f"correction ({out['method']}) displayed on the excitation half:")
        print("  Z2..Z28 rad: " + " ".join(f"{v:+.2f}" for v in out["correction_rad"][1:]))
        if "strehl_before" in out:
            print(f"  Strehl {out['strehl_before']:.3f} -> {out['strehl_after']:.3f}, "
                  f"two-photon signal {out['two_photon_before']:.3f} -> "
                  f"{out['two_photon_after']:.3f} (simulated rig)")
        print(f"  {out.get('stacks_used', 0)} focus stacks, "
              f"{out.get('measurements', 0)} metric measurements, {out['elapsed_s']:.1f} s")
    return EXIT_OK


# ----------------------------------------------------------------------------- calibrate
def _add_calibrate(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="SLM-half centring, or the excitation<->detection correspondence matrix",
        description=(
            "centre: move a centre-symmetric pattern on one SLM half until the reflected focus "
            "is point-symmetric (sets the SLM device's centre properties). matrix: display K "
            "random excitation modulations on a mirror, read them with a detection network "
            "(network3), fit the J x J matrix, save it (JSON) and its figure."
        ),
    )
    p.add_argument("what", choices=("centre", "matrix"))
    p.add_argument("--config", default=None, metavar="CFG",
                   help="Micro-Manager config (default mm_config/reflao_sim.cfg)")
    p.add_argument("--half", choices=("exc", "det"), default="exc", help="centre: which half")
    p.add_argument("--model", default="network3", metavar="M",
                   help="matrix: detection network (default network3)")
    p.add_argument("-k", "--modulations", type=int, default=200, metavar="K",
                   help="matrix: number of random modulations (default 200; the paper: 10000)")
    p.add_argument("--out", default="out/calibration", metavar="DIR",
                   help="matrix: folder for matrix.json and matrix.png (default out/calibration)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from dataclasses import asdict
    from pathlib import Path

    from napari_reflao.acquisition import from_config
    from napari_reflao.calibration import (
        centre_slm_half,
        matrix_figure,
        measure_correspondence,
        save_matrix,
    )
    from napari_reflao.demo import default_config_path

    mic = from_config(args.config if args.config is not None else default_config_path())
    try:
        if args.what == "centre":
            out: dict[str, Any] = asdict(centre_slm_half(mic, args.half))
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

            m, _, _ = measure_correspondence(mic, predict_det, args.modulations,
                                             n_modes=spec.n_modes)
            folder = Path(args.out)
            folder.mkdir(parents=True, exist_ok=True)
            path = save_matrix(m, folder / "matrix.json", {"model": str(args.model),
                                                           "modulations": args.modulations})
            matrix_figure(m, folder / "matrix.png")
            out = {"matrix": str(path), "figure": str(folder / "matrix.png"),
                   "diagonal": [float(v) for v in m.diagonal()]}
    finally:
        mic.close()
    if args.json:
        _print_json(out)
    else:
        for k, v in out.items():
            print(f"  {k:18s} {v}")
    return EXIT_OK


# ----------------------------------------------------------------------------- main
_SUBCOMMANDS: tuple[Callable[[Any], None], ...] = (
    _add_sensing, _add_stack, _add_simulate, _add_train, _add_evaluate, _add_demo,
    _add_correct, _add_calibrate,
)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reflao",
        description="napari-reflao: adaptive optics from reflected light (simulation, analysis).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="<command>")
    for add in _SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``reflao`` command line; returns the exit code.

    Parameters
    ----------
    argv
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 for bad input (one ``reflao <cmd>: error: ...`` line on stderr),
        130 when interrupted.
    """
    parser = _build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, --version, or an argparse usage error (already printed)
        if isinstance(exc.code, int):
            return exc.code
        return EXIT_OK if exc.code is None else EXIT_USAGE
    if args.command is None:
        parser.print_usage(sys.stderr)
        print("reflao: error: a command is required (see reflao --help)", file=sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except ValueError as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"reflao {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"reflao {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
