"""The ``reflao`` parser, and :func:`main`: dispatch, one-line errors and exit codes."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from napari_reflao import __version__
from napari_reflao.cli import _correction, _data, _optics, _training
from napari_reflao.cli._common import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE

if TYPE_CHECKING:
    from collections.abc import Sequence

# the groups of subcommands, in the order `reflao --help` lists them: a user's path from the
# optics alone to data, networks and a corrected microscope
_GROUPS = (_optics, _data, _training, _correction)


def build_parser() -> argparse.ArgumentParser:
    """The ``reflao`` argument parser with every subcommand registered.

    Building it imports no torch, Qt or napari, nor the optics (numpy only, for the dataset kinds
    and the presets): each command imports what it needs when it runs.

    Returns
    -------
    argparse.ArgumentParser
        Parsed arguments carry ``command`` (the subcommand's name, ``None`` without one) and
        ``func`` (its handler, ``args -> exit code``).
    """
    parser = argparse.ArgumentParser(
        prog="reflao",
        description="napari-reflao: adaptive optics from reflected light (simulation, analysis).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="<command>")
    for group in _GROUPS:
        group.register(subparsers)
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
        0 on success, 2 for bad input (one ``reflao <cmd>: error: ...`` line on stderr),
        130 when interrupted.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, --version, or an argparse usage error (already printed)
        if isinstance(exc.code, int):
            return exc.code
        return EXIT_OK if exc.code is None else EXIT_USAGE
    if args.command is None:
        parser.print_usage(sys.stderr)
        print("reflao: error: a command is required (see reflao --help)", file=sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except ValueError as exc:
        # bad input found below the parser: one line, as argparse reports a bad option
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"reflao {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"reflao {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
