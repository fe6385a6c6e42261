"""``reflao train-uncertainty``: a calibrated variance head for a trained network."""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING

from napari_reflao.cli._common import (
    EXIT_OK,
    Progress,
    Subcommand,
    float_above,
    int_at_least,
    output_dir,
    output_file,
    print_json,
    progress_wanted,
)
from napari_reflao.network.spec import SHIPPED_MODELS

if TYPE_CHECKING:
    import argparse


def _train_uncertainty_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, metavar="M",
                   help="model directory or shipped name (" + ", ".join(SHIPPED_MODELS) + ")")
    p.add_argument("--out", required=True, metavar="DIR", type=output_dir("--out"),
                   help="work directory (cache, head, report)")
    p.add_argument("--samples", type=int_at_least(64), default=8192, metavar="N",
                   help="training samples of the head (default 8192)")
    p.add_argument("--calib-samples", type=int_at_least(32), default=2048, metavar="N",
                   help="calibration samples (the temperature; default 2048)")
    p.add_argument("--test-samples", type=int_at_least(32), default=2048, metavar="N",
                   help="held-out samples of the coverage report (default 2048)")
    p.add_argument("--steps", type=int_at_least(1), default=2500, metavar="S",
                   help="optimisation steps of the head (default 2500; seconds on a CPU)")
    p.add_argument("--rms-range", type=float_above(0), nargs=2, default=(0.05, 2.2),
                   metavar=("LO", "HI"),
                   help="per-sample aberration strength, rad RMS over Z2..ZJ, log-uniform "
                        "(default 0.05 2.2); see --model-distribution")
    p.add_argument("--model-distribution", action="store_true",
                   help="draw samples from the model's own training distribution instead")
    p.add_argument("--seed", type=int_at_least(0), default=7001, metavar="K",
                   help="seed of the samples (K, K+1, K+2 for the three splits; default 7001; "
                        "keep them apart from the model's training seeds)")
    p.add_argument("--attach", action="store_true",
                   help="also write the head into the model directory")
    p.add_argument("--keep-cache", action="store_true",
                   help="keep OUT/cache after a successful run (about 0.1 GB per 10 000 samples)")
    p.add_argument("--figure", default=None, metavar="F.png", type=output_file("--figure"),
                   help="write the reliability figure there")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _cmd_train_uncertainty(args: argparse.Namespace) -> int:
    """Attach a calibrated per-mode uncertainty (variance head) to a trained network.

    Train a small variance head on the penultimate features of a frozen network with a Gaussian
    negative log-likelihood of its errors on fresh simulated samples (the optics recorded in the
    model, strengths log-uniform over --rms-range), fit one temperature on a calibration split so
    that 68 % of its errors fall within +/- sigma, and report the coverage on a held-out split
    overall and per strength bin. Writes OUT/uncertainty.safetensors + uncertainty.json,
    OUT/uncertainty-report.json and, with --attach, the head into the model directory (load_model
    then attaches it; `reflao correct` uses it to leave alone what it cannot trust). Samples are
    cached under OUT/cache: an interrupted run continues where it stopped (a chunk cut short or
    of another run is made again, saying so on one line).
    """
    from napari_reflao.training._uncertainty import UncertaintyConfig, train_uncertainty

    lo, hi = args.rms_range
    if lo > hi:
        raise ValueError(f"--rms-range LO HI needs LO <= HI, got {lo:g} {hi:g}")
    cfg = UncertaintyConfig(
        n_train=args.samples, n_calib=args.calib_samples, n_test=args.test_samples,
        steps=args.steps, seed=args.seed,
        rms_range_rad=None if args.model_distribution else (lo, hi),
    )
    bars = {"train": ("samples (train)", "sample"), "calib": ("samples (calibration)", "sample"),
            "test": ("samples (held out)", "sample"), "head": ("head", "step")}
    show = progress_wanted(args)
    current: dict[str, Progress] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if stage not in current:
            for bar in current.values():
                bar.close()
            desc, unit = bars[stage]
            current[stage] = Progress(show, desc=desc, unit=unit)
        current[stage](done, total)

    def notice(line: str) -> None:  # one line on stderr: stdout keeps the results
        print(f"reflao train-uncertainty: {line}", file=sys.stderr, flush=True)

    try:
        res = train_uncertainty(args.model, args.out, cfg, attach=args.attach,
                                keep_cache=args.keep_cache, figure=args.figure,
                                progress=progress, notice=notice)
    finally:
        for bar in current.values():
            bar.close()
    rep = res.report
    if args.json:
        print_json({k: v for k, v in rep.items() if k != "history"}
                   | {"out": str(res.out), "attached": args.attach, "figure": args.figure})
        return EXIT_OK
    pct = 100 * rep["coverage_1sigma"]
    print(f"variance head for {rep['model']}: {rep['n']} held-out samples, coverage of "
          f"+/-1 sigma {pct:.1f} % (target 68.3 %), +/-2 sigma "
          f"{100 * rep['coverage_2sigma']:.1f} % (target 95.4 %); temperatures per mode "
          f"{min(rep['sigma_scale'][1:]):.2f}-{max(rep['sigma_scale'][1:]):.2f}")
    print(f"  NLL {rep['nll']:.3f} (a constant sigma per mode: {rep['nll_constant_sigma']:.3f})")
    print(f"  {'rad RMS':>11}  {'n':>5}  {'+/-1 sigma':>10}  {'RMS error':>9}  {'RMS sigma':>9}")
    for b in rep["per_bin"]:
        if not b.get("n"):
            continue
        print(f"  {b['rms_lo_rad']:>4g} - {b['rms_hi_rad']:<4g}  {b['n']:>5}  "
              f"{100 * b['coverage_1sigma']:>9.1f}%  {b['rms_error_rad']:>9.3f}  "
              f"{b['rms_sigma_rad']:>9.3f}")
    wall = rep["wall_time_s"]
    print(f"  {math.ceil(wall['total'])} s ({math.ceil(wall['samples'])} s rendering samples); "
          f"head: {res.out}" + (" (attached to the model)" if args.attach else ""))
    if args.figure is not None:
        print(f"  figure: {args.figure}")
    return EXIT_OK


COMMANDS = (
    Subcommand("train-uncertainty", _train_uncertainty_options, _cmd_train_uncertainty),
)
"""The subcommands of this group, in the order ``reflao --help`` lists them."""
