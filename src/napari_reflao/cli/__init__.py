"""The ``reflao`` command line.

One subcommand per task, grouped by what they work on:

- ``_optics``: ``sensing``, ``stack`` (the simulated optics alone);
- ``_data``: ``simulate`` (datasets);
- ``_training``: ``train``, ``evaluate`` (the networks); ``_uncertainty``: ``train-uncertainty``;
- ``_correction``: ``demo``, ``correct``, ``calibrate`` (a microscope, corrected);
- ``_common``: what they share (exit codes, option parsers, JSON output, progress bars);
- ``_main``: the parser, :func:`main`, one-line errors and exit codes.

A subcommand is two functions in its group's module and one line of its ``COMMANDS``, so others
can be added in the same style:

- ``_<name>_options(p)`` adds its options to its parser;
- ``_cmd_<name>(args) -> int`` does the work and returns the exit code. Its docstring is the
  help: the first line is what ``reflao --help`` lists, the rest the description of
  ``reflao <name> --help``. Heavy imports (the optics, torch, pymmcore-plus) go inside it, so
  ``reflao --help`` stays fast;
- ``Subcommand("<name>", _<name>_options, _cmd_<name>)`` in the module's ``COMMANDS``
  (``_common.Subcommand`` builds the parser); a new group goes into ``_main._GROUPS``.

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
