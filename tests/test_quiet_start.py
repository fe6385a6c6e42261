"""A newcomer's first run: loading the simulated rig prints no ERROR line.

pymmcore-plus looks for Micro-Manager's C++ device adapters whenever a core is created and logs
an ERROR when it finds none. The simulated rig needs no C++ adapter; the ``mm-test-adapters``
dependency gives pymmcore-plus something to find on a plain install.
"""

from __future__ import annotations

import os
import subprocess
import sys

_LOAD_THE_SIM = (
    "from napari_reflao.acquisition import from_config\n"
    "from napari_reflao.demo import default_config_path\n"
    "from_config(default_config_path()).close()\n"
)


def _load(prelude: str = "") -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROMANAGER")}
    env["PYMM_LOG_FILE"] = "0"
    return subprocess.run([sys.executable, "-c", prelude + _LOAD_THE_SIM], capture_output=True,
                          text=True, env=env, timeout=120)


def test_loading_the_simulated_rig_prints_no_error():
    r = _load()
    assert r.returncode == 0, r.stderr
    assert "ERROR" not in r.stderr and "ERROR" not in r.stdout, r.stderr


def test_without_the_demo_adapters_pymmcore_plus_would_log_the_error():
    # the control: what a plain install printed before mm-test-adapters became a dependency
    r = _load("import sys\nsys.modules['mm_test_adapters'] = None\n")
    assert r.returncode == 0, r.stderr
    assert "Could not find a compatible Micro-Manager installation" in r.stderr
