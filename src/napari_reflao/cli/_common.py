"""What the subcommands share: their record, exit codes, option parsers, path and device checks.

Also JSON output and the progress bars.

Only the standard library at import time, as the parser is built from it: what a helper needs
beyond that (the optics, tqdm) it imports when called.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from napari_reflao import __version__

if TYPE_CHECKING:
    from collections.abc import Callable

EXIT_OK = 0
EXIT_BUG = 1  # an unexpected exception: a bug of napari-reflao (as Python's own exit code)
EXIT_USAGE = 2  # bad input, as argparse
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C

_N = TypeVar("_N", int, float)


# ----------------------------------------------------------------------------- subcommands
@dataclass(frozen=True)
class Subcommand:
    """One ``reflao`` subcommand: its name, its options and the function that does the work.

    The words a user reads are ``run``'s docstring, kept in one place: its first line (less the
    full stop, and the first letter in lower case unless the word is an acronym such as
    ``SLM-half``) is the line ``reflao --help`` lists, the rest is the description
    ``reflao <name> --help`` shows (argparse re-flows it).

    Attributes
    ----------
    name
        The word after ``reflao``.
    options
        Adds the subcommand's options to its parser.
    run
        Does the work on the parsed arguments and returns the exit code. Heavy imports (the
        optics, torch, pymmcore-plus) go inside it, so that ``reflao --help`` stays fast.
    """

    name: str
    options: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]

    def help_texts(self) -> tuple[str, str]:
        """The help line and the description, from ``run``'s docstring.

        Under ``python -OO``, which strips docstrings, both are empty: the commands still run,
        their ``--help`` lists the options only.

        Raises
        ------
        ValueError
            If ``run`` has no docstring (a bug: every subcommand documents itself).
        """
        doc = inspect.getdoc(self.run)
        if not doc:
            if sys.flags.optimize >= 2:
                return "", ""
            raise ValueError(f"reflao {self.name}: {self.run.__name__} has no docstring, which "
                             "is its help; write one")
        first, _, rest = doc.partition("\n")
        line = first.strip().removesuffix(".")
        if line[1:2].islower():
            line = line[0].lower() + line[1:]
        return line, rest.strip()

    def add_to(self, subparsers: Any) -> argparse.ArgumentParser:
        """Add this subcommand to the ``reflao`` parser's subparsers; returns its parser."""
        help_line, description = self.help_texts()
        p: argparse.ArgumentParser = subparsers.add_parser(
            self.name, help=help_line, description=description)
        self.options(p)
        p.set_defaults(func=self.run)
        return p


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


def float_between(low: float, high: float) -> Callable[[str], float]:
    """An option parser of finite numbers ``low < x < high``: ``type=float_between(0, 1)``.

    Besides those of :func:`finite_float`, its errors read ``must be > 0, got 0`` and
    ``must be < 1, got 1``.
    """
    above = _bounded(finite_float, low, exclusive=True)

    def parse_between(text: str) -> float:
        v = above(text)
        if v >= high:
            raise argparse.ArgumentTypeError(f"must be < {high:g}, got {text}")
        return v

    return parse_between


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


# ----------------------------------------------------------------------------- output paths
def check_output_dir(path: str | os.PathLike[str], option: str = "--out") -> Path:
    """Check, before any work, that a command can create or fill the directory ``path``.

    ``path`` is an existing writable directory, or does not exist and its nearest existing
    ancestor is a writable directory (the command creates the folders between). Nothing is
    created here.

    Parameters
    ----------
    path
        The directory as given.
    option
        The option that gave it (``"--out"``), for the message.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ValueError
        One line naming the option, the path, the problem and what to do: an existing file
        where the directory should be, a file among its parents, or no write permission.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise ValueError(f"{option} {p} is a file, not a directory: choose another {option} "
                             "or remove the file")
        if not os.access(p, os.W_OK | os.X_OK):
            raise ValueError(f"{option} {p}: the directory is not writable (permission denied): "
                             f"fix its permissions or choose another {option}")
        return p
    _check_creatable(p, option)
    return p


def check_output_file(path: str | os.PathLike[str], option: str) -> Path:
    """Check, before any work, that a command can write the file ``path`` (a figure, a report).

    Its folder must exist and be a writable directory (figures are saved into an existing
    folder, not one created for them); ``path`` itself must not be a directory, and an existing
    file must be writable. ``option`` (``"--figure"``) names the file in the one-line
    ``ValueError`` (the option, the path, the problem and what to do), as
    :func:`check_output_dir` does; returns ``path`` as a :class:`pathlib.Path`.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{option} {p} is a directory: give a file name (e.g. {p / 'out.png'})")
    parent = p.parent
    if not parent.exists():
        raise ValueError(f"{option} {p}: the folder {parent} does not exist: create it first or "
                         f"choose another {option}")
    if not parent.is_dir():
        raise ValueError(f"{option} {p}: {parent} is a file, not a folder: choose another "
                         f"{option}")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{option} {p}: the file is not writable (permission denied): fix its "
                         f"permissions or choose another {option}")
    if not p.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {p}: the folder {parent} is not writable (permission "
                         f"denied): choose another {option}")
    return p


