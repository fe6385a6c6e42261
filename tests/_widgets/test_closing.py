"""Closing the viewer with every widget docked ends the process cleanly (issue 27: it crashed
in 3 of 4 runs, in a Python slot on ``destroyed`` run inside Qt's teardown)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


@pytest.mark.parametrize("run", range(3))
def test_closing_the_viewer_with_every_widget_docked_does_not_crash(tmp_path: Path, run: int):
    env = {**os.environ, "PYMM_LOG_FILE": "0", "PYTHONFAULTHANDLER": "1",
           "XDG_CACHE_HOME": str(tmp_path / "cache")}  # remembered form values of its own
    out = subprocess.run([sys.executable, str(HERE / "_close_viewer.py"), str(tmp_path / "icons")],
                         capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert "Fatal Python error" not in out.stderr, out.stderr[-4000:]
    assert out.returncode == 0, out.stderr[-4000:]
    assert out.stdout.strip().endswith("closed"), out.stdout + out.stderr[-4000:]
