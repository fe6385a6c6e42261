"""What a PyPI page, the napari hub and pip read: metadata, extras, links, platforms, size.

The wheel itself is built, installed into a fresh virtual environment and run by
``scripts/check_wheel.sh`` (CI); these tests check what can be read without building it.
"""

from __future__ import annotations

import re
import tomllib
import zlib
from importlib.metadata import PackageNotFoundError, metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.version import Version

from napari_reflao.network import SHIPPED_MODELS

REPO = Path(__file__).parents[1]
PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
MODELS = REPO / "src" / "napari_reflao" / "models"
WHEEL_BUDGET_BYTES = 60_000_000  # the wheel's limit (scripts/check_wheel.sh)
CODE_BYTES = 1_500_000  # the rest of the wheel, compressed (0.5 MB on 2026-12-23)


def _requirements() -> list[Requirement]:
    return [Requirement(r) for r in PROJECT["dependencies"]]


def test_requires_python_is_what_every_installed_dependency_requires():
    ours = SpecifierSet(PROJECT["requires-python"])
    oldest = min(v for v in (Version(f"3.{m}") for m in range(8, 20)) if v in ours)
    assert oldest == Version("3.11")  # zarr 3 (the stores) needs it
    for req in _requirements():
        if req.marker is not None and not req.marker.evaluate():
            continue
        try:
            theirs = metadata(req.name)["Requires-Python"]
        except PackageNotFoundError:
            pytest.fail(f"dependency {req.name} is not installed")
        if theirs:
            assert oldest in SpecifierSet(theirs), (req.name, theirs)


@pytest.mark.parametrize(
    ("platform", "machine", "wanted"),
    [
        ("linux", "x86_64", True),
        ("win32", "AMD64", True),
        ("darwin", "arm64", True),
        ("darwin", "x86_64", True),
        ("linux", "aarch64", False),  # no wheel: pip would build the C++ adapters from source
        ("win32", "ARM64", False),
    ],
)
def test_mm_test_adapters_is_a_dependency_only_where_it_has_wheels(platform, machine, wanted):
    req = next(r for r in _requirements() if r.name == "mm-test-adapters")
    assert req.marker is not None
    env = {"sys_platform": platform, "platform_machine": machine}
    assert req.marker.evaluate(env) is wanted


def test_the_extras_follow_napari_all_brings_a_qt_binding():
    extras = PROJECT["optional-dependencies"]
    assert extras["all"] == ["napari[all]", "napari-reflao[dask]"]  # and Dask generation
    assert extras["dask"] == ["dask>=2024.8", "distributed>=2024.8"]
    for binding in ("pyqt6", "pyside6", "qt"):
        assert extras[binding] == [f"napari[{binding}]"]
    assert {"test", "dev"} <= set(extras)
    bindings = {"pyqt5", "pyqt6", "pyside2", "pyside6"}
    assert not any(r.name.lower() in bindings for r in _requirements())  # a plain install: none


def test_the_metadata_a_pypi_page_and_the_napari_hub_show():
    assert PROJECT["license"] == "BSD-3-Clause"
    assert PROJECT["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text(encoding="utf-8")
    assert text.startswith("BSD 3-Clause License") and "Neither the name" in text
    classifiers = PROJECT["classifiers"]
    assert "Framework :: napari" in classifiers
    assert any(c.startswith("Development Status ::") for c in classifiers)
    assert any(c.startswith("Operating System ::") for c in classifiers)
    assert not any(c.startswith("License ::") for c in classifiers)  # PEP 639: the expression
    versions = [c.rsplit(" ", 1)[1] for c in classifiers
                if re.fullmatch(r"Programming Language :: Python :: 3\.\d+", c)]
    assert versions and all(Version(v) in SpecifierSet(PROJECT["requires-python"])
                            for v in versions)
    urls = PROJECT["urls"]
    for key in ("Homepage", "Source Code", "Bug Tracker", "Documentation", "User Support"):
        assert urls[key].startswith(urls["Source Code"]), key
    assert re.fullmatch(r"https://github\.com/[\w.-]+/[\w.-]+", urls["Source Code"])


def test_every_readme_link_is_absolute_and_points_into_the_project():
    source = PROJECT["urls"]["Source Code"]
    text = (REPO / "README.md").read_text(encoding="utf-8")
    inline = re.findall(r"\]\(([^)\s]+)\)", text)
    refs = re.findall(r"^\[[^\]]+\]:\s*(\S+)", text, flags=re.MULTILINE)
    targets = inline + refs
    assert len(targets) >= 15
    for target in targets:
        assert target.startswith(f"{source}/"), f"README link {target} is not under {source}"
        m = re.match(rf"{re.escape(source)}/(?:blob|raw|tree)/main/([^#]+)", target)
        assert m is not None, target
        assert (REPO / m.group(1)).exists(), f"README links to {m.group(1)}, which is not here"
    used = set(re.findall(r"\]\[([^\]]+)\]", text))
    defined = set(re.findall(r"^\[([^\]]+)\]:", text, flags=re.MULTILINE))
    assert used == defined, (used - defined, defined - used)


def test_the_readme_tells_a_user_how_to_install_before_the_developer_quick_start():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    install, dev = text.index("## Install"), text.index("## Developer quick start")
    assert install < dev
    assert 'pip install "napari-reflao[all]"' in text[install:dev]
    assert "Plugins > Install/Uninstall Plugins" in text[install:dev]
    assert "reflao config --copy rig" in text[install:dev].replace("\n", " ")


def test_every_config_goes_into_the_wheel():
    tool = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    include = tool["hatch"]["build"]["targets"]["wheel"]["force-include"]
    assert include.get("mm_config") == "napari_reflao/mm_config"


def _deflated_bytes(path: Path) -> int:
    """The size of a file in a wheel: zip's deflate at its default level (hatchling's)."""
    packer = zlib.compressobj(6, zlib.DEFLATED, -15)
    n = 0
    with path.open("rb") as f:
        while chunk := f.read(1 << 22):
            n += len(packer.compress(chunk))
    return n + len(packer.flush())


def test_only_the_shipped_models_are_committed_and_they_fit_the_wheel():
    folders = sorted(p.name for p in MODELS.iterdir() if p.is_dir())
    assert folders == sorted(SHIPPED_MODELS), (
        "src/napari_reflao/models/ holds only the shipped models (docs/networks.md, "
        "'Committing a model file')")
    packed = sum(_deflated_bytes(f) for f in MODELS.rglob("*") if f.is_file())
    assert packed <= WHEEL_BUDGET_BYTES - CODE_BYTES, (
        f"the shipped models take {packed} bytes in the wheel: store them in float16 "
        "(scripts/ship_model.py) or ship fewer")