def _check_creatable(p: Path, option: str) -> None:
    ancestor = p.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{option} {p}: {ancestor} is a file, not a directory: choose another "
                         f"{option}")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {p}: cannot create it in {ancestor} (permission denied): "
                         f"choose another {option}")


def output_dir(option: str = "--out") -> Callable[[str], str]:
    """An option parser of output directories, checked when the command line is parsed.

    ``type=output_dir("--out")``: :func:`check_output_dir` at parse time, so a bad path is an
    argparse error (``argument --out: ...``) before any work; the value stays the string given.
    """
    return _as_option_type(check_output_dir, option)


def output_file(option: str) -> Callable[[str], str]:
    """An option parser of output files (``type=output_file("--figure")``).

    :func:`check_output_file` at parse time, as :func:`output_dir` does for directories.
    """
    return _as_option_type(check_output_file, option)


def _as_option_type(check: Callable[[str, str], Any], option: str) -> Callable[[str], str]:
    def parse(text: str) -> str:
        try:
            check(text, option)
        except ValueError as exc:
            # argparse names the option itself: drop our own "--out " prefix
            message = str(exc)
            raise argparse.ArgumentTypeError(message.removeprefix(f"{option} ")) from None
        return text

    return parse


# ----------------------------------------------------------------------------- torch devices
def torch_device(text: str | None, option: str = "--device") -> Any:
    """Check a ``--device`` value against this torch before any work; ``None`` stays ``None``.

    Parameters
    ----------
    text
        ``cpu``, ``cuda``, ``cuda:1``, ``mps``... as given, or ``None`` (the command's default).
    option
        The option, for the message.

    Returns
    -------
    torch.device or None
        The device.

    Raises
    ------
    ValueError
        Not a device name torch knows, or a GPU this torch build or machine does not have (torch
        itself would fail late, with an ``AssertionError`` for CUDA on a CPU-only build).
    """
    if text is None:
        return None
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"{option} {text!r} is not a torch device: use cpu, cuda, cuda:N or "
                         "mps") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else "no CUDA GPU visible"
            raise ValueError(f"{option} {text}: this torch ({torch.__version__}, {build}) "
                             "cannot use CUDA: use --device cpu, or install a CUDA torch")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"{option} {text}: this machine has {count} CUDA device(s), "
                             f"cuda:0..cuda:{count - 1}")
    elif dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(f"{option} {text}: MPS (Apple GPU) is not available here: use "
                             "--device cpu")
    elif dev.type != "cpu":
        raise ValueError(f"{option} {text}: napari-reflao runs on cpu, cuda or mps, not "
                         f"{dev.type}")
    return dev


# ----------------------------------------------------------------------------- the simulator
def add_simulator_options(p: Any, when: str, camera_default: str = "192") -> None:
    """Add ``--pupil-size --camera-size --ideal --noiseless --rig`` (see :func:`simulator_parts`).

    Parameters
    ----------
    p
        The subcommand's parser.
    when
        What the help says the options apply to (``"direct backend: "``).
    camera_default
        The default of ``--camera-size`` as the help says it (pixels).
    """
    p.add_argument("--pupil-size", type=int, default=None, metavar="N",
                   help=f"{when}pupil grid in pixels (default 128)")
    p.add_argument("--camera-size", type=int, default=None, metavar="M",
                   help=f"{when}camera crop in pixels (default {camera_default})")
    p.add_argument("--ideal", action="store_true",
                   help=f"{when}no imperfections (default: a real rig's, typical)")
    p.add_argument("--noiseless", action="store_true",
                   help=f"{when}no camera noise (default: photon and read noise)")
    p.add_argument("--rig", default=None, metavar="PROFILE",
                   help=f"{when}simulate this rig (a profile from `reflao calibrate rig`: its "
                        "optics, imperfections, camera planes and noise) instead of the "
                        "typical one, as its patterns see it: its measured excitation "
                        "aberration cancelled by the system correction `reflao correct` "
                        "shows")


