"""``reflao simulate``: a training dataset into a resumable zarr store."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

from napari_reflao.cli._common import (
    EXIT_OK,
    command_record,
    float_at_least,
    given_options,
    output_dir,
    print_json,
    progress_bar,
    simulator_parts,
)

# numpy, not torch: the datasets package imports torch only for its torch Dataset, on first use
from napari_reflao.datasets import DATASET_KINDS

if TYPE_CHECKING:
    import argparse


def register(subparsers: Any) -> None:
    """Add ``reflao simulate`` to the ``reflao`` parser, in this order.

    Parameters
    ----------
    subparsers
        What ``add_subparsers()`` of the ``reflao`` parser returned.
    """
    _add_simulate(subparsers)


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
    p.add_argument("--kind", required=True, choices=DATASET_KINDS,
                   help="independent (Network 1), coupled (Network 2) or detection (Network 3)")
    p.add_argument("-n", "--n-samples", dest="n_samples", type=int, required=True, metavar="N",
                   help="samples in the dataset")
    p.add_argument("--out", required=True, metavar="PATH", type=output_dir("--out"),
                   help="directory of the zarr store")
    p.add_argument("--scale", type=float_at_least(0), default=0.25, metavar="S",
                   help="recipe scale (1 = the paper's 1.5 pi / n, needs --pupil-size 384-512; "
                        "default 0.25)")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="dataset seed (default 0)")
    p.add_argument("--modes", type=int, default=28, metavar="J",
                   help="Zernike modes per path, Z1..ZJ (default 28)")
    p.add_argument("--coupling", type=float_at_least(0), default=0.3, metavar="C",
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
    from pathlib import Path

    from napari_reflao.acquisition import from_config

    if not Path(config).is_file():
        raise ValueError(f"config file {config} does not exist")
    return from_config(config)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from napari_reflao.datasets import generate_dataset

    options: dict[str, Any] = {}
    acquisition = None
    if args.backend == "devices":
        direct_only = given_options(args, "--pupil-size", "--camera-size", "--ideal",
                                    "--noiseless")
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
        options.update(simulator_parts(args))

    bar: Any = None
    show_bar = not args.json and sys.stderr.isatty()

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if not show_bar:
            return
        if bar is None:
            bar = progress_bar(total=total, initial=done, unit="sample", desc="simulate")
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
        if acquisition is not None:  # unload the devices the config loaded
            acquisition.close()
    out = report.to_dict()
    if args.json:
        out["command"] = command_record(args)
        print_json(out)
    else:
        print(
            f"{out['path']}: {out['n_completed']}/{out['n_samples']} samples ({args.kind}); "
            f"{out['n_generated']} generated in {out['elapsed_s']:.1f} s "
            f"({out['samples_per_s']:.0f} samples/s)"
        )
    return EXIT_OK


