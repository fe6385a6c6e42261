"""The shipped configs: found by file name from any folder, listed and copied by `reflao config`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pymmcore_plus.experimental.unicore import UniMMCore

from napari_reflao.cli import main
from napari_reflao.devices import ConfigError, find_config, load_config, shipped_configs

CONFIGS = Path(__file__).parents[1] / "mm_config"


def test_every_config_in_mm_config_is_a_shipped_config():
    shipped = shipped_configs()
    assert set(shipped) == {p.name for p in CONFIGS.glob("*.cfg")}
    assert {"reflao_sim.cfg", "reflao_demo_adapters.cfg", "reflao_rig.cfg"} <= set(shipped)
    for name, path in shipped.items():
        assert path.read_bytes() == (CONFIGS / name).read_bytes()


def test_a_bare_file_name_finds_the_shipped_config_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    found = find_config("reflao_demo_adapters.cfg")
    assert found is not None and found.read_bytes() == (
        CONFIGS / "reflao_demo_adapters.cfg").read_bytes()
    # a file of that name in the working directory comes first
    own = tmp_path / "reflao_demo_adapters.cfg"
    own.write_text("# the lab's own\n")
    assert find_config("reflao_demo_adapters.cfg") == own.resolve()
    # a name with a folder is not looked up among the shipped ones
    assert find_config("elsewhere/reflao_rig.cfg") is None
    assert find_config("no_such.cfg") is None


def test_load_config_takes_a_shipped_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    core = UniMMCore()
    try:
        load_config(core, "reflao_sim.cfg")
        assert core.getSLMDevice() == "SLM"
        assert Path(core.systemConfigurationFile()).read_bytes() == (
            CONFIGS / "reflao_sim.cfg").read_bytes()
    finally:
        core.unloadAllDevices()


def test_a_missing_config_names_the_shipped_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"does not exist; the shipped configs load by name "
                                          r"\(reflao_demo_adapters.cfg, reflao_rig.cfg, "
                                          r"reflao_sim.cfg; `reflao config` lists them\)"):
        load_config(UniMMCore(), "reflao_typo.cfg")


def test_reflao_config_lists_the_shipped_configs(capsys):
    assert main(["config", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["configs"]
    by_name = {r["name"]: r for r in rows}
    assert set(by_name) >= {"sim", "demo-adapters", "rig"}
    assert by_name["rig"]["file"] == "reflao_rig.cfg"
    assert by_name["rig"]["summary"].startswith("TEMPLATE for the real rig")
    assert by_name["demo-adapters"]["summary"].endswith("plus the simulated SLM and bench.")
    assert Path(by_name["sim"]["path"]).is_file()
    assert main(["config"]) == 0
    table = capsys.readouterr().out
    assert "rig" in table and "reflao_rig.cfg: TEMPLATE for the real rig" in table


def test_reflao_config_copies_the_rig_template_to_adapt(tmp_path, capsys):
    dest = tmp_path / "my_rig.cfg"
    assert main(["config", "--copy", "rig", str(dest)]) == 0
    assert dest.read_bytes() == (CONFIGS / "reflao_rig.cfg").read_bytes()
    assert f"copied reflao_rig.cfg to {dest}" in capsys.readouterr().out
    # into a folder, under its own name, by file name too
    assert main(["config", "--copy", "reflao_demo_adapters.cfg", str(tmp_path), "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["to"] == str(tmp_path / "reflao_demo_adapters.cfg")
    assert (tmp_path / "reflao_demo_adapters.cfg").is_file()


def test_reflao_config_does_not_replace_a_file_without_force(tmp_path, capsys):
    dest = tmp_path / "my_rig.cfg"
    dest.write_text("# edited by hand\n")
    assert main(["config", "--copy", "rig", str(dest)]) == 2
    err = capsys.readouterr().err
    assert f"{dest} already exists: choose another destination or add --force" in err
    assert dest.read_text() == "# edited by hand\n"
    assert main(["config", "--copy", "rig", str(dest), "--force"]) == 0
    assert dest.read_bytes() == (CONFIGS / "reflao_rig.cfg").read_bytes()


def test_reflao_config_refuses_an_unknown_name_and_a_missing_folder(tmp_path, capsys):
    assert main(["config", "--copy", "rigg", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no shipped config named 'rigg': choose one of demo-adapters" in err
    assert "rig (reflao_rig.cfg)" in err and err.count("\n") == 1
    assert main(["config", "--copy", "rig", str(tmp_path / "no" / "x.cfg")]) == 2
    assert f"the folder {tmp_path / 'no'} does not exist" in capsys.readouterr().err
