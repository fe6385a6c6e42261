"""Regenerate every figure of docs/paper.md from the shipped models and fixed seeds (issue 17).

Usage::

    python benchmarks/paper_figures.py [--force] [--only STEP ...] [--out docs/images/paper]
        [--models network1 network2 network3] [--rerun-benchmarks] [--list]

(or ``bash scripts/paper_figures.sh ...``, the same arguments). One step per figure row of
docs/paper.md; each writes its PNG into ``--out`` and, where it computes numbers, a JSON into
``benchmarks/results/paper/`` (``--results``). A step whose outputs all exist is skipped: an
interrupted run resumes where it stopped; ``--force`` redoes the steps it runs. Every step's
wall time and the total are printed and written to ``<results>/timings.json`` (step -> seconds;
a skipped step keeps the time of the run that made its outputs). A step that fails (a model not
shipped yet, a script not written yet) says why; the others still run, and the exit status is 1.

Steps (paper.md row):

``reflected-focus`` (1)
    :func:`napari_reflao.figures.reflected_focus_figure`: focus stacks on a mirror, ideal
    instrument (even Z11 doubled, odd Z7 cancelled, Z7 in a layer 0.5 mm above the mirror at
    0.3 and 4 rad).
``matrix`` (2)
    ``reflao calibrate matrix --model network3 -k 6000``: the correspondence matrix read by
    network3 on the simulated rig (``mm_config/reflao_sim.cfg``).
``predictions`` (9)
    :func:`napari_reflao.figures.predictions_figure`: target vs predicted phase masks at the
    10th / 50th / 90th percentile of the MAE, per network, on ``--predict-n`` held-out samples.
``histograms`` (8, 10, 11)
    ``reflao evaluate --model M --simulate 2000 --seed 5000 --json --figure ...`` per network.
``hybrid`` (13), ``robustness`` (14)
    Redrawn from ``benchmarks/results/hybrid.json`` and ``robustness-range{,-network3}.json``
    with ``benchmarks/bench_robustness.py``'s own figure functions; ``--rerun-benchmarks``
    re-runs the benchmarks first, with the commands docs/benchmarks.md and docs/networks.md
    quote (hours).
``coverage`` (12)
    network1 and network2 each evaluated on held-out coupled and independent stores
    (``reflao simulate`` + ``reflao evaluate --data``, a temporary folder): a number, no figure.
``planes`` (15)
    ``reflao correct --guide-star --sample-seed K --z-offsets-um ...`` with 1, 3 (2 um apart)
    and 5 planes (2.5 um apart) on 10 held-out samples: a number, no figure.
``mapping`` (3)
    ``python benchmarks/guide_star_mapping.py --seeds 12``: excitation Strehl after each
    guide-star mapping, point scatterer and mirror-like reflector.
``numbers`` (4, 7)
    The recipe's RMS at scale 1 and 0.25 and its magnitudes; the paper CNN's parameter count.
``separation`` (8)
    ``python benchmarks/network1_separation.py --figure <out>/separation.png``, with
    ``--redraw`` (from ``benchmarks/results/network1-separation.json``) where that JSON exists
    and ``--rerun-benchmarks`` is not given.

Held-out samples use seed 5000: training draws come from seeds 0-200 (and the range models'
held-out sets from 1101/1102, the correction benchmarks from 7000 on).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Callable

ROOT = Path(__file__).resolve().parents[1]
HELD_OUT_SEED = 5000
MATRIX_MODULATIONS = 6000
HISTOGRAM_SAMPLES = 2000
PREDICT_SAMPLES = 500
MODELS = ("network1", "network2", "network3")


class StepError(RuntimeError):
    """A step cannot run (missing model or script); the message says what to do."""


@dataclass
class Context:
    """What every step gets: where to write, and the run's options."""

    out: Path
    results: Path
    models: tuple[str, ...]  # labels: file names and figure rows
    seed: int
    histogram_n: int
    predict_n: int
    matrix_k: int
    rerun_benchmarks: bool
    force: bool
    sources: dict[str, str]  # label -> shipped name or model directory


