"""``reflao train`` and ``reflao evaluate``: the networks, trained and measured."""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, Any

from napari_reflao.cli._common import (
    EXIT_OK,
    Progress,
    Subcommand,
    add_simulator_options,
    check_output_dir,
    command_record,
    float_above,
    float_at_least,
    float_between,
    given_options,
    int_at_least,
    is_rank0,
    output_dir,
    output_file,
    print_json,
    progress_bar,
    progress_wanted,
    simulator_parts,
    torch_device,
)
from napari_reflao.cli._data import add_draw_options, draw_from_args

# the torch-free part of napari_reflao.network: the presets, without the networks
from napari_reflao.network.spec import PRESET_KINDS, PRESETS, SHIPPED_MODELS

SHIPPED = ", ".join(SHIPPED_MODELS)

if TYPE_CHECKING:
    import argparse


def _train_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", required=True, choices=PRESETS,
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
    p.add_argument("--width", type=int_at_least(1), default=None, metavar="W",
                   help="--arch resnet: channels of the first stage (default 32)")
    p.add_argument("--epochs", type=int_at_least(1), default=10, metavar="E",
                   help="maximum epochs (default 10)")
    p.add_argument("--batch-size", type=int_at_least(1), default=64, metavar="B",
                   help="samples per step and process (default 64)")
    p.add_argument("--lr", type=float_above(0), default=1e-4, metavar="LR",
                   help="Adam learning rate (default 1e-4, the paper's)")
    p.add_argument("--lr-decay", type=float_above(0), default=1.0, metavar="G",
                   help="multiply the learning rate by G every epoch (0 < G <= 1; default 1: "
                   "constant; may change on --resume)")
    p.add_argument("--lr-decay-start", type=int_at_least(0), default=0, metavar="E",
                   help="epochs 0..E train at --lr, decay starts after epoch E (default 0)")
    p.add_argument("--min-lr", type=float, default=0.0, metavar="LR",
                   help="floor of the decayed learning rate (default 0)")
    p.add_argument("--patience", type=int_at_least(0), default=5, metavar="P",
                   help="stop after P epochs without validation improvement (0: never; default 5)")
    p.add_argument("--steps-per-epoch", type=int_at_least(1), default=None, metavar="S",
                   help="steps per epoch (default: one pass over the store; 1000 on the fly)")
    p.add_argument("--checkpoint-every", type=int_at_least(1), default=None, metavar="K",
                   help="also checkpoint every K steps (default: every epoch only)")
    p.add_argument("--val-fraction", type=float_above(0), default=0.1, metavar="F",
                   help="--data: fraction of the store held out for validation (default 0.1)")
    p.add_argument("--val-size", type=int_at_least(1), default=1024, metavar="N",
                   help="--on-the-fly: validation samples, rendered once (default 1024)")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="K",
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
    p.add_argument("--ema", type=float_between(0, 1), default=None, metavar="D",
                   help="keep a moving average of the weights, decay D per step (e.g. 0.999: "
                        "about the last 1000 steps); validation and the saved models use it")
    _add_simulator_options(p)
    p.add_argument("--out", default=None, metavar="DIR", type=output_dir("--out"),
                   help="run directory (default runs/<preset>-<arch>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object at the end and no progress")


def _add_simulator_options(p: Any) -> None:
    """Options of the on-the-fly simulator (train --on-the-fly)."""
    p.add_argument("--modes", type=int, default=None, metavar="J",
                   help="on the fly: Zernike modes per path, Z1..ZJ (default 28)")
    p.add_argument("--scale", type=float_at_least(0), default=None,
                   metavar="S", help="on the fly: recipe scale (default 0.25; 1 = the paper's "
                                     "literal recipe, needs a finer --pupil-size)")
    add_simulator_options(p, "on the fly: ", "192: the network input")
    add_draw_options(p, "on the fly: ")


