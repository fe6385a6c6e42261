"""The ``reflao`` parser, and :func:`main`: dispatch, one-line errors and exit codes.

Every error a user can cause is one line on stderr, ``reflao <cmd>: error: <problem>: <what to
do>``, and exit code 2: bad option values (argparse, without its usage block), bad input found
below the parser (``ValueError``: model files, configs, stores, memory estimates...), files and
folders (``OSError``: missing, not writable, a file where a folder should be, a full disk),
memory (``MemoryError``, torch's allocator). Anything else is a bug of napari-reflao: one line
that says so, exit code 1. ``reflao --debug <cmd> ...`` (the flag is also accepted after the
command) or ``REFLAO_DEBUG=1`` prints the full traceback first, for a bug report. Ctrl-C exits
with 130.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
from typing import TYPE_CHECKING, NoReturn

from napari_reflao import __version__
from napari_reflao.cli import (
    _config,
    _correction,
    _data,
    _optics,
    _rig,
    _training,
    _uncertainty,
)
from napari_reflao.cli._common import EXIT_BUG, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE

if TYPE_CHECKING:
    from collections.abc import Sequence

# the groups of subcommands, in the order `reflao --help` lists them: a user's path from the
# optics alone to data, networks and a corrected microscope, then the configs it loads
_GROUPS = (_optics, _data, _training, _uncertainty, _correction, _rig, _config)

DEBUG_ENV = "REFLAO_DEBUG"
"""Environment variable: ``1`` (or ``true``, ``yes``) prints the traceback of any error."""

_MAX_MESSAGE_CHARS = 4000  # one error line at most (a config's problems are already capped)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``reflao <cmd>: error: <message> (see reflao <cmd> --help)``.

    argparse prints its usage block before the error; the usage is one ``--help`` away.
    """

    def error(self, message: str) -> NoReturn:
        """Print one line and exit with code 2, as argparse does."""
        self.exit(
            EXIT_USAGE, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n"
        )


def build_parser() -> argparse.ArgumentParser:
    """The ``reflao`` argument parser with every subcommand registered.

    Building it imports no torch, Qt or napari, nor the optics (numpy only, for the dataset kinds
    and the presets): each command imports what it needs when it runs.

    Returns
    -------
    argparse.ArgumentParser
        Parsed arguments carry ``command`` (the subcommand's name, ``None`` without one),
        ``func`` (its handler, ``args -> exit code``) and ``debug``.
    """
    parser = _Parser(
        prog="reflao",
        description="napari-reflao: adaptive optics from reflected light (simulation, analysis).",
        epilog=f"Errors are one line and exit code 2; --debug (or {DEBUG_ENV}=1) prints the "
        "traceback too, for a bug report.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help=f"print the full traceback of an error (also: {DEBUG_ENV}=1)",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="<command>")
    for group in _GROUPS:
        for command in group.COMMANDS:
            command.add_to(subparsers)
    for sub in subparsers.choices.values():
        # also after the command (`reflao train ... --debug`); SUPPRESS keeps the global value
        sub.add_argument(
            "--debug",
            action="store_true",
            default=argparse.SUPPRESS,
            help="print the full traceback of an error",
        )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``reflao`` command line; returns the exit code.

    Parameters
    ----------
    argv
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success; 2 for bad input (one ``reflao <cmd>: error: ...`` line on stderr, whatever
        the exception: see the module docstring); 1 for a bug (one line saying so); 130 when
        interrupted.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, --version, or an argparse usage error (already printed)
        if isinstance(exc.code, int):
            return exc.code
        return EXIT_OK if exc.code is None else EXIT_USAGE
    if args.command is None:
        print("reflao: error: a command is required (see reflao --help)", file=sys.stderr)
        return EXIT_USAGE
    debug = args.debug or os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes")
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print(f"reflao {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        if debug:
            import traceback

            traceback.print_exc()
        problem = describe_error(exc)
        if problem is None:
            todo = (
                "please report it with the traceback above"
                if debug
                else f"rerun with --debug (or {DEBUG_ENV}=1) and report the traceback"
            )
            print(
                f"reflao {args.command}: internal error (a bug in napari-reflao): "
                f"{type(exc).__name__}: {_one_line(str(exc))}: {todo}",
                file=sys.stderr,
            )
            return EXIT_BUG
        print(f"reflao {args.command}: error: {problem}", file=sys.stderr)
        return EXIT_USAGE


def describe_error(exc: BaseException) -> str | None:
    """The one-line ``<problem>: <what to do>`` of an error a user can cause; ``None``: a bug.

    Parameters
    ----------
    exc
        What a command raised.

    Returns
    -------
    str or None
        ``ValueError`` (bad input found below the parser) as its message; ``OSError`` as its
        system message, the path and a hint; ``MemoryError`` and torch's allocation failures as
        "out of memory" with what to make smaller. ``None`` for anything else.
    """
    if isinstance(exc, ValueError):
        return _one_line(str(exc)) or type(exc).__name__
    if isinstance(exc, MemoryError):
        return (
            f"out of memory ({_one_line(str(exc)) or 'MemoryError'}): use smaller sizes "
            "(--pupil-size, --camera-size, --batch-size) or free memory"
        )
    if isinstance(exc, OSError):
        return _describe_os_error(exc)
    if isinstance(exc, RuntimeError):
        text = str(exc)
        if "can't allocate memory" in text or "out of memory" in text.lower():
            return (
                f"out of memory ({_one_line(text)}): use smaller sizes (--batch-size, "
                "--pupil-size, a smaller network) or another --device"
            )
    return None


_OS_HINTS = {
    FileNotFoundError: "check the path (its folder must exist)",
    FileExistsError: "choose another path, or remove what is there",
    NotADirectoryError: "a part of the path is a file, not a folder: choose another path",
    IsADirectoryError: "a folder is where a file should be: give a file name",
    PermissionError: "check the permissions, or choose a path you can write to",
}
_ERRNO_HINTS = {
    code: hint
    for code, hint in (
        (getattr(errno, "ENOSPC", None), "free disk space or write elsewhere"),
        (getattr(errno, "EROFS", None), "the file system is read-only: write elsewhere"),
        (getattr(errno, "EDQUOT", None), "disk quota exceeded: free space or write elsewhere"),
    )
    if code is not None
}


def _describe_os_error(exc: OSError) -> str:
    what = exc.strerror or type(exc).__name__
    paths = [str(p) for p in (exc.filename, exc.filename2) if p is not None]
    where = f" {' -> '.join(paths)}" if paths else ""
    hint = _ERRNO_HINTS.get(exc.errno or 0) or next(
        (h for cls, h in _OS_HINTS.items() if isinstance(exc, cls)), None
    )
    if not exc.strerror:  # an OSError raised with a message of its own
        return _one_line(f"{exc}") + (f": {hint}" if hint else "")
    # an OSError that names its path in its message has no filename: no empty "path:" then
    return _one_line(f"{what}:{where}" if where else what) + (f": {hint}" if hint else "")


def _one_line(text: str) -> str:
    """``text`` on one line: its lines joined by ``"; "``, spaces collapsed, length capped."""
    lines = [" ".join(line.split()) for line in text.splitlines()]
    out = "; ".join(line for line in lines if line)
    if len(out) > _MAX_MESSAGE_CHARS:
        out = out[: _MAX_MESSAGE_CHARS - 3] + "..."
    return out