@dataclass(frozen=True)
class Step:
    """One figure: its paper.md rows, the files it writes, and how."""

    name: str
    rows: str
    outputs: Callable[[Context], list[Path]]
    run: Callable[[Context], dict[str, float] | None]
    done: Callable[[Context], bool] | None = None  # beyond "all outputs exist"


# ------------------------------------------------------------------------------ helpers


def _write_json(path: Path, data: Any) -> None:
    """Atomically: the file exists only once complete (a resumed run trusts it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float) + "\n")
    tmp.replace(path)


def _rel(path: Path) -> str:
    """A path relative to the repository root where it lies inside it (for JSON and logs)."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _reflao(args: list[str]) -> str:
    """Run ``reflao ARGS`` (as ``python -m napari_reflao.cli``), echo it, return its stdout."""
    print("  $ reflao " + shlex.join(args), flush=True)
    r = subprocess.run([sys.executable, "-m", "napari_reflao.cli", *args], cwd=ROOT,
                       stdout=subprocess.PIPE, text=True, check=False)
    if r.returncode != 0:
        raise StepError(f"`reflao {shlex.join(args)}` failed with exit status {r.returncode}")
    return r.stdout


def _python(script: Path, args: list[str]) -> None:
    """Run ``python SCRIPT ARGS`` from the repository root (output passes through)."""
    print("  $ python " + shlex.join([str(script.relative_to(ROOT)), *args]), flush=True)
    r = subprocess.run([sys.executable, str(script), *args], cwd=ROOT, check=False)
    if r.returncode != 0:
        raise StepError(f"{script.name} failed with exit status {r.returncode}")


def _check_models(models: tuple[str, ...],
                  hint: str = "until then pass --models network2 network3") -> None:
    """Every model loads, or one message naming each that does not."""
    from napari_reflao.network import load_model

    missing = []
    for name in models:
        try:
            load_model(name)
        except Exception as e:
            missing.append(f"{name!r} ({type(e).__name__}: {e})")
    if missing:
        raise StepError(
            "model(s) not loadable: " + "; ".join(missing) + ". network1 is trained and shipped "
            f"separately (docs/paper.md row 8); {hint}"
        )


