"""``reflao simulate`` and ``reflao check``: training datasets in resumable zarr stores.

``simulate`` generates (``--resume``: continues, ``--repair``: re-renders damaged chunks of) a
store; ``check`` walks a whole store and says whether every chunk is present and decodes.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

from napari_reflao.cli._common import (
    EXIT_OK,
    EXIT_USAGE,
    Progress,
    Subcommand,
    add_simulator_options,
    command_record,
    float_at_least,
    given_options,
    int_at_least,
    output_dir,
    print_json,
    progress_wanted,
    simulator_parts,
)

# numpy, not torch: the datasets package imports torch only for its torch Dataset, on first use
from napari_reflao.datasets import DATASET_KINDS

if TYPE_CHECKING:
    import argparse


def _simulate_options(p: argparse.ArgumentParser) -> None:
    # required unless --repair (checked in _cmd_simulate, with argparse's message)
    p.add_argument("--kind", default=None, choices=DATASET_KINDS,
                   help="independent (Network 1), coupled (Network 2) or detection (Network 3); "
                        "required unless --repair")
    p.add_argument("-n", "--n-samples", dest="n_samples", type=int_at_least(1), default=None,
                   metavar="N",
                   help="samples in the dataset; required unless --repair")
    p.add_argument("--out", required=True, metavar="PATH", type=output_dir("--out"),
                   help="directory of the zarr store")
    p.add_argument("--scale", type=float_at_least(0), default=0.25, metavar="S",
                   help="recipe scale (1 = the paper's 1.5 pi / n, needs --pupil-size 384-512; "
                        "default 0.25)")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="K",
                   help="dataset seed (default 0)")
    p.add_argument("--modes", type=int_at_least(2), default=28, metavar="J",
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
    p.add_argument("--chunk-size", type=int_at_least(1), default=None, metavar="C",
                   help="samples per store chunk, one atomic append "
                        "(default 128; on resume the store's)")
    add_simulator_options(p, "direct backend: ")
    add_draw_options(p)
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the store at --out from its completed samples")
    again.add_argument("--overwrite", action="store_true",
                       help="replace an existing store at --out")
    p.add_argument("--repair", action="store_true",
                   help="with --resume (implied): first re-render the damaged chunks and rebuild "
                        "damaged metadata of the store at --out (reflao check lists them); "
                        "without --kind and -n, repair only, with the store's own parameters "
                        "(a devices store needs --config)")
    p.add_argument("--scheduler", default=None, metavar="S",
                   help="direct backend: render the chunks on Dask workers (pip install "
                        "\"napari-reflao[dask]\"): local (one worker process per two cores), "
                        "local:N (N worker processes) or a scheduler address tcp://HOST:PORT; "
                        "this process writes the store (byte-identical to a run without)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (path, counts, timings) and no progress bar")


def _acquisition_from_config(config: str) -> tuple[Any, str]:
    """The devices backend's acquisition object from a Micro-Manager config, and its path.

    ``config`` is a path or a shipped config's file name (``reflao_sim.cfg``); the path is
    where it was found (what the store records, with its hash).
    """
    from napari_reflao.acquisition import from_config
    from napari_reflao.devices import find_config

    found = find_config(config)
    if found is None:
        raise ValueError(f"config file {config} does not exist (`reflao config` lists the "
                         "shipped ones)")
    return from_config(found), str(found)


def _cmd_simulate(args: argparse.Namespace) -> int:
    """Generate a training dataset (focus stacks + SLM coefficients) into a zarr store.

    Draw random excitation/detection modulations (the paper's recipe) and record the three-plane
    focus stack of each, into a resumable zarr v3 store (docs/datasets.md). --backend direct renders
    with the forward model (default optics: 128 px pupil, 192 px cameras, typical imperfections,
    mirror, camera noise on); --backend devices drives the microscope of a Micro-Manager config. An
    interrupted run keeps every completed chunk; run again with --resume to finish it. A damaged
    store (see `reflao check`): --resume --repair re-renders exactly its damaged chunks from (seed,
    index); without --kind and -n it reads everything from the store and only repairs. --scheduler
    renders the chunks on Dask workers (local:N, or tcp://HOST:PORT of a running cluster) while
    this process writes the store, byte-identical to a run without. One run writes a store at a
    time: a second is refused, naming the first.
    """
    from napari_reflao.datasets import generate_dataset

    if args.repair and args.overwrite:
        raise ValueError("--repair re-renders the damaged chunks of the store at --out, "
                         "--overwrite replaces it: give one of them")
    missing = [o for o, v in (("--kind", args.kind), ("-n/--n-samples", args.n_samples))
               if v is None]
    if args.repair and len(missing) == 2:
        return _repair_only(args)
    if missing:
        raise ValueError(f"the following arguments are required: {', '.join(missing)} "
                         "(see reflao simulate --help)")

    options: dict[str, Any] = {}
    acquisition = None
    if args.backend == "devices":
        direct_only = given_options(args, "--pupil-size", "--camera-size", "--ideal",
                                    "--noiseless", "--rig")
        if direct_only:
            raise ValueError(f"{', '.join(direct_only)}: direct backend only; the config "
                             "defines the devices' optics")
        if args.config is None:
            raise ValueError("--backend devices needs --config CFG (a Micro-Manager config file)")
        acquisition, config = _acquisition_from_config(args.config)
        options.update(acquisition=acquisition, config=config)
    else:
        if args.config is not None:
            raise ValueError("--config is only used with --backend devices")
        options.update(simulator_parts(args))

    try:
        with Progress(progress_wanted(args), desc="simulate", unit="sample",
                      leave=True) as progress:
            report = generate_dataset(
                args.out, kind=args.kind, n_samples=args.n_samples, scale=args.scale,
                seed=args.seed, n_modes=args.modes, coupling=args.coupling,
                draw=draw_from_args(args), batch_size=args.batch_size,
                chunk_size=args.chunk_size, backend=args.backend,
                resume=args.resume or args.repair, overwrite=args.overwrite,
                repair=args.repair, scheduler=args.scheduler, progress=progress, **options,
            )
    except KeyboardInterrupt:
        print(f"reflao simulate: completed chunks are kept in {args.out}; "
              "run again with --resume to finish", file=sys.stderr)
        raise
    finally:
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
        if args.repair:
            print(f"  {_repaired_text(report)}")
    return EXIT_OK


def _repair_only(args: argparse.Namespace) -> int:
    """``simulate --repair --out STORE`` without --kind / -n: repair with the store's parameters."""
    from napari_reflao.datasets import repair_store

    not_here = given_options(args, "--pupil-size", "--camera-size", "--ideal", "--noiseless",
                             "--rig", "--chunk-size", "--strength", "--spectra", "--near-zero")
    if not_here:
        raise ValueError(f"{', '.join(not_here)}: a repair reads the optics and the layout from "
                         "the store; give --kind and -n to repair and then continue a store")
    acquisition, config = None, None
    if args.config is not None:  # a devices store: re-acquire on this microscope
        acquisition, config = _acquisition_from_config(args.config)
    try:
        with Progress(progress_wanted(args), desc="repair", unit="sample") as progress:
            report = repair_store(args.out, acquisition=acquisition, config=config,
                                  scheduler=args.scheduler, progress=progress)
    finally:
        if acquisition is not None:
            acquisition.close()
    if args.json:
        out = report.to_dict()
        out["command"] = command_record(args)
        print_json(out)
    else:
        print(f"{report.path}: {_repaired_text(report)}; {report.n_completed}/"
              f"{report.n_samples} samples ({report.kind}), {report.elapsed_s:.1f} s")
    return EXIT_OK


def _repaired_text(report: Any) -> str:
    """What a repair redid, in words: chunks and their samples, rebuilt metadata."""
    parts = []
    relabelled = set(report.relabelled_chunks)
    rendered = [k for k in report.repaired_chunks if k not in relabelled]
    for what, ks in (("re-rendered", rendered), ("rewrote the labels of", sorted(relabelled))):
        if ks:
            plural = "s" if len(ks) > 1 else ""
            parts.append(f"{what} chunk{plural} {', '.join(str(k) for k in ks)}")
    if parts:
        parts[-1] += f" ({report.n_repaired} samples)"
    if report.repaired_metadata:
        parts.append("rebuilt " + ", ".join(f"{name}/zarr.json"
                                            for name in report.repaired_metadata))
    return "repaired: " + "; ".join(parts) if parts else "nothing to repair"


def _check_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("store", metavar="STORE", help="directory of the zarr store")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (ok, problems, bad chunks, the repair command)")


_MAX_LISTED = 20  # damaged files listed under the summary (the JSON has them all)


def _cmd_check(args: argparse.Namespace) -> int:
    """Verify a dataset store: every chunk present and decoding (exit 2 if damaged).

    Walk a whole dataset store (reading and decoding all its data once, about as long as an epoch):
    the attributes, each array's metadata, every counted chunk of images and coefficients present,
    decoding to the right shape and type, every sample written, coefficients finite and equal to
    the labels (seed, index) gives (a chunk of labels from another store is found). Prints one
    line, 'all present and decoding' or the damage and the command that repairs it (reflao simulate
    --resume --repair), then every damaged file. Exit code 0 for a sound store, 2 for a damaged one.
    """
    from napari_reflao.datasets import verify_store

    with Progress(progress_wanted(args), desc="check", unit="chunk") as progress:
        report = verify_store(args.store, progress=progress)
    if args.json:
        out = report.to_dict()
        out["command"] = command_record(args)
        print_json(out)
    else:
        print(report.summary())
        if len(report.problems) > 1:
            for problem in report.problems[:_MAX_LISTED]:
                print(f"  {problem}")
            if len(report.problems) > _MAX_LISTED:
                print(f"  ... and {len(report.problems) - _MAX_LISTED} more (--json lists all)")
    return EXIT_OK if report.ok else EXIT_USAGE


# ----------------------------------------------------------------------------- range draws
def add_draw_options(p: Any, what: str = "") -> None:
    """Add ``--strength``, ``--spectra`` and ``--near-zero`` (a :class:`Draw`) to a parser.

    Parameters
    ----------
    p
        An ``argparse`` parser.
    what
        Prefix of the help texts (e.g. ``"on the fly: "``).
    """
    p.add_argument("--strength", default=None, metavar="S",
                   help=f"{what}RMS wavefront of each sample: recipe (the paper's recipe at "
                        "--scale, one fixed norm; default), fixed:R or log-uniform:LOW:HIGH "
                        "(radians, e.g. log-uniform:0.05:3)")
    p.add_argument("--spectra", default=None, metavar="LIST",
                   help=f"{what}with a --strength range: spectra drawn with equal probability, "
                        "comma-separated from recipe, smooth, tissue (default recipe)")
    p.add_argument("--near-zero", type=float_at_least(0), default=None, metavar="F",
                   help=f"{what}with a --strength range: share F of the samples with an RMS "
                        "below 0.1 rad (a closed loop's residuals; default 0)")


def draw_from_args(args: argparse.Namespace) -> Any:
    """The :class:`~napari_reflao.datasets.Draw` of ``--strength --spectra --near-zero``.

    ``None`` when none of them was given (the recipe, or what a store or model records).
    """
    from napari_reflao.datasets import Draw

    if args.strength is None and args.spectra is None and args.near_zero is None:
        return None
    if args.strength is None:
        raise ValueError("--spectra and --near-zero need --strength (e.g. log-uniform:0.05:3)")
    return Draw.parse(args.strength, args.spectra, args.near_zero or 0.0)


COMMANDS = (
    Subcommand("simulate", _simulate_options, _cmd_simulate),
    Subcommand("check", _check_options, _cmd_check),
)
"""The subcommands of this group, in the order ``reflao --help`` lists them."""
