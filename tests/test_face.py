"""The package's face: the names a script needs, importable from napari_reflao, lazily."""

from __future__ import annotations

import subprocess
import sys

import napari_reflao


def test_every_name_of_the_face_resolves_to_its_package():
    assert set(napari_reflao.__all__) == set(napari_reflao._FACE) | {"__version__"}
    for name in napari_reflao._FACE:
        value = getattr(napari_reflao, name)
        assert getattr(value, "__name__", name) == name


def test_importing_the_package_pulls_in_neither_torch_nor_qt():
    code = ("import sys, napari_reflao\n"
            "assert 'torch' not in sys.modules and 'qtpy' not in sys.modules, 'heavy import'\n"
            "napari_reflao.Microscope\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
