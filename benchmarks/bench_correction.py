"""Correction from reflected light against modal sensorless AO, on the simulated rig (issue 5).

Usage::

    python benchmarks/bench_correction.py [--n 20] [--first-seed 5000] [--rounds 4]
        [--mirror-model network2] [--guide-model network3] [--cases even layer guide loop]
        [--crb-seeds 3] [--json benchmarks/results/correction.json]

Everything runs through ``mm_config/reflao_sim.cfg`` in UniMMCore (the devices, the SLM's settle
time, camera noise), on held-out sample aberrations: bench seeds ``first_seed ..
first_seed + n - 1`` of the paper's recipe at scale 0.25 (1.5 rad RMS), never used for training
(training draws come from ``SeedSequence(11 or 12, spawn_key=(i,))``). Cases:

``even``
    Mirror mode, a pupil-plane sample aberration of even modes only (``AberrationParity Even``:
    a mirror doubles them, the only ones it shows), beads on a mirror, network 2.
``layer``
    Mirror mode, all modes in a layer 0.5 mm above the mirror (the paper's planar sample),
    network 2; residual per parity and the Cramer-Rao bound of the sensing analysis
    (``--crb-seeds`` samples, one stack and three).
``guide``
    Guide-star mode: guide stars and beads in agarose under the same layer, network 3, the
    point-scatterer mapping.
``loop``
    One closed-loop iteration: snap the 3 cameras + predict + display (SLM settle included),
    median over 30 iterations on the ``layer`` sample.

Ours, in every case (``OURS``): one shot from 1 stack; one shot from 3 stacks (z = -2, 0, +2
um, predictions averaged as in the paper); the closed loop of at most 3 iterations of 1 stack.

The baseline, in the same run and on the same aberrations, is classical modal sensorless AO
(:func:`napari_reflao.correction.modal_sensorless`: Z4..Z28, ``2N + 1`` = 51 measurements per
round plus the accept check, bias ``--bias-rad`` (1 rad), parabola on the log signal) with the
two-photon signal of a fluorescent plane as the metric, one two-photon frame per measurement,
for ``--rounds`` rounds. "frames to match" is the number of measurements after which sensorless
first reaches the Strehl ratio of our correction (``null`` if it never does within the rounds
run). Strehl ratios and two-photon signals are computed with the bench's true optics. Wall times
are this machine's simulation times; on a rig a two-photon frame takes 0.1-1 s, a camera frame
milliseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
Z_OFFSETS_UM = (-2.0, 0.0, 2.0)
OURS: dict[str, tuple[float, ...] | int | None] = {
    "ours_1stack": None,               # one shot from one stack (3 camera frames)
    "ours_3stacks": Z_OFFSETS_UM,      # one shot, predictions of 3 mirror positions averaged
    "ours_loop3": 3,                   # closed loop, <= 3 iterations of one stack each
}


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def _quartiles(xs: list[float]) -> list[float]:
    return [float(q) for q in np.quantile(xs, [0.25, 0.75])] if xs else []


def _parity_rms(residual: np.ndarray) -> tuple[float, float, float]:
    from napari_reflao.optics import parity_vector

    par = parity_vector(residual.size)
    r = residual[1:]
    p = par[1:]
    return (float(np.linalg.norm(r)), float(np.linalg.norm(r[p > 0])),
            float(np.linalg.norm(r[p < 0])))


class FineWhenNeeded:
    """Bench truth that falls back to a 256 px pupil for patterns 128 px cannot sample.

    Sensorless steps can pile up to phase slopes above pi per pupil pixel at N = 128; a real SLM
    displays them (wrapped) and the simulator refuses them (``PhaseStepError``), so those few
    patterns are evaluated on a finer grid with the same optics.
    """

    def __init__(self, bench: Any) -> None:
        from napari_reflao.truth import BenchTruth

        self.coarse = BenchTruth(bench)
        self.bench = bench
        self.fine: Any = None
        self.n_fine = 0

    def __call__(self, exc_rad: Any) -> tuple[float, float]:
        from napari_reflao.optics import PhaseStepError
        from napari_reflao.truth import BenchTruth

        try:
            m = self.coarse(exc_rad)
        except PhaseStepError:
            if self.fine is None:
                self.fine = BenchTruth(self.bench, pupil_size_px=256)
            self.n_fine += 1
            m = self.fine(exc_rad)
        return m.strehl, m.two_photon


class Bench:
    """The simulated rig with one sample set through its device properties."""

    def __init__(self, config: str) -> None:
        from napari_reflao.acquisition import from_config
        from napari_reflao.devices import bench_of

        self.mic = from_config(config)
        self.core, self.label = self.mic.core, self.mic.bench
        self.bench = bench_of(self.core)

    def set_sample(self, reflector: str, parity: str, distance_um: float, seed: int,
                   scale: float = 0.25) -> Any:
        c, lab = self.core, self.label
        c.setProperty(lab, "Reflector", reflector)
        c.setProperty(lab, "AberrationParity", parity)
        c.setProperty(lab, "LayerDistance_um", float(distance_um))
        c.setProperty(lab, "AberrationScale", float(scale))
        c.setProperty(lab, "AberrationSeed", int(seed))
        c.setProperty(lab, "MirrorZ_um", 0.0)
        return FineWhenNeeded(self.bench)


def sensorless_run(metrics: Any, rounds: int, target_strehl: list[float],
                   bias_rad: float = 1.0) -> dict[str, Any]:
    """Modal sensorless AO, round by round; frames at which each target Strehl is reached."""
    from napari_reflao.correction import modal_sensorless

    seen: dict[bytes, float] = {}
    frames = 0

    def measure(c: np.ndarray) -> float:  # one two-photon frame per distinct pattern
        nonlocal frames
        key = np.asarray(c, float).tobytes()
        if key not in seen:
            frames += 1
            seen[key] = metrics(c)[1]
        return seen[key]

    t0 = time.perf_counter()
    c = np.zeros(28)
    strehl = [metrics(c)[0]]
    measure(c)
    curve = [(frames, strehl[0])]
    for _ in range(rounds):
        c = modal_sensorless(measure, 28, rounds=1, start_rad=c,
                             bias_rad=bias_rad).correction_rad
        curve.append((frames, metrics(c)[0]))
    wall = time.perf_counter() - t0
    reach = []
    for t in target_strehl:
        hit = [f for f, s in curve if s >= t]
        reach.append(hit[0] if hit else None)
    return {"curve": curve, "frames": frames, "strehl_after": curve[-1][1],
            "correction_rad": c, "wall_s": wall, "frames_to_match": reach}


def ours(bench: Bench, corrector: Any, metrics: Any, z: tuple[float, ...] | int | None
         ) -> dict[str, Any]:
    """Our correction from a flat SLM: one shot from 1 stack (``z=None``) or from one stack
    per z offset (a tuple, predictions averaged), or (an int K) the closed loop of at most K
    iterations of one stack each, stopping when the predicted residual stops falling."""
    corrector.reset()
    t0 = time.perf_counter()
    if isinstance(z, int):
        loop = corrector.closed_loop(max_iterations=z)  # mirror: both halves
        n_stacks, predicted = loop.stacks_used, None
    else:
        est = corrector.correct(list(z) if z else None)
        n_stacks, predicted = (len(z) if z else 1), est.exc_rad
    wall = time.perf_counter() - t0
    correction = corrector.exc_rad.copy()
    s, t = metrics(correction)
    return {"stacks": n_stacks, "frames": n_stacks * bench.mic.n_planes, "strehl_after": s,
            "two_photon_after": t, "correction_rad": correction, "wall_s": wall,
            "predicted_rad": predicted}


def run_case(bench: Bench, name: str, corrector: Any, reflector: str, parity: str,
             distance_um: float, seeds: list[int], rounds: int,
             zs: dict[str, tuple[float, ...] | int | None],
             bias_rad: float = 1.0) -> dict[str, Any]:
    rows = []
    for seed in seeds:
        metrics = bench.set_sample(reflector, parity, distance_um, seed)
        layer = np.asarray(bench.bench.sample.layer_rad, float)
        s0, t0 = metrics(np.zeros(28))
        row: dict[str, Any] = {"seed": seed, "strehl_before": s0, "two_photon_before": t0,
                               "rms_before_rad": _parity_rms(layer)[0]}
        for key, z in zs.items():
            r = ours(bench, corrector, metrics, z)
            tot, ev, od = _parity_rms(layer + r["correction_rad"])
            row[key] = {k: v for k, v in r.items() if k not in ("correction_rad", "predicted_rad")}
            row[key].update(residual_rms_rad=tot, residual_even_rad=ev, residual_odd_rad=od,
                            two_photon_gain=r["two_photon_after"] / max(t0, 1e-12))
        corrector.reset()
        targets = [row[k]["strehl_after"] for k in zs]
        sl = sensorless_run(metrics, rounds, targets, bias_rad)
        tot, ev, od = _parity_rms(layer + sl["correction_rad"])
        row["sensorless"] = {
            "frames": sl["frames"], "strehl_after": sl["strehl_after"], "wall_s": sl["wall_s"],
            "residual_rms_rad": tot, "residual_even_rad": ev, "residual_odd_rad": od,
            "curve": sl["curve"],
            "frames_to_match": dict(zip(zs, sl["frames_to_match"], strict=True)),
            "two_photon_gain": metrics(sl["correction_rad"])[1] / max(t0, 1e-12),
            "patterns_on_256px_grid": metrics.n_fine,
        }
        rows.append(row)
        print(f"  {name} seed {seed}: Strehl {s0:.3f} -> "
              + ", ".join(f"{k} {row[k]['strehl_after']:.3f}" for k in zs)
              + f"; sensorless {sl['frames']} frames {sl['strehl_after']:.3f}", flush=True)
    summary: dict[str, Any] = {
        "n": len(rows),
        "strehl_before_median": _median([r["strehl_before"] for r in rows]),
        "rms_before_rad_median": _median([r["rms_before_rad"] for r in rows]),
    }
    for key in (*zs, "sensorless"):
        sub = [r[key] for r in rows]
        summary[key] = {
            "frames": _median([s["frames"] for s in sub]),
            "strehl_after_median": _median([s["strehl_after"] for s in sub]),
            "strehl_after_quartiles": _quartiles([s["strehl_after"] for s in sub]),
            "residual_rms_rad_median": _median([s["residual_rms_rad"] for s in sub]),
            "residual_even_rad_median": _median([s["residual_even_rad"] for s in sub]),
            "residual_odd_rad_median": _median([s["residual_odd_rad"] for s in sub]),
            "two_photon_gain_median": _median([s["two_photon_gain"] for s in sub]),
            "wall_s_median": _median([s["wall_s"] for s in sub]),
        }
    for key in zs:
        reach = [r["sensorless"]["frames_to_match"][key] for r in rows]
        hit = [f for f in reach if f is not None]
        summary["sensorless"][f"frames_to_match_{key}"] = {
            "reached": len(hit), "of": len(reach), "median_when_reached": _median(hit),
        }
    return {"rows": rows, "summary": summary}


def crb_bound(seeds: list[int], distance_um: float) -> dict[str, Any]:
    """Cramer-Rao bound on the excitation estimate (RMS per parity) for the layer samples."""
    from napari_reflao.devices import bench_sample
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams
    from napari_reflao.optics.sensing import sensing_analysis

    model = ForwardModel(OpticalParams(), Imperfections.typical(), 28)
    out = []
    for seed in seeds:
        sample = bench_sample("mirror", aberration_scale=0.25, aberration_seed=seed,
                              layer_distance_um=distance_um)
        rep = sensing_analysis(model, None, None, sample)
        modes = [m for m in rep.modes if m.path == "exc" and m.j >= 2 and m.crb_rad is not None]
        even = float(np.sqrt(sum(m.crb_rad**2 for m in modes if m.parity > 0)))
        odd = float(np.sqrt(sum(m.crb_rad**2 for m in modes if m.parity < 0)))
        out.append({"seed": seed, "crb_rms_even_rad_1stack": even, "crb_rms_odd_rad_1stack": odd})
    return {
        "per_seed": out,
        "crb_rms_even_rad_3stacks_median": _median([o["crb_rms_even_rad_1stack"] for o in out])
        / np.sqrt(3),
        "crb_rms_odd_rad_3stacks_median": _median([o["crb_rms_odd_rad_1stack"] for o in out])
        / np.sqrt(3),
    }


def loop_timing(bench: Bench, corrector: Any, iterations: int = 30) -> dict[str, Any]:
    """Median time of snap (3 cameras) + predict + display, and of each part."""
    bench.set_sample("Beads on mirror", "All", 500.0, 4242)
    corrector.reset()
    for _ in range(3):  # warm up
        corrector.apply(corrector.estimate(corrector.acquire(None)), gain=0.5)
    snap, pred, disp, total = [], [], [], []
    for _ in range(iterations):
        t0 = time.perf_counter()
        stacks = corrector.acquire(None)
        t1 = time.perf_counter()
        est = corrector.estimate(stacks)
        t2 = time.perf_counter()
        corrector.apply(est, gain=0.5)
        t3 = time.perf_counter()
        corrector.revert()  # keep the state bounded; not timed
        snap.append(t1 - t0)
        pred.append(t2 - t1)
        disp.append(t3 - t2)
        total.append(t3 - t0)
    settle = float(bench.core.getProperty(corrector.microscope.slm, "SettleTime_ms")) \
        if bench.core.hasProperty(corrector.microscope.slm, "SettleTime_ms") else None
    return {"iterations": iterations, "median_ms": 1e3 * _median(total),
            "snap_ms": 1e3 * _median(snap), "predict_ms": 1e3 * _median(pred),
            "display_ms": 1e3 * _median(disp), "slm_settle_ms": settle}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "mm_config" / "reflao_sim.cfg"))
    p.add_argument("--n", type=int, default=20, help="held-out samples per case")
    p.add_argument("--first-seed", type=int, default=5000)
    p.add_argument("--rounds", type=int, default=4, help="sensorless rounds (51 frames each)")
    p.add_argument("--mirror-model", default="network2")
    p.add_argument("--guide-model", default="network3")
    p.add_argument("--cases", nargs="+", default=["even", "layer", "guide", "loop"],
                   choices=["even", "layer", "guide", "loop"])
    p.add_argument("--bias-rad", type=float, default=1.0, help="sensorless bias (radians)")
    p.add_argument("--crb-seeds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--loop-iterations", type=int, default=100,
                   help="timed closed-loop iterations (the median is reported)")
    p.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "correction.json"))
    args = p.parse_args()

    import torch

    from napari_reflao.correction import Corrector

    torch.set_num_threads(args.threads)
    seeds = list(range(args.first_seed, args.first_seed + args.n))
    bench = Bench(args.config)
    result: dict[str, Any] = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                   f"{os.cpu_count()} CPUs", "date": time.strftime("%Y-%m-%d %H:%M"),
        "torch_threads": args.threads, "seeds": [seeds[0], seeds[-1]], "rounds": args.rounds,
        "bias_rad": args.bias_rad,
        "mirror_model": args.mirror_model, "guide_model": args.guide_model,
    }
    t_start = time.perf_counter()
    try:
        mirror = guide = None
        if {"even", "layer", "loop"} & set(args.cases):
            mirror = Corrector.from_model(bench.mic, args.mirror_model, mode="mirror")
        if "guide" in args.cases:
            guide = Corrector.from_model(bench.mic, args.guide_model, mode="guide_star",
                                         mapping="point")
        if "even" in args.cases:
            result["even"] = run_case(bench, "even", mirror, "Beads on mirror", "Even", 0.0,
                                      seeds, args.rounds,
                                      OURS, args.bias_rad)
        if "layer" in args.cases:
            result["layer"] = run_case(bench, "layer", mirror, "Beads on mirror", "All", 500.0,
                                       seeds, args.rounds, OURS, args.bias_rad)
            if args.crb_seeds:
                result["layer"]["sensing_bound"] = crb_bound(seeds[: args.crb_seeds], 500.0)
        if "guide" in args.cases:
            result["guide"] = run_case(bench, "guide", guide, "Beads in agarose", "All", 500.0,
                                       seeds, args.rounds, OURS, args.bias_rad)
        if "loop" in args.cases:
            result["loop"] = loop_timing(bench, mirror, args.loop_iterations)
    finally:
        bench.mic.close()
    result["elapsed_s"] = time.perf_counter() - t_start
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(json.dumps({k: (v["summary"] if isinstance(v, dict) and "summary" in v else v)
                      for k, v in result.items()}, indent=1, default=float))


if __name__ == "__main__":
    main()
