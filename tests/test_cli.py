"""The ``reflao`` command line, run in-process."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from napari_reflao.cli import main

TINY = ["--modes", "6", "--pupil-size", "32", "--camera-size", "32"]


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on one line
    return json.loads(out)


def test_sensing_json_reports_the_analysis(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, ["sensing", *TINY, "--json"])
    for key in (
        "n_modes",
        "columns",
        "singular_values",
        "rank",
        "null_space_dim",
        "rank_exc",
        "rank_det",
        "null_space",
        "modes",
        "parity_summary",
        "rtol",
        "threshold",
        "exc_rad",
        "det_rad",
        "config",
        "command",
    ):
        assert key in d, key
    assert d["n_modes"] == 6
    assert len(d["modes"]) == 10
    assert set(d["modes"][0]) >= {
        "j", "path", "parity", "sensitivity", "separability", "pairwise_separability",
        "crb_rad", "crb_one_path_rad", "separable",
    }
    assert d["config"]["params"]["pupil_size_px"] == 32
    assert d["config"]["imperfections_ideal"] is False  # --typical is the default
    assert d["command"]["name"] == "sensing"
    assert all(c == 0.0 for c in d["exc_rad"])  # default operating point: zero


def test_sensing_ideal_json_finds_the_parity_null_space(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, ["sensing", *TINY, "--ideal", "--scale", "0.3", "--seed", "2", "--json"])
    assert d["config"]["imperfections_ideal"] is True
    assert d["null_space_dim"] == 5
    assert abs(sum(c * c for c in d["exc_rad"]) ** 0.5 - 0.3) < 1e-12


def test_sensing_with_a_layer(capsys: pytest.CaptureFixture[str]) -> None:
    d = _json(capsys, ["sensing", *TINY, "--ideal", "--layer-distance-um", "500", "--json"])
    sample = d["config"]["sample"]
    assert sample["layer_distance_um"] == 500.0
    assert abs(sum(c * c for c in sample["layer_rad"]) ** 0.5 - 2.0) < 1e-12  # default 2 rad RMS
    assert d["null_space_dim"] < 5


def test_sensing_prints_a_table_by_default(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sensing", *TINY]) == 0
    out = capsys.readouterr().out
    assert "Sensing analysis" in out and "separ" in out and "median" in out


def test_sensing_says_full_rank_but_noise_amplification_above_the_threshold(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # typical imperfections: every mode distinguishable in principle, none separable at 0.1
    assert main(["sensing", *TINY]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "Full rank (10 of 10, no null space)" in text
    assert "distinguishable in principle" in text
    assert "But no mode reaches separability 0.1" in text
    assert "amplify the camera noise on a coefficient, is" in text
    assert "above the 10x the threshold allows, so 0 of 10 count as separable" in text
    d = _json(capsys, ["sensing", *TINY, "--json"])
    assert d["rank"] == 10 and not any(m["separable"] for m in d["modes"])
    assert d["conclusion"].startswith("Full rank (10 of 10")
    # the ideal instrument: rank-deficient, nothing to separate at all
    d = _json(capsys, ["sensing", *TINY, "--ideal", "--json"])
    assert d["conclusion"].startswith("Rank 5 of 10: 5 combinations")
    assert "more than a million (separability ~0)" in d["conclusion"]


@pytest.mark.parametrize(
    "argv",
    [
        ["sensing", "--pupil-size", "15"],  # OpticalParams refuses: ValueError
        ["sensing", *TINY, "--modes", "1"],
        ["sensing", "--pupil-size", "32", "--camera-size", "96"],  # field beyond the period
    ],
)
def test_bad_values_exit_2_with_one_error_line(
    capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("reflao sensing: error: ")
    assert "Traceback" not in err[0]


@pytest.mark.parametrize(
    "argv",
    [
        ["sensing", "--scale", "-1"],
        ["sensing", "--modes", "many"],
        ["sensing", "--ideal", "--typical"],
        ["sensing", "--no-such-option"],
        ["no-such-command"],
        [],
    ],
)
def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    assert main(argv) == 2
    assert "error:" in capsys.readouterr().err


def test_help_and_version_exit_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    assert "sensing" in capsys.readouterr().out
    assert main(["sensing", "--help"]) == 0
    assert "--layer-distance-um" in capsys.readouterr().out
    assert main(["--version"]) == 0
    assert "reflao" in capsys.readouterr().out



def test_every_subcommand_lists_its_help_line_and_describes_itself(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from napari_reflao.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    listed = {a.dest: a.help for a in sub._choices_actions}
    assert list(listed) == ["sensing", "stack", "simulate", "check", "train", "evaluate",
                            "train-uncertainty", "demo", "correct", "calibrate", "rig", "config"]
    for name, command in sub.choices.items():
        assert listed[name] and not listed[name].endswith("."), name
        assert len(command.description or "") > 80, name
        assert command.get_default("func").__name__ == "_cmd_" + name.replace("-", "_")
    assert listed["calibrate"].startswith("SLM-half")  # an acronym keeps its capitals
    assert listed["sensing"].startswith("which excitation")


def test_a_subcommand_takes_its_words_from_its_docstring() -> None:
    from napari_reflao.cli._common import Subcommand

    def _cmd_tiny(args: argparse.Namespace) -> int:
        """Count the beads.

        Counts them, one by one,
        and prints the number.
        """
        return 0

    def _options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--n", type=int, default=3)

    parser = argparse.ArgumentParser(prog="reflao")
    Subcommand("tiny", _options, _cmd_tiny).add_to(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["tiny", "--n", "4"])
    assert (args.n, args.func) == (4, _cmd_tiny)
    assert Subcommand("tiny", _options, _cmd_tiny).help_texts() == (
        "count the beads", "Counts them, one by one,\nand prints the number.")

    def _cmd_mute(args: argparse.Namespace) -> int:
        return 0

    with pytest.raises(ValueError, match="_cmd_mute has no docstring"):  # unless python -OO
        Subcommand("mute", _options, _cmd_mute).add_to(
            argparse.ArgumentParser().add_subparsers())

def test_operating_point_and_layer_draws_are_independent(
    capsys: pytest.CaptureFixture[str],
) -> None:
    base = ["sensing", *TINY, "--ideal", "--layer-distance-um", "500", "--json"]
    a = _json(capsys, base)
    b = _json(capsys, [*base, "--scale", "0.3"])
    assert a["config"]["sample"]["layer_rad"] == b["config"]["sample"]["layer_rad"]
    assert a["exc_rad"] != b["exc_rad"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sensing", "--scale", "-1"], "argument --scale: must be >= 0, got -1"),
        (["sensing", "--layer-distance-um", "0"],
         "argument --layer-distance-um: must be > 0, got 0"),
        (["sensing", "--threshold", "inf"], "argument --threshold: must be finite, got inf"),
        (["sensing", "--threshold", "x"], "argument --threshold: not a number: 'x'"),
        (["train", "--preset", "network1", "--on-the-fly", "--epochs", "0"],
         "argument --epochs: must be >= 1, got 0"),
        (["train", "--preset", "network1", "--on-the-fly", "--epochs", "two"],
         "argument --epochs: not an integer: 'two'"),
        (["evaluate", "--model", "m", "--simulate", "2", "--seed", "-1"],
         "argument --seed: must be >= 0, got -1"),
    ],
)
def test_a_bad_option_value_names_the_option_and_its_bound(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert main(argv) == 2
    assert f"reflao {argv[0]}: error: {message}" in capsys.readouterr().err


_HELP_OF_EVERY_COMMAND = """
import contextlib, io, sys
from napari_reflao.cli import main
commands = ("sensing", "stack", "simulate", "check", "train", "evaluate", "demo", "correct",
            "calibrate")
with contextlib.redirect_stdout(io.StringIO()):
    assert main(["--help"]) == 0
    for command in commands:
        assert main([command, "--help"]) == 0
heavy = ("torch", "napari", "qtpy", "PyQt5", "PyQt6", "PySide2", "PySide6")
print(sorted(m for m in sys.modules if m.split(".")[0] in heavy))
"""


def test_help_imports_neither_torch_nor_napari_nor_qt() -> None:
    # a fresh interpreter: this test process has long imported all three
    r = subprocess.run([sys.executable, "-c", _HELP_OF_EVERY_COMMAND], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_python_m_runs_the_command_line_as_torchrun_does() -> None:
    r = subprocess.run([sys.executable, "-m", "napari_reflao.cli", "--version"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith("reflao ")


def test_the_command_line_runs_under_python_OO_which_strips_the_help() -> None:
    code = ("import contextlib, io\nfrom napari_reflao.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            "    assert main(['sensing', '--help']) == 0\n"
            "assert '--pupil-size' in out.getvalue()\n"
            "assert main(['calibrate', 'centre', '--half', 'top']) == 2\n")
    r = subprocess.run([sys.executable, "-OO", "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
