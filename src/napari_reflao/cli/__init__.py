"""The ``reflao`` command line.

One subcommand per task, grouped by what they work on:

- ``_optics``: ``sensing``, ``stack`` (the simulated optics alone);
- ``_data``: ``simulate`` (datasets);
- ``_training``: ``train``, ``evaluate`` (the networks);
- ``_correction``: ``demo``, ``correct``, ``calibrate`` (a microscope, corrected);
- ``_common``: what they share (exit codes, option parsers, JSON output, progress bars);
- ``_main``: the parser, :func:`main`, one-line errors and exit codes.

A subcommand is two functions in its group's module, so others can be added in the same style:

- ``add_<name>(subparsers)`` registers the subcommand and its options and sets
  ``func=_cmd_<name>``; append it to ``_main._SUBCOMMANDS``.
- ``_cmd_<name>(args) -> int`` does the work and returns the exit code. Heavy imports (the
  optics, torch, pymmcore-plus) go inside it, so ``reflao --help`` stays fast.

Errors a user can cause (bad options, ``ValueError`` raised anywhere below a command, file
system errors, running out of memory) print one line ``reflao <cmd>: error: <message>`` on
stderr and exit with code 2, as argparse does for bad options; no traceback. A command checks
its output paths (``_common.output_dir`` / ``output_file``) and ``--device``
(``_common.torch_device``) before any work. Anything else is a bug (one line, exit code 1);
``--debug`` or ``REFLAO_DEBUG=1`` prints the traceback (``_main``).

Examples
--------
>>> main(["sensing", "--ideal", "--modes", "6", "--pupil-size", "32", "--camera-size", "32"])
... # doctest: +SKIP
"""

from __future__ import annotations

from napari_reflao.cli._main import build_parser, main

__all__ = ["build_parser", "main"]