def _bench_robustness() -> Any:
    """benchmarks/bench_robustness.py as a module: its summarise and figure functions."""
    path = ROOT / "benchmarks" / "bench_robustness.py"
    spec = importlib.util.spec_from_file_location("bench_robustness", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _load_result(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise StepError(f"{_rel(path)} is missing: pass --rerun-benchmarks to make it")
    result: dict[str, Any] = json.loads(path.read_text())
    return result


# -------------------------------------------------------------------------------- steps


def _reflected_focus(ctx: Context) -> None:
    from napari_reflao.figures import reflected_focus_figure

    cases = reflected_focus_figure(ctx.out / "reflected-focus.png")
    _write_json(ctx.results / "reflected-focus.json", {
        "units": "max |I - I0| / max I0 over the stack, I0 the unaberrated stack",
        "instrument": "ideal (Imperfections.none()), default OpticalParams",
        "cases": [{"name": c.name, "title": c.title.replace("\n", " "),
                   "difference": c.difference} for c in cases],
        "figure": _rel(ctx.out / "reflected-focus.png"),
    })


def _matrix(ctx: Context) -> None:
    folder = ctx.results / "matrix"
    text = _reflao(["calibrate", "matrix", "--model", "network3", "-k", str(ctx.matrix_k),
                    "--out", _rel(folder), "--json"])
    out = json.loads(text)
    m = np.asarray(json.loads((ROOT / out["matrix"]).read_text())["matrix"])
    from napari_reflao.figures import matrix_figure
    from napari_reflao.optics import parity_vector

    par = parity_vector(m.shape[0])[1:]
    d = m.diagonal()[1:]
    off = m[1:, 1:] - np.diag(d)
    matrix_figure(m, ctx.out / "matrix.png",
                  title=f"excitation -> detection, {ctx.matrix_k} modulations read by network3"
                        "\n(simulated rig; a mirror's: +1 even m, -1 odd m on the diagonal)")
    (folder / "matrix.png").unlink(missing_ok=True)  # the CLI's copy; ours has the title
    _write_json(ctx.results / "matrix.json", {
        "command": (f"reflao calibrate matrix --model network3 -k {ctx.matrix_k} "
                    f"--out {_rel(folder)}"),
        "modulations": ctx.matrix_k,
        "matrix_file": out["matrix"],
        "elapsed_s": out["elapsed_s"],
        "diagonal_Z2_ZJ": d.tolist(),
        "diagonal_even_median": float(np.median(d[par > 0])),
        "diagonal_odd_median": float(np.median(d[par < 0])),
        "off_diagonal_abs_max": float(np.abs(off).max()),
        "off_diagonal_abs_median": float(np.median(np.abs(off[~np.eye(len(d), dtype=bool)]))),
        "figure": _rel(ctx.out / "matrix.png"),
    })


def held_out_predictions(name: str, n: int, seed: int,
                         batch_size: int = 64) -> tuple[dict[str, Any], np.ndarray]:
    """A model's predictions on ``n`` held-out samples rendered with its recorded optics.

    The samples of ``reflao evaluate --model NAME --simulate N --seed SEED``.

    Returns
    -------
    (predicted, targets)
        ``{"exc": (n, J) or None, "det": (n, J) or None}`` and ``(n, 2, J)``, radians.
    """
    import torch

    from napari_reflao.network import load_model, predict
    from napari_reflao.training import SimulatorSource

    model, spec = load_model(name)
    sim = SimulatorSource.from_optical_params(spec.optical_params, spec.kind, spec.n_modes,
                                              seed=seed, val_size=n)
    sim.setup(torch.device("cpu"), 0, 1)
    preds: dict[str, list[np.ndarray]] = {p: [] for p in spec.outputs}
    targets = []
    for s in range(0, n, batch_size):
        images, coeffs = sim.render(s, min(batch_size, n - s))
        out = predict(model, spec, images, batch_size=batch_size)
        for p in spec.outputs:
            preds[p].append(np.asarray(out[p]))
        targets.append(np.asarray(coeffs))
    joined: dict[str, Any] = {"exc": None, "det": None}
    for p in spec.outputs:
        joined[p] = np.concatenate(preds[p])
    return joined, np.concatenate(targets)


def _predictions(ctx: Context) -> None:
    from napari_reflao.figures import predictions_figure

    _check_models(tuple(ctx.sources[m] for m in ctx.models))
    data = {}
    for name in ctx.models:
        t0 = time.perf_counter()
        data[name] = held_out_predictions(ctx.sources[name], ctx.predict_n, ctx.seed)
        print(f"  {name}: {ctx.predict_n} held-out samples, {time.perf_counter() - t0:.1f} s",
              flush=True)
    drawn = predictions_figure(ctx.out / "predictions.png", data)
    _write_json(ctx.results / "predictions.json", {
        "models": list(ctx.models), "sources": ctx.sources, "samples": ctx.predict_n,
        "seed": ctx.seed,
        "units": "rad, MAE over Z2..ZJ", "drawn": drawn,
        "figure": _rel(ctx.out / "predictions.png"),
    })


def _predictions_done(ctx: Context) -> bool:
    """The figure holds the networks asked for (network1 joins once it is shipped)."""
    d = json.loads((ctx.results / "predictions.json").read_text())
    sources = d.get("sources", {m: m for m in d.get("models", [])})
    return bool(d.get("models") == list(ctx.models) and sources == ctx.sources
                and d.get("samples") == ctx.predict_n and d.get("seed") == ctx.seed)


def _evaluated(ctx: Context, label: str) -> bool:
    """The histogram of ``label`` exists and was made from its model, samples and seed."""
    from napari_reflao.network import resolve_model_path

    png, js = ctx.out / f"evaluation-{label}.png", ctx.results / f"evaluation-{label}.json"
    if not (png.is_file() and js.is_file()):
        return False
    d = json.loads(js.read_text())
    try:
        model = Path(resolve_model_path(ctx.sources[label])).resolve().parts[-2:]
    except Exception:  # not loadable: the step says so
        return False
    info = d.get("info", {})
    data = info.get("data", {})
    # the last two parts (models/network2): the same model in a checkout elsewhere
    return bool(Path(str(info.get("model", ""))).parts[-2:] == model and isinstance(data, dict)
                and data.get("simulated") == ctx.histogram_n and data.get("seed") == ctx.seed)


def _histogram_outputs(ctx: Context) -> list[Path]:
    return [p for m in ctx.models for p in (ctx.out / f"evaluation-{m}.png",
                                            ctx.results / f"evaluation-{m}.json")]


def _histograms(ctx: Context) -> dict[str, float]:
    """One ``reflao evaluate`` per model; resumable per model. Returns seconds per model run."""
    _check_models(tuple(ctx.sources[m] for m in ctx.models))
    parts = {}
    for m in ctx.models:
        png, js = ctx.out / f"evaluation-{m}.png", ctx.results / f"evaluation-{m}.json"
        if _evaluated(ctx, m) and not ctx.force:
            print(f"  {m}: exists, skipped", flush=True)
            continue
        t0 = time.perf_counter()
        text = _reflao(["evaluate", "--model", ctx.sources[m], "--simulate", str(ctx.histogram_n),
                        "--seed", str(ctx.seed), "--json", "--figure", _rel(png)])
        _write_json(js, json.loads(text))
        parts[m] = round(time.perf_counter() - t0, 1)
        print(f"  {m}: {parts[m]:.1f} s", flush=True)
    return parts


_HYBRID_RERUN = [
    "--cases", "layer", "--spectra", "recipe", "smooth", "--rms", "1.0", "1.5",
    "--methods", "one_shot", "one_shot_even", "hybrid", "sensorless_same_budget",
    "curvature_same_budget", "sensorless_converged", "--n", "20",
    "--json", "benchmarks/results/hybrid.json",
]
_ROBUSTNESS_RERUN = [
    "--cases", "guide", "--spectra", "recipe", "smooth", "tissue",
    "--rms", "0.25", "0.5", "1.0", "1.5", "2.2", "3", "--methods", "one_shot", "closed_loop",
    "closed_loop_both", "--n", "10",
]


def _hybrid(ctx: Context) -> None:
    png = ctx.out / "hybrid.png"
    bench = ROOT / "benchmarks" / "bench_robustness.py"
    if ctx.rerun_benchmarks:
        _python(bench, [*_HYBRID_RERUN, "--figure", _rel(png)])
        return
    br = _bench_robustness()
    result = _load_result(ROOT / "benchmarks" / "results" / "hybrid.json")
    result["summary"] = br.summarise(result)
    br.figure(result, png)


def _robustness(ctx: Context) -> None:
    png = ctx.out / "robustness-range.png"
    res = ROOT / "benchmarks" / "results"
    bench = ROOT / "benchmarks" / "bench_robustness.py"
    if ctx.rerun_benchmarks:
        _python(bench, [*_ROBUSTNESS_RERUN, "--guide-model", "network3",
                        "--json", "benchmarks/results/robustness-range-network3.json",
                        "--figure", _rel(ctx.results / "robustness-network3.png")])
        _python(bench, [*_ROBUSTNESS_RERUN, "--guide-model", "network3-range",
                        "--json", "benchmarks/results/robustness-range.json",
                        "--baseline", "benchmarks/results/robustness-range-network3.json",
                        "--figure", _rel(png)])
        return
    br = _bench_robustness()
    result = _load_result(res / "robustness-range.json")
    baseline = _load_result(res / "robustness-range-network3.json")
    result["summary"] = br.summarise(result)
    baseline["summary"] = br.summarise(baseline)
    br.compare_figure(baseline, result, png)


def _separation(ctx: Context) -> None:
    script = ROOT / "benchmarks" / "network1_separation.py"
    if not script.is_file():
        raise StepError(f"{script.relative_to(ROOT)} does not exist yet (issue 17 item 4): "
                        "the separation figure waits for it")
    args = ["--figure", _rel(ctx.out / "separation.png")]
    if (ROOT / "benchmarks" / "results" / "network1-separation.json").is_file() and not (
            ctx.rerun_benchmarks):
        args.append("--redraw")  # from its JSON, as hybrid and robustness
    else:
        # what the script evaluates: say so before it starts
        _check_models(("network1",), "the separation step waits for it")
    _python(script, args)


COVERAGE_SEEDS = {"coupled": 5100, "independent": 5101}  # held out: training used 0-200
_COVERAGE_KEYS = ("mae", "mae_even", "mae_odd", "random_pairing_mae", "zero_prediction_mae")


def _coverage(ctx: Context) -> None:
    """Row 12: network1 and network2, each on held-out coupled and independent pairs.

    ``reflao simulate`` renders one store of each kind (``--histogram-n`` samples, seeds
    :data:`COVERAGE_SEEDS`) into a temporary folder; ``reflao evaluate --data`` reads each with
    each model. The JSON keeps the MAE per path and parity (radians, Z2..Z28).
    """
    import tempfile

    _check_models(("network1", "network2"), "the coverage step compares the two")
    out: dict[str, Any] = {"samples": ctx.histogram_n, "seeds": COVERAGE_SEEDS, "units": "rad",
                           "evaluations": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, seed in COVERAGE_SEEDS.items():
            store = str(Path(tmp) / f"{kind}.zarr")
            _reflao(["simulate", "--kind", kind, "-n", str(ctx.histogram_n), "--seed", str(seed),
                     "--out", store, "--json"])
            for model in ("network1", "network2"):
                d = json.loads(_reflao(["evaluate", "--model", model, "--data", store, "--json"]))
                out["evaluations"][f"{model} on {kind}"] = {
                    f"{k}_{path}": d[f"{k}_{path}"] for path in ("exc", "det")
                    for k in _COVERAGE_KEYS}
    _write_json(ctx.results / "coverage.json", out)
    for name, e in out["evaluations"].items():
        print(f"  {name}: exc {e['mae_exc']:.3f} (even {e['mae_even_exc']:.3f}, odd "
              f"{e['mae_odd_exc']:.3f}), det {e['mae_det']:.3f}; doing nothing "
              f"{e['zero_prediction_mae_exc']:.3f}", flush=True)


PLANE_SETS_UM = {"1 plane": (0.0,), "3 planes, 2 um apart": (-2.0, 0.0, 2.0),
                 "5 planes, 2.5 um apart": (-5.0, -2.5, 0.0, 2.5, 5.0)}
PLANE_SEEDS = tuple(range(7100, 7110))  # held out: the correction benchmarks start at 7000


def _planes(ctx: Context) -> None:
    """Row 15: one stack against 3 and 5 averaged planes, guide stars under the demo's layer.

    ``reflao correct --guide-star --sample-seed K --z-offsets-um Z...`` (network3-range, a layer
    0.5 mm above the guide stars, the recipe at scale 0.25), seeds :data:`PLANE_SEEDS`; the
    bench's true two-photon signal and Strehl after each correction, medians over the seeds.
    """
    out: dict[str, Any] = {"seeds": list(PLANE_SEEDS), "mode": "guide_star", "sets": {}}
    for label, planes in PLANE_SETS_UM.items():
        rows = []
        for seed in PLANE_SEEDS:
            d = json.loads(_reflao(["correct", "--guide-star", "--sample-seed", str(seed),
                                    "--z-offsets-um", *map(str, planes), "--json"]))
            rows.append({k: d[k] for k in ("two_photon_before", "two_photon_after",
                                           "strehl_before", "strehl_after", "camera_frames")})
        t = np.array([r["two_photon_after"] for r in rows])
        out["sets"][label] = {"z_offsets_um": list(planes), "rows": rows,
                              "two_photon_after_median": float(np.median(t)),
                              "strehl_after_median": float(np.median(
                                  [r["strehl_after"] for r in rows])),
                              "two_photon_before_median": float(np.median(
                                  [r["two_photon_before"] for r in rows]))}
        print(f"  {label}: two-photon signal after {np.median(t):.3f} (median of "
              f"{len(rows)})", flush=True)
    _write_json(ctx.results / "planes.json", out)


def _mapping(ctx: Context) -> None:
    """Row 3: the guide-star mappings per reflector (``benchmarks/guide_star_mapping.py``)."""
    _python(ROOT / "benchmarks" / "guide_star_mapping.py",
            ["--seeds", "12", "--json", _rel(ctx.results / "guide_star_mapping.json")])


def _numbers(ctx: Context) -> None:
    """Rows 4 and 7: the recipe's strength and magnitudes, the paper CNN's size."""
    from napari_reflao.datasets import recipe_coefficients, recipe_rms
    from napari_reflao.network import build_from_spec, count_parameters, spec_for_preset

    c = recipe_coefficients(np.random.default_rng(0), n_modes=28, scale=1.0)
    spec = spec_for_preset("network2", n_modes=28, architecture="paper")
    out = {
        "recipe_rms_rad": {"scale 1": recipe_rms(28, 1.0), "scale 0.25": recipe_rms(28, 0.25)},
        "recipe_magnitudes_rad_scale_1": sorted(float(v) for v in np.abs(c[1:])),
        "recipe_magnitudes_are_1.5pi_over_n": bool(np.allclose(
            sorted(np.abs(c[1:]), reverse=True), 1.5 * np.pi / np.arange(1, 28))),
        "paper_cnn_parameters_56_outputs": int(count_parameters(build_from_spec(spec))),
    }
    _write_json(ctx.results / "numbers.json", out)
    print(f"  recipe RMS {out['recipe_rms_rad']['scale 1']:.3f} rad (scale 1), "
          f"{out['recipe_rms_rad']['scale 0.25']:.3f} (0.25); paper CNN "
          f"{out['paper_cnn_parameters_56_outputs']:,} parameters", flush=True)


STEPS: dict[str, Step] = {s.name: s for s in (
    Step("reflected-focus", "1", lambda c: [c.out / "reflected-focus.png",
                                            c.results / "reflected-focus.json"],
         _reflected_focus),
    Step("matrix", "2", lambda c: [c.out / "matrix.png", c.results / "matrix.json"], _matrix),
    Step("predictions", "9", lambda c: [c.out / "predictions.png",
                                        c.results / "predictions.json"], _predictions,
         _predictions_done),
    Step("histograms", "8, 10, 11", _histogram_outputs, _histograms,
         lambda c: all(_evaluated(c, m) for m in c.models)),
    Step("hybrid", "13", lambda c: [c.out / "hybrid.png"], _hybrid),
    Step("robustness", "14", lambda c: [c.out / "robustness-range.png"], _robustness),
    Step("separation", "8", lambda c: [c.out / "separation.png"], _separation),
    Step("coverage", "12", lambda c: [c.results / "coverage.json"], _coverage),
    Step("planes", "15", lambda c: [c.results / "planes.json"], _planes),
    Step("mapping", "3", lambda c: [c.results / "guide_star_mapping.json"], _mapping),
    Step("numbers", "4, 7", lambda c: [c.results / "numbers.json"], _numbers),
)}


# --------------------------------------------------------------------------------- main


def run(argv: list[str] | None = None) -> int:
    """Run the steps asked for; see the module docstring. Returns the exit status."""
    p = argparse.ArgumentParser(prog="paper_figures", description=__doc__.splitlines()[0])
    p.add_argument("--force", action="store_true", help="redo steps whose outputs exist")
    p.add_argument("--only", nargs="+", metavar="STEP", choices=list(STEPS),
                   help=f"run these steps only (of: {', '.join(STEPS)})")
    p.add_argument("--out", default=str(ROOT / "docs" / "images" / "paper"),
                   help="folder of the PNGs (default docs/images/paper)")
    p.add_argument("--results", default=str(ROOT / "benchmarks" / "results" / "paper"),
                   help="folder of the JSONs and timings.json (default benchmarks/results/paper)")
    p.add_argument("--models", nargs="+", default=list(MODELS), metavar="M",
                   help="networks of the predictions and histograms steps: shipped names, or "
                        "LABEL=MODEL_DIR for a model not shipped (e.g. "
                        f"network1=runs/network1/run/model; default {' '.join(MODELS)})")
    p.add_argument("--seed", type=int, default=HELD_OUT_SEED,
                   help=f"seed of the held-out samples (default {HELD_OUT_SEED})")
    p.add_argument("--histogram-n", type=int, default=HISTOGRAM_SAMPLES,
                   help=f"held-out samples per histogram (default {HISTOGRAM_SAMPLES})")
    p.add_argument("--predict-n", type=int, default=PREDICT_SAMPLES,
                   help=f"held-out samples the predictions step ranks (default {PREDICT_SAMPLES})")
    p.add_argument("--matrix-k", type=int, default=MATRIX_MODULATIONS,
                   help=f"modulations of the matrix step (default {MATRIX_MODULATIONS})")
    p.add_argument("--rerun-benchmarks", action="store_true",
                   help="hybrid, robustness: re-run the benchmarks (hours) instead of redrawing")
    p.add_argument("--list", action="store_true", help="list the steps and their outputs")
    args = p.parse_args(argv)
    sources = dict(m.split("=", 1) if "=" in m else (m, m) for m in args.models)
    ctx = Context(Path(args.out).resolve(), Path(args.results).resolve(), tuple(sources),
                  args.seed, args.histogram_n, args.predict_n, args.matrix_k,
                  args.rerun_benchmarks, args.force, sources)
    names = args.only or list(STEPS)
    if args.list:
        for name in names:
            s = STEPS[name]
            print(f"{name:16} paper.md row {s.rows:10} "
                  + " ".join(os.path.relpath(q, ROOT) for q in s.outputs(ctx)))
        return 0
    ctx.out.mkdir(parents=True, exist_ok=True)
    ctx.results.mkdir(parents=True, exist_ok=True)
    timings_path = ctx.results / "timings.json"
    timings: dict[str, Any] = {}
    with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
        timings = json.loads(timings_path.read_text())
    steps_s: dict[str, float] = dict(timings.get("steps_s", {}))
    parts_s: dict[str, dict[str, float]] = dict(timings.get("parts_s", {}))
    failed: dict[str, str] = {}
    skipped: list[str] = []
    t_all = time.perf_counter()
    for name in names:
        step = STEPS[name]
        outputs = step.outputs(ctx)
        if not ctx.force and all(q.is_file() for q in outputs) and (
                step.done is None or step.done(ctx)):
            skipped.append(name)
            print(f"[{name}] outputs exist, skipped (--force redoes it)", flush=True)
            continue
        print(f"[{name}] paper.md row {step.rows}", flush=True)
        t0 = time.perf_counter()
        try:
            parts = step.run(ctx)
            missing = [q for q in outputs if not q.is_file()]
            if missing:
                raise StepError("did not write " + ", ".join(map(str, missing)))
        except StepError as e:
            failed[name] = str(e)
            print(f"[{name}] FAILED: {e}", flush=True)
            continue
        dt = time.perf_counter() - t0
        if parts is not None:  # a step resumable in parts: the time of every part that ran
            parts_s[name] = {**parts_s.get(name, {}), **parts}
            steps_s[name] = round(sum(parts_s[name].values()), 1)
        else:
            steps_s[name] = round(dt, 1)
        print(f"[{name}] {dt:.1f} s", flush=True)
    total = time.perf_counter() - t_all
    last = {"steps": names, "skipped": skipped, "failed": failed, "models": ctx.sources,
            "total_s": round(total, 1), "date": time.strftime("%Y-%m-%d %H:%M"),
            "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs",
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")}
    timings.update({"steps_s": steps_s, "parts_s": parts_s, "last_run": last,
                    "units": "seconds of wall time per step (the run that made its outputs)"})
    if names == list(STEPS) and not skipped:
        timings["complete_run"] = last  # every step run (or failed) in one go: the total to quote
    _write_json(timings_path, timings)
    print(f"total {total:.1f} s ({len(names) - len(skipped) - len(failed)} run, "
          f"{len(skipped)} skipped, {len(failed)} failed); timings: {timings_path}", flush=True)
    for name, why in failed.items():
        print(f"  {name}: {why}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(run())
