"""``reflao calibrate rig`` and ``reflao rig``: the rig profile, fitted and shown.

``reflao calibrate rig`` (registered by :mod:`~napari_reflao.cli._correction`'s ``calibrate``)
displays the designed patterns on a mirror, fits the profile and writes it where the config's
``correct`` finds it: ``<config stem>.rig.json`` beside the ``.cfg`` (or ``--out FILE``).
``reflao rig show FILE`` prints a profile; ``reflao rig typical --out FILE`` writes the
simulator's, e.g. to start a calibration from or to edit by hand.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from napari_reflao.cli._common import EXIT_OK, Subcommand, print_json

if TYPE_CHECKING:
    import argparse

__all__ = ["COMMANDS", "calibrate_rig_command", "default_profile_path", "load_rig_option"]

#: A held-out reduced chi-square below this is the noise (1) within what 6 patterns resolve.
AT_THE_NOISE_FLOOR = 1.05


def default_profile_path(config: str | None) -> Path:
    """Where ``calibrate rig`` writes and ``correct`` looks: beside a user's config.

    A shipped config (``reflao_sim.cfg`` ...) lives in the package: its profile goes to
    ``out/calibration/<stem>.rig.json`` instead.
    """
    from napari_reflao.demo import default_config_path
    from napari_reflao.optics import profile_beside

    cfg = Path(config) if config is not None else Path(default_config_path())
    shipped = Path(default_config_path()).parent
    if cfg.parent.resolve() == shipped.resolve() or not cfg.parent.exists():
        return Path("out/calibration") / f"{cfg.stem}.rig.json"
    return profile_beside(cfg)


def load_rig_option(value: str | None, config: str | None) -> tuple[Any, str | None]:
    """The profile ``--rig`` names, or the one beside the config; ``(None, None)`` for none.

    ``--rig none`` turns the one beside the config off. Returns ``(profile, path)``.
    """
    from napari_reflao.optics import RigProfile

    if value is not None and value.lower() == "none":
        return None, None
    if value is not None:
        return RigProfile.load(value), value
    path = default_profile_path(config)
    if path.is_file():
        return RigProfile.load(path), str(path)
    return None, None


def calibrate_rig_command(args: argparse.Namespace, mic: Any) -> dict[str, Any]:
    """Run ``reflao calibrate rig`` on an open microscope; the plain-data result.

    Raises ``ValueError`` (exit 2) when the fit does not explain the stacks or explains the
    held-out patterns no better than the starting profile: then nothing is written.
    """
    from napari_reflao.correction import calibrate_rig
    from napari_reflao.optics import RigProfile

    start = (RigProfile.load(args.start) if getattr(args, "start", None)
             else RigProfile.typical())
    lines: list[str] = []

    def progress(line: str) -> None:
        lines.append(line)
        if getattr(args, "progress", False):
            print(f"  {line}", file=sys.stderr, flush=True)

    extra: dict[str, Any] = {}
    if getattr(args, "pattern_modes", None):
        extra["modes"] = tuple(args.pattern_modes)
    if getattr(args, "fit", None):
        extra["fit"] = list(args.fit)
    if getattr(args, "excitation", True) is False:
        extra["excitation"] = False
    out = calibrate_rig(mic, start, progress=progress, **extra)
    record: dict[str, Any] = {
        "profile": None,
        "frames": out.frames,
        "rig_time_s": out.rig_time_s,
        "fit_s": out.elapsed_s,
        "reduced_chi2": out.reduced_chi2,
        "heldout_reduced_chi2": out.heldout_reduced_chi2,
        "start_heldout_reduced_chi2": out.start_heldout_reduced_chi2,
        "parameters": out.table(),
        "unidentified": list(out.profile.unidentified),
        "two_photon_frames": out.two_photon_frames,
        "excitation": None if out.excitation is None else out.excitation.to_dict(),
        "two_photon_curvature": out.profile.fit.get("two_photon_curvature"),
        "grid_bias": out.grid_bias_text(),
        "report": list(out.report),
    }
    if not out.improved and out.start_heldout_reduced_chi2 < AT_THE_NOISE_FLOOR:
        record["note"] = (f"the starting profile already explains the held-out patterns at the "
                          f"noise floor (reduced chi-square {out.start_heldout_reduced_chi2:.3f}"
                          "): nothing to improve, nothing written")
        return record
    if not out.improved:
        raise ValueError(
            f"the fitted profile explains the held-out patterns no better than the start "
            f"(reduced chi-square {out.heldout_reduced_chi2:.3f} vs "
            f"{out.start_heldout_reduced_chi2:.3f}); nothing was written: check the mirror is "
            "clean and in focus, then calibrate again")
    target = Path(args.out_file) if getattr(args, "out_file", None) else default_profile_path(
        args.config)
    target.parent.mkdir(parents=True, exist_ok=True)
    out.profile.save(target)
    record["profile"] = str(target)
    return record


def calibration_text(out: dict[str, Any]) -> str:
    """The table ``calibrate rig`` prints: each parameter with its sigma and unit."""
    rows = [
        f"rig profile from {out['frames']} focus stacks and {out.get('two_photon_frames', 0)} "
        f"two-photon frames ({out['rig_time_s']:.1f} s on the rig), fitted in "
        f"{out['fit_s']:.0f} s",
        f"  written       {out['profile']}" if out["profile"] else f"  {out['note']}",
        f"  residual      reduced chi-square {out['reduced_chi2']:.3f} on the fitted patterns, "
        f"{out['heldout_reduced_chi2']:.3f} on held-out ones (the starting profile: "
        f"{out['start_heldout_reduced_chi2']:.2f}; the noise floor is 1)",
        "  parameter                          start      fitted    +/- sigma",
    ]
    if out.get("grid_bias"):
        rows.insert(3, f"  grid bias     {out['grid_bias']}")
    for r in out["parameters"]:
        flag = "" if r["identified"] else "   not identified: kept near the start"
        rows.append(f"  {r['name']:<30s} {r['start']:10.4f} {r['value']:11.4f} "
                    f"+/- {r['sigma']:<8.4f} {r['unit']}{flag}")
    exc = out.get("excitation")
    if exc is not None:
        rows.append(f"  excitation    its own static aberration, {exc['rms_rad']:.3f} rad RMS over "
                    f"Z{exc['modes'][0]}-Z{exc['modes'][-1]}, measured by the two-photon search "
                    f"({exc['frames']} two-photon frames): the signal x"
                    f"{exc['signal_after'] / max(exc['signal_before'], 1e-300):.2f} with it "
                    "cancelled (the system correction `reflao correct` shows beneath every "
                    "pattern)")
        rep = exc.get("replay")
        if rep:
            rows.append(f"                in the objective pupil's frame; each sigma is the last "
                        f"round's photon noise and the search's own error (the search replayed "
                        f"{rep['replays']} times on the fitted rig: "
                        f"{sum(v * v for v in rep['scatter_rad']) ** 0.5:.3f} rad RMS)")
        for j, v, sg in zip(exc["modes"], exc["exc_static_rad"], exc["sigma_rad"],
                            strict=True):
            rows.append(f"  {f'exc_static_rad[Z{j}]':<30s} {'':10s} {v:11.4f} +/- {sg:<8.4f} rad")
        curv = out.get("two_photon_curvature")
        if curv:
            from napari_reflao.correction import curvature_span

            span = curvature_span(dict(zip(curv["modes"], curv["curvature_per_rad2"],
                                           strict=True)))
            rows.append(f"  curvature     of the two-photon signal, Z{curv['modes'][0]}-"
                        f"Z{curv['modes'][-1]} at the optimum ({curv['frames']} two-photon "
                        "frames)" + (f": {span[0]:.2f}-{span[1]:.2f} x the simulator's "
                                     "typical" if span else "")
                        + " (the curvature searches of `reflao correct` use it)")
    else:
        why = next((r for r in out.get("report", []) if "not measured" in r), "")
        rows.append("  not measured  the excitation beam's own static aberration (a mirror sees "
                    "only the return path's: return_static_rad = (-1)^m exc + det; it needs the "
                    "two-photon detector and beads on the mirror)" + (f": {why}" if why else ""))
    return "\n".join(rows)


def _rig_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("show", "typical"),
                   help="show: print a profile; typical: write the simulator's rig")
    p.add_argument("file", nargs="?", metavar="FILE", help="show: the profile to print")
    p.add_argument("--out", metavar="FILE", help="typical: where to write it")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _cmd_rig(args: argparse.Namespace) -> int:
    """Print a rig profile, or write the simulator's typical one to start from.

    show FILE: every parameter of a rig profile (`reflao calibrate rig` writes one) with its
    fitted sigma and unit, and what its calibration measured; --json the whole file. typical
    --out FILE: the simulator's rig (what the shipped networks assume), to start a calibration
    from (--start) or to edit by hand.
    """
    import json

    from napari_reflao.optics import RigProfile

    if args.action == "typical":
        if not args.out:
            raise ValueError("reflao rig typical needs --out FILE (e.g. mm_config/my_rig.rig.json)")
        path = RigProfile.typical().save(args.out)
        print(f"wrote the typical rig's profile to {path}")
        return EXIT_OK
    if not args.file:
        raise ValueError("reflao rig show needs the profile FILE")
    prof = RigProfile.load(args.file)
    if args.json:
        print_json(prof.to_plain())
        return EXIT_OK
    from napari_reflao.optics import parameter_names

    print(f"rig profile {args.file} ({prof.name or 'unnamed'})")
    for p in parameter_names(prof, static="return"):
        sigma = prof.sigma.get(p.name)
        tail = f" +/- {sigma:.4f}" if sigma is not None else ""
        print(f"  {p.name:<30s} {prof.value(p.name):10.4f}{tail} {p.unit}")
    if prof.fit:
        print(f"  fit           {json.dumps(prof.fit)}")
    return EXIT_OK


COMMANDS = (Subcommand("rig", _rig_options, _cmd_rig),)
"""The subcommands of this group."""