def _cmd_train(args: argparse.Namespace) -> int:
    """Train a network (paper CNN or ResNet) on a dataset store or on the fly.

    Train Network 1, 2 or 3 of the paper (MAE loss, Adam, learning rate 1e-4 by default) on a zarr
    dataset store (--data, see `reflao simulate`) or on samples drawn on the fly from the simulator
    (--on-the-fly; a fixed validation set is rendered once). Writes OUT/checkpoint.safetensors every
    epoch, the best model by validation MAE to OUT/model/ (model.safetensors + model.json) and
    OUT/history.json. An interrupted run continues exactly with --resume. Several processes or GPUs:
    torchrun --nproc-per-node K -m napari_reflao.cli train ... (docs/networks.md).
    """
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

    torch_device(args.device)  # a device this torch has, before any work
    arch_options: dict[str, Any] = {}
    if args.padding is not None:
        if args.arch != "paper":
            raise ValueError("--padding applies to --arch paper only")
        arch_options["padding"] = args.padding
    if args.width is not None:
        if args.arch != "resnet":
            raise ValueError("--width applies to --arch resnet only")
        arch_options["width"] = args.width
    kind = PRESET_KINDS[args.preset]
    if args.on_the_fly:
        data: Any = SimulatorSource(
            kind, 28 if args.modes is None else args.modes,
            scale=0.25 if args.scale is None else args.scale, seed=args.seed,
            val_size=args.val_size, draw=draw_from_args(args), **simulator_parts(args),
        )
        if not data.draw.is_recipe and not args.resume:
            # every sample the run will draw, before the first step (a range draw's strongest
            # samples may need a finer pupil grid: refused here, naming it, not hours in)
            import os

            steps = args.steps_per_epoch or 1000
            world = int(os.environ.get("WORLD_SIZE", "1"))
            data.check_sampling(args.val_size + args.epochs * steps * args.batch_size * world)
    else:
        given = given_options(args, "--modes", "--scale", "--pupil-size", "--camera-size",
                              "--ideal", "--noiseless", "--rig", "--strength", "--spectra",
                              "--near-zero")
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
    check_output_dir(out)  # the default too (--out was checked when parsed)
    talk = is_rank0() and not args.json
    bar: Any = None
    done: Any = None
    try:
        for event in train(config, data, out, resume=args.resume):
            if isinstance(event, StepProgress) and talk and progress_wanted(args):
                if bar is None:
                    bar = progress_bar(total=event.steps_per_epoch, initial=event.step - 1,
                                       unit="step", desc=f"epoch {event.epoch + 1}/{config.epochs}",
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
        if is_rank0():
            print(f"reflao train: the last checkpoint is kept in {out}; run again with --resume "
                  "to continue", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
    assert done is not None
    if not is_rank0():
        return EXIT_OK
    summary = {
        "out": str(out), "model": done.model_path, "checkpoint": done.checkpoint_path,
        "preset": args.preset, "architecture": args.arch, "kind": kind,
        "epochs_completed": done.epochs_completed, "global_step": done.global_step,
        "best_val_mae_rad": done.best_val_mae_rad if math.isfinite(done.best_val_mae_rad) else None,
        "stopped_early": done.stopped_early, "history": done.history,
    }
    if args.json:
        summary["command"] = command_record(args)
        print_json(summary)
    else:
        best = summary["best_val_mae_rad"]
        print(f"best validation MAE {best:.4f} rad; model: {done.model_path}" if best is not None
              else f"nothing trained; run directory {out}")
    return EXIT_OK


def _evaluate_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, metavar="M",
                   help=f"model directory or file, or a shipped model name ({SHIPPED})")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="D", help="zarr dataset store of held-out samples")
    src.add_argument("--simulate", type=int_at_least(1), metavar="N",
                     help="render N held-out samples with the model's recorded optics")
    p.add_argument("--seed", type=int_at_least(0), default=1, metavar="K",
                   help="seed of --simulate's samples and of the random pairing (default 1; "
                        "keep it apart from the training seed)")
    p.add_argument("--limit", type=int_at_least(1), default=None, metavar="N",
                   help="--data: evaluate the first N samples only")
    p.add_argument("--batch-size", type=int_at_least(1), default=64, metavar="B",
                   help="samples per forward pass (default 64)")
    p.add_argument("--device", default=None, metavar="DEV", help="cpu, cuda... (default cpu)")
    p.add_argument("--figure", default=None, metavar="F.png", type=output_file("--figure"),
                   help="write the error histograms to this image (its folder must exist)")
    add_draw_options(p, "--simulate: ")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    """Error of a trained network on held-out data (MAE vs random pairing, per parity).

    Per-sample mean absolute error (radians, modes Z2..ZJ) of a model's excitation and detection
    predictions on held-out data, against the error of a random pairing of predictions and targets
    (the paper's histograms), per mode and per inversion parity. --model is a model directory
    (OUT/model of `reflao train`) or a shipped model (listed under --model); --data a zarr store, or
    --simulate N renders N fresh samples with the optics recorded in the model.
    """
    import torch

    from napari_reflao.evaluation import evaluate_model
    from napari_reflao.figures import histogram_figure
    from napari_reflao.network import load_model, resolve_model_path

    torch_device(args.device)  # a device this torch has, before any work
    path = resolve_model_path(args.model)
    draw = draw_from_args(args)
    if draw is not None and args.simulate is None:
        raise ValueError("--strength, --spectra and --near-zero: only with --simulate (a store "
                         "records how its samples were drawn)")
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
        spectra = _store_spectra(store, n)
    else:
        from napari_reflao.training import SimulatorSource

        if not spec.optical_params.get("optics"):
            raise ValueError(f"{path} records no optics to simulate with; pass --data STORE")
        sim = SimulatorSource.from_optical_params(
            spec.optical_params, spec.kind, spec.n_modes, seed=args.seed, val_size=args.simulate,
            **({} if draw is None else {"draw": draw}),
        )
        sim.setup(torch.device(args.device or "cpu"), 0, 1)
        n = args.simulate
        # sim.val_batches(B) renders all N samples before the first batch: render each batch
        # when it is needed instead (the same samples 0..N-1), so the bar moves while it works
        batches = (sim.render(s, min(args.batch_size, n - s))
                   for s in range(0, n, args.batch_size))
        data_kind = spec.kind
        info["data"] = {"simulated": args.simulate, "seed": args.seed,
                        "draw": sim.draw.to_plain()}
        spectra = sim.spectra(0, n)
    with Progress(progress_wanted(args), desc="evaluate", unit="sample") as progress:
        report = evaluate_model(model, spec, _counted(batches, n, progress),
                                batch_size=args.batch_size, seed=args.seed,
                                data_kind=data_kind, info=info, spectra=spectra)
    if args.figure is not None:
        histogram_figure(report, args.figure)
    d = report.to_dict()
    if args.figure is not None:
        d["figure"] = args.figure
    if args.json:
        print_json(d)
    else:
        print(f"{report.n_samples} samples ({data_kind}), model {path} "
              f"({spec.preset or spec.kind}, {spec.architecture}); "
              f"mean absolute error per sample over Z2..Z{spec.n_modes}, in radians")
        print(f"  {'path':4}  {'MAE':>7}  {'median':>7}  {'random':>7}  {'zero':>7}  "
              f"{'even m':>7}  {'odd m':>7}")
        for name in ("exc", "det"):
            if d[f"mae_{name}"] is None:
                continue
            print(f"  {name:4}  {_fmt(d[f'mae_{name}'])}  {_fmt(d[f'median_mae_{name}'])}  "
                  f"{_fmt(d[f'random_pairing_mae_{name}'])}  "
                  f"{_fmt(d[f'zero_prediction_mae_{name}'])}  "
                  f"{_fmt(d[f'mae_even_{name}'])}  {_fmt(d[f'mae_odd_{name}'])}")
        print("  random: each prediction against another sample's target; zero: predicting "
              "no aberration")
        _print_strata(report)
        if args.figure is not None:
            print(f"  figure: {args.figure}")
    return EXIT_OK


