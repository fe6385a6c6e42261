"""What the subcommands share: exit codes, option parsers, JSON output, progress bars.

Only the standard library at import time, as the parser is built from it: what a helper needs
beyond that (the optics, tqdm) it imports when called.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import TYPE_CHECKING, Any, TypeVar

from napari_reflao import __version__

if TYPE_CHECKING:
    from collections.abc import Callable

EXIT_OK = 0
EXIT_USAGE = 2  # bad input, as argparse
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C

_N = TypeVar("_N", int, float)


# ----------------------------------------------------------------------------- option parsers
def finite_float(text: str) -> float:
    """Parse an option value: a finite number.

    Parameters
    ----------
    text
        The value as typed.

    Returns
    -------
    float
        The number.

    Raises
    ------
    argparse.ArgumentTypeError
        ``not a number: 'x'`` or ``must be finite, got inf``; argparse prints it as the
        option's error.
    """
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return v


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def int_at_least(low: int) -> Callable[[str], int]:
    """An option parser of integers ``>= low``: ``type=int_at_least(1)``.

    Its errors read ``not an integer: 'x'`` and ``must be >= 1, got 0``; argparse names the
    option before them.
    """
    return _bounded(_integer, low, exclusive=False)


def float_at_least(low: float) -> Callable[[str], float]:
    """An option parser of finite numbers ``>= low``: ``type=float_at_least(0)``.

    Besides those of :func:`finite_float`, its error reads ``must be >= 0, got -1``.
    """
    return _bounded(finite_float, low, exclusive=False)


def float_above(low: float) -> Callable[[str], float]:
    """An option parser of finite numbers ``> low``: ``type=float_above(0)`` for positive ones.

    Besides those of :func:`finite_float`, its error reads ``must be > 0, got 0``.
    """
    return _bounded(finite_float, low, exclusive=True)


def _bounded(parse: Callable[[str], _N], low: float, *, exclusive: bool) -> Callable[[str], _N]:
    relation = ">" if exclusive else ">="

    def parse_bounded(text: str) -> _N:
        v = parse(text)
        if v < low or (exclusive and v == low):
            raise argparse.ArgumentTypeError(f"must be {relation} {low:g}, got {text}")
        return v

    return parse_bounded


def given_options(args: argparse.Namespace, *options: str) -> list[str]:
    """Those of ``options`` (``"--pupil-size"``, ...) that were given on the command line.

    An option counts as given when its value is neither ``None`` nor ``False``: the defaults of
    the options this is asked about, so that a command can refuse options that do not apply.

    Parameters
    ----------
    args
        The parsed arguments.
    *options
        Option names as typed, with their leading dashes.

    Returns
    -------
    list[str]
        The given ones, in the order asked.
    """
    given = []
    for option in options:
        value = getattr(args, option.lstrip("-").replace("-", "_"))
        if value is not None and value is not False:
            given.append(option)
    return given


# ----------------------------------------------------------------------------- the simulator
def simulator_parts(args: argparse.Namespace) -> dict[str, Any]:
    """The forward model's parts from ``--pupil-size --camera-size --ideal --noiseless``.

    Parameters
    ----------
    args
        Parsed arguments with those four options (sizes ``None`` for the defaults).

    Returns
    -------
    dict
        ``params`` (:class:`~napari_reflao.optics.OpticalParams`), ``imperfections`` (none or
        typical) and ``camera`` (with or without noise), as keywords of the simulators.
    """
    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams

    sizes = {k: v for k, v in (("pupil_size_px", args.pupil_size),
                               ("camera_size_px", args.camera_size)) if v is not None}
    return {
        "params": OpticalParams(**sizes),
        "imperfections": Imperfections.none() if args.ideal else Imperfections.typical(),
        "camera": CameraModel(noise=False) if args.noiseless else CameraModel(),
    }


# ----------------------------------------------------------------------------- output
def print_json(obj: Any) -> None:
    """Print ``obj`` as one line of strict JSON (no NaN or infinity) on stdout.

    Parameters
    ----------
    obj
        Plain JSON data.
    """
    print(json.dumps(obj, allow_nan=False))


def command_record(args: argparse.Namespace) -> dict[str, Any]:
    """The ``"command"`` entry of a JSON report: which command, its arguments, our version.

    Parameters
    ----------
    args
        The parsed arguments of the command.

    Returns
    -------
    dict
        ``name`` (the subcommand), ``argv`` (every parsed option but the handler) and ``version``.
    """
    return {
        "name": args.command,
        "argv": {k: v for k, v in vars(args).items() if k != "func"},
        "version": __version__,
    }


def progress_bar(**options: Any) -> Any:
    """A tqdm progress bar on stderr, so that stdout keeps only the results.

    tqdm is imported here, on the first bar, not when the parser is built.

    Parameters
    ----------
    **options
        ``tqdm`` options (``total``, ``initial``, ``unit``, ``desc``, ``leave``...).

    Returns
    -------
    tqdm.tqdm
        The open bar; the caller closes it.
    """
    from tqdm import tqdm

    return tqdm(file=sys.stderr, **options)


def is_rank0() -> bool:
    """True unless this is a non-zero rank of a torchrun launch (only rank 0 prints).

    Returns
    -------
    bool
        Whether the ``RANK`` environment variable is unset or ``"0"``.
    """
    return os.environ.get("RANK", "0") == "0"
