"""``reflao demo``, ``reflao correct`` and ``reflao calibrate``: a microscope, corrected.

Each drives the microscope of a Micro-Manager config (the simulated rig by default).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from napari_reflao.cli._common import (
    EXIT_OK,
    finite_float,
    float_above,
    float_at_least,
    int_at_least,
    output_dir,
    print_json,
)

if TYPE_CHECKING:
    import argparse


def register(subparsers: Any) -> None:
    """Add ``reflao demo``, ``correct`` and ``calibrate`` to the ``reflao`` parser, in this order.

    Parameters
    ----------
    subparsers
        What ``add_subparsers()`` of the ``reflao`` parser returned.
    """
    _add_demo(subparsers)
    _add_correct(subparsers)
    _add_calibrate(subparsers)


def _add_config_option(p: Any) -> None:
    p.add_argument("--config", default=None, metavar="CFG",
                   help="Micro-Manager config (default mm_config/reflao_sim.cfg)")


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
    p.add_argument("--scale", type=float_at_least(0), default=0.25, metavar="S",
                   help="layer strength: the paper's recipe times S (default 0.25)")
    p.add_argument("--layer-distance-um", type=float_above(0), default=500.0, metavar="L",
                   help="layer distance above the reflector, micrometres (default 500)")
    p.add_argument("--guide-star", action="store_true",
                   help="guide stars and beads in agarose (network3) instead of a mirror")
    p.add_argument("--model", default=None, metavar="M",
                   help="model file or shipped name (default network2, or network3)")
    _add_config_option(p)
    p.add_argument("--z-offsets-um", type=finite_float, nargs="*", default=[-2.0, 0.0, 2.0],
                   metavar="Z", help="reflector positions whose predictions are averaged "
                   "(default -2 0 2; none: one stack at focus)")
    p.add_argument("--out", default="out/demo", metavar="DIR", type=output_dir("--out"),
                   help="figures (default out/demo)")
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
            f"  figures            {', '.join(res.figures) or '-'}\n"
            f"  elapsed            {res.elapsed_s:.1f} s"
        )
    return EXIT_OK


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
    _add_config_option(p)
    p.add_argument("--method", choices=("network", "sensorless"), default="network")
    p.add_argument("--model", default=None, metavar="M",
                   help="model file or shipped name (default network2, or network3)")
    p.add_argument("--guide-star", action="store_true",
                   help="guide-star mode: detection prediction mapped to the excitation path")
    p.add_argument("--mapping", choices=("point", "matrix", "mirror"), default="point",
                   help="guide-star mapping (docs/correction.md; default point)")
    p.add_argument("--matrix", default=None, metavar="FILE",
                   help="correspondence matrix for --mapping matrix (reflao calibrate matrix)")
    p.add_argument("--z-offsets-um", type=finite_float, nargs="*", default=None, metavar="Z",
                   help="average the predictions of stacks at these reflector offsets")
    p.add_argument("--closed-loop", type=int_at_least(0), default=0, metavar="N",
                   help="up to N closed-loop iterations (default 0: one correction)")
    p.add_argument("--rounds", type=int, default=2, metavar="R",
                   help="--method sensorless: rounds of 2N+1 measurements (default 2)")
    p.add_argument("--sample-seed", type=int, default=None, metavar="K",
                   help="simulated rig: first put a random layer (seed K) on the bench")
    p.add_argument("--sample-scale", type=float_at_least(0), default=0.25, metavar="S",
                   help="simulated rig: strength of that layer (recipe x S, default 0.25)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_correct)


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


def _cmd_correct(args: argparse.Namespace) -> int:
    import time

    t0 = time.perf_counter()
    mic = _open_microscope(args.config)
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
            from napari_reflao.truth import BenchTruth

            truth = BenchTruth(bench)

        out: dict[str, Any] = {"method": args.method}
        if args.method == "sensorless":
            if truth is None:
                raise ValueError(
                    "modal sensorless AO needs a two-photon signal: the simulated rig computes "
                    "it; on a real rig call napari_reflao.correction.modal_sensorless(measure) "
                    "with your PMT signal"
                )
            from napari_reflao.correction import modal_sensorless

            def measure(c: Any) -> float:
                mic.display(c, None)
                return truth(c).two_photon

            res = modal_sensorless(measure, 28, bias_rad=0.5, rounds=args.rounds)
            correction = res.correction_rad
            out.update(measurements=res.measurements, stacks_used=0)
        else:
            from napari_reflao.correction import Corrector, load_matrix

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
            before, after = truth(None), truth(correction)
            out.update(strehl_before=before.strehl, strehl_after=after.strehl,
                       two_photon_before=before.two_photon, two_photon_after=after.two_photon)
        out["elapsed_s"] = time.perf_counter() - t0
    finally:
        mic.close()
    if args.json:
        print_json(out)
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
    _add_config_option(p)
    p.add_argument("--half", choices=("exc", "det"), default="exc", help="centre: which half")
    p.add_argument("--model", default="network3", metavar="M",
                   help="matrix: detection network (default network3)")
    p.add_argument("-k", "--modulations", type=int, default=200, metavar="K",
                   help="matrix: number of random modulations (default 200; the paper: 10000)")
    p.add_argument("--out", default="out/calibration", metavar="DIR", type=output_dir("--out"),
                   help="matrix: folder for matrix.json and matrix.png (default out/calibration)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from dataclasses import asdict
    from pathlib import Path

    from napari_reflao.correction import centre_slm_half, measure_correspondence, save_matrix
    from napari_reflao.figures import matrix_figure

    mic = _open_microscope(args.config)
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
        print_json(out)
    else:
        for k, v in out.items():
            print(f"  {k:18s} {v}")
    return EXIT_OK