def _store_spectra(store: Any, n: int) -> Any:
    """Spectrum of samples ``0 .. n-1`` of a store, re-drawn from its seed and draw (or None)."""
    import numpy as np

    from napari_reflao.datasets import Draw, draw_spectra

    a = store.attrs
    draw = Draw.from_plain(a.get("draw"))
    if draw.is_recipe:
        return np.full((n, 2), "recipe")
    if a.get("seed") is None:
        return None
    return draw_spectra(a["kind"], int(a["seed"]), 0, n, store.n_modes,
                        float(a.get("scale", 1.0)), float(a.get("coupling", 0.3)), draw)


def _print_strata(report: Any) -> None:
    """The stratified MAE table (strength bins, then spectra) of each path."""
    for p in report.paths():
        strata = p.strata or {}
        rows = [(_bin_label(st), st) for st in strata.get("rms", [])]
        rows += list(strata.get("spectrum", {}).items())
        if len(rows) < 2:
            continue
        print(f"  strata of {p.path}, by target RMS (rad) and spectrum; random pairing within "
              "each")
        print(f"    {'stratum':10}  {'n':>5}  {'MAE':>7}  {'median':>7}  {'random':>7}  "
              f"{'zero':>7}")
        for tag, st in rows:
            print(f"    {tag:10}  {st['n']:5d}  {_fmt(st['mae'])}  {_fmt(st['median_mae'])}  "
                  f"{_fmt(st['random_pairing_mae'])}  {_fmt(st['zero_prediction_mae'])}")


def _bin_label(stratum: dict[str, Any]) -> str:
    """``"0.25-0.5"``: a strength bin's edges in radians (``inf`` for the open last bin)."""
    hi = stratum["high_rad"]
    return f"{stratum['low_rad']:g}-{'inf' if hi is None else f'{hi:g}'}"


def _fmt(v: float | None) -> str:
    """Radians to the milliradian (a network's errors are 0.05-1 rad), or ``-``."""
    return f"{v:7.3f}" if v is not None else f"{'-':>7}"


def _counted(batches: Any, total: int, progress: Any) -> Any:
    """``batches``, reporting ``progress(samples_done, total)`` as each one is taken."""
    progress(0, total)
    done = 0
    for images, coeffs in batches:
        yield images, coeffs
        done += len(images)
        progress(min(done, total), total)


COMMANDS = (
    Subcommand("train", _train_options, _cmd_train),
    Subcommand("evaluate", _evaluate_options, _cmd_evaluate),
)
"""The subcommands of this group, in the order ``reflao --help`` lists them."""