def add_layer_options(p: Any, scale_help: str, reflector: str) -> None:
    """Add ``--seed --scale --layer-distance-um``: a seeded random layer above a reflector.

    The layer is the paper's recipe times ``--scale`` (default 0.25), ``--layer-distance-um``
    (default 500 micrometres) above the reflector; ``--seed`` (default 0) draws it.

    Parameters
    ----------
    p
        The subcommand's parser.
    scale_help
        The help of ``--scale`` before ``(default 0.25)``.
    reflector
        What the help calls the reflector (``"mirror"``).
    """
    p.add_argument("--seed", type=int, default=0, metavar="K", help="sample seed (default 0)")
    p.add_argument("--scale", type=float_at_least(0), default=0.25, metavar="S",
                   help=f"{scale_help} (default 0.25)")
    p.add_argument("--layer-distance-um", type=float_above(0), default=500.0, metavar="L",
                   help=f"layer distance above the {reflector}, micrometres (default 500)")


def simulator_parts(args: argparse.Namespace) -> dict[str, Any]:
    """The forward model's parts from ``--pupil-size --camera-size --ideal --noiseless --rig``.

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
    from dataclasses import replace

    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, RigProfile

    sizes = {k: v for k, v in (("pupil_size_px", args.pupil_size),
                               ("camera_size_px", args.camera_size)) if v is not None}
    rig = getattr(args, "rig", None)
    if rig is not None:
        if args.ideal:
            raise ValueError("--ideal and --rig both say what the simulated rig is: give one")
        profile = RigProfile.load(rig)
        return {
            "params": profile.params.with_(**sizes),
            # patterns are shown above the system correction: the excitation's own part is gone
            "imperfections": profile.as_corrected().imperfections,
            "camera": replace(profile.camera, noise=False) if args.noiseless else profile.camera,
        }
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
        ``name`` (the subcommand), ``argv`` (every parsed option but the handler and
        ``--debug``) and ``version``.
    """
    return {
        "name": args.command,
        # --debug changes how errors print, not the results: it is not recorded
        "argv": {k: v for k, v in vars(args).items() if k not in ("func", "debug")},
        "version": __version__,
    }


def progress_wanted(args: argparse.Namespace) -> bool:
    """Whether a command shows progress bars: on a terminal, without ``--json``, on rank 0.

    A bar goes to stderr; it is drawn only when both stdout and stderr are a terminal, so that
    ``reflao evaluate ... > results.txt`` or ``| tee`` gets the results alone.

    Parameters
    ----------
    args
        The parsed arguments (``json`` is read when the command has that option).

    Returns
    -------
    bool
        True for an interactive run.
    """
    if getattr(args, "json", False) or not is_rank0():
        return False
    return _on_terminal()


def _on_terminal() -> bool:
    return sys.stdout.isatty() and sys.stderr.isatty()


class Progress:
    """A ``progress(done, total)`` callback that draws a tqdm bar, or nothing when ``show`` is off.

    The bar opens on the first call (tqdm is imported then) and follows ``done``; ``total`` may
    change between calls. Use it as a context manager, so that the bar is closed before the
    results are printed.

    Parameters
    ----------
    show
        Draw the bar (:func:`progress_wanted`); off, every call is a no-op.
    desc, unit
        The bar's label and unit (``"stack"``, ``"sample"``...).
    leave
        Keep the finished bar on the terminal (default: erase it, the results follow).
    """

    def __init__(self, show: bool, *, desc: str, unit: str, leave: bool = False) -> None:
        self.show = show
        self.desc = desc
        self.unit = unit
        self.leave = leave
        self._bar: Any = None

    def __call__(self, done: int, total: int) -> None:
        """Move the bar to ``done`` of ``total``."""
        if not self.show:
            return
        if self._bar is None:
            self._bar = progress_bar(total=total, initial=done, unit=self.unit, desc=self.desc,
                                     leave=self.leave)
            return
        if self._bar.total != total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        """Close the bar (if one was drawn); a later call draws a new one."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        """The callback itself."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the bar, whether the work ended or failed."""
        self.close()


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
