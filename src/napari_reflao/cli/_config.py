"""``reflao config``: the Micro-Manager configs that come with napari-reflao, and copies of them."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from napari_reflao.cli._common import EXIT_OK, Subcommand, print_json

if TYPE_CHECKING:
    import argparse

_PREFIX, _SUFFIX = "reflao_", ".cfg"


def _short(file_name: str) -> str:
    """``reflao_demo_adapters.cfg`` -> ``demo-adapters``, the name ``--copy`` takes."""
    return file_name.removeprefix(_PREFIX).removesuffix(_SUFFIX).replace("_", "-")


def _summary(path: Path) -> str:
    """The first paragraph of a config's head comment, less its ``napari-reflao:`` lead."""
    lines = []
    try:
        with path.open(encoding="utf-8") as f:
            for line in f:
                text = line.strip()
                if not text.startswith("#") or text.startswith("#py ") or text == "#":
                    break
                lines.append(text.lstrip("#").strip())
    except (OSError, UnicodeDecodeError):
        return ""
    text = " ".join(lines)
    return text.split(":", 1)[1].strip() if text.startswith("napari-reflao:") else text


def _config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--copy", nargs=2, metavar=("NAME", "DEST"), default=None,
                   help="copy a shipped config (sim, demo-adapters, rig, or its file name) to "
                        "DEST, a file or an existing folder, to adapt it (e.g. --copy rig "
                        "my_rig.cfg)")
    p.add_argument("--force", action="store_true",
                   help="with --copy: replace a file already at DEST")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def _cmd_config(args: argparse.Namespace) -> int:
    """List the Micro-Manager configs that come with napari-reflao, or copy one to adapt it.

    Without options: each shipped config's short name, file name, where it lies and what it
    is. Every command that takes --config (demo, correct, calibrate) also takes a shipped
    config's file name, e.g. `reflao demo --config reflao_demo_adapters.cfg`, from any folder.
    `reflao config --copy rig my_rig.cfg` writes the real-rig template (Basler cameras through
    Multi Camera, the Meadowlark SLM) where you can edit it; docs/hardware.md says what to fill
    in. An existing file is not replaced without --force.
    """
    from napari_reflao.devices import shipped_configs

    configs = shipped_configs()
    if not configs:
        raise ValueError("no shipped configs found next to the package (a broken install?): "
                         "reinstall napari-reflao")
    if args.copy is None:
        rows = [{"name": _short(n), "file": n, "path": str(p), "summary": _summary(p)}
                for n, p in configs.items()]
        if args.json:
            print_json({"configs": rows})
        else:
            width = max(len(r["name"]) for r in rows)
            for r in rows:
                print(f"{r['name']:<{width}}  {r['file']}: {r['summary']}\n"
                      f"{'':<{width}}  {r['path']}")
        return EXIT_OK
    name, dest_text = args.copy
    by_short = {_short(n): p for n, p in configs.items()}
    src = configs.get(name) or by_short.get(name)
    if src is None:
        choices = ", ".join(f"{s} ({n})" for s, n in zip(by_short, configs, strict=True))
        raise ValueError(f"no shipped config named {name!r}: choose one of {choices}")
    dest = Path(dest_text).expanduser()
    if dest.is_dir():
        dest = dest / src.name
    if not dest.parent.is_dir():
        raise ValueError(f"--copy {name} {dest_text}: the folder {dest.parent} does not exist: "
                         "create it first or choose another destination")
    if dest.exists() and not args.force:
        raise ValueError(f"--copy {name} {dest_text}: {dest} already exists: choose another "
                         "destination or add --force to replace it")
    if dest.exists() and dest.resolve() == src:
        raise ValueError(f"--copy {name} {dest_text}: that is the shipped file itself: copy it "
                         "elsewhere")
    shutil.copyfile(src, dest)
    if args.json:
        print_json({"copied": _short(src.name), "from": str(src), "to": str(dest)})
    else:
        print(f"copied {src.name} to {dest}")
    return EXIT_OK


COMMANDS = (Subcommand("config", _config_options, _cmd_config),)
