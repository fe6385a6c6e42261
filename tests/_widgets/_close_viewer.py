"""Run in a fresh process by test_closing.py: dock every widget, use the rig, close the viewer.

``python _close_viewer.py ICON_DIR``; prints ``closed`` once ``viewer.close()`` and a garbage
collection returned.
"""

from __future__ import annotations

import gc
import sys
import time
from pathlib import Path


def offline_icons(folder: Path) -> None:
    """superqt's icon lookups (pyconify) go to the network; serve a local SVG instead."""
    import pyconify
    import superqt.iconify

    folder.mkdir(parents=True, exist_ok=True)
    count = iter(range(10**6))

    def svg_path(*_key: str, color: str | None = None, **_kw: object) -> Path:
        f = folder / f"icon_{next(count)}.svg"
        f.write_text('<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 24 24">'
                     f'<rect width="24" height="24" fill="{color or "currentColor"}"/></svg>')
        return f

    superqt.iconify.svg_path = svg_path  # type: ignore[attr-defined]
    pyconify.svg_path = svg_path  # type: ignore[assignment]


def main(icons: Path) -> None:
    offline_icons(icons)
    import napari
    import npe2
    from qtpy.QtWidgets import QApplication

    import napari_reflao

    pm = npe2.PluginManager.instance()
    pm.discover()
    if "napari-reflao" not in {m.name for m in pm.iter_manifests()}:
        pm.register(npe2.PluginManifest.from_file(
            Path(napari_reflao.__file__).parent / "napari.yaml"))
    viewer = napari.Viewer(show=True)
    names = [w.display_name for w in pm.get_manifest("napari-reflao").contributions.widgets]
    for name in names:
        viewer.window.add_plugin_dock_widget("napari-reflao", name)
    docks = viewer.window.dock_widgets

    def settle(widget: object, timeout_s: float = 120.0) -> None:
        t0 = time.monotonic()
        while widget.runner.is_busy and time.monotonic() - t0 < timeout_s:  # type: ignore[attr-defined]
            QApplication.processEvents()
            time.sleep(0.01)
        for _ in range(10):
            QApplication.processEvents()

    microscope = docks["Microscope (napari-reflao)"]
    microscope.load()  # type: ignore[attr-defined]
    settle(microscope)
    stack = docks["Focus stack (napari-reflao)"]
    stack.snap()  # type: ignore[attr-defined]
    settle(stack)
    slm = docks["SLM (napari-reflao)"]
    slm.zero()  # type: ignore[attr-defined]
    settle(slm)
    viewer.close()
    del docks, microscope, stack, slm, viewer
    gc.collect()
    QApplication.processEvents()
    print("closed", flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
