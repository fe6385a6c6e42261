"""The canvas keeps napari-reflao's layers in view (no manual *reset view* needed).

napari fits the view to the first layer of an empty viewer only; the layers the widgets add
later (the groups tile, :data:`~napari_reflao._widgets._common.PLACES`) may start off-screen,
and docking a widget narrows the canvas under layers already shown. So, per viewer: a new
layer that is not wholly inside the canvas view resets the view (napari's ``reset_view``: every
layer fitted), and while the view is one we fitted, a canvas that shrinks under our layers is
fitted again. Once the user pans or zooms, the view is theirs until the next new layer that
would be out of sight.
"""

from __future__ import annotations

import contextlib
import weakref
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Iterator

    import napari

__all__ = ["ViewKeeper", "in_view", "keeper_for"]

_KEEPERS: weakref.WeakKeyDictionary[Any, ViewKeeper] = weakref.WeakKeyDictionary()


def keeper_for(viewer: napari.Viewer) -> ViewKeeper:
    """The :class:`ViewKeeper` of ``viewer`` (created on first use, lives as long)."""
    keeper = _KEEPERS.get(viewer)
    if keeper is None:
        keeper = _KEEPERS[viewer] = ViewKeeper(viewer)
    return keeper


def _camera(viewer: napari.Viewer) -> Any:
    scene = getattr(viewer, "scene", None)  # napari >= 0.9 (viewer.camera is deprecated)
    return scene.camera if scene is not None else viewer.camera


def _canvas_size(viewer: napari.Viewer) -> tuple[float, float]:
    """``(height, width)`` of the canvas in screen pixels."""
    size = getattr(getattr(viewer, "canvas", None), "size", None)  # napari >= 0.6
    if size is None:
        size = viewer._canvas_size  # napari 0.5
    return float(size[0]), float(size[1])


def in_view(viewer: napari.Viewer, layer: Any) -> bool:
    """Whether ``layer`` lies wholly inside the canvas view (2D; always ``True`` in 3D / grid)."""
    grid = getattr(getattr(viewer, "canvas", None), "grid", None)
    if viewer.dims.ndisplay != 2 or (grid is not None and grid.enabled):
        return True
    camera = _camera(viewer)
    zoom = float(camera.zoom)
    centre = np.asarray(camera.center, float)[-2:]
    reach = np.asarray(_canvas_size(viewer)) / (2 * zoom)  # world px from the centre to an edge
    corners = np.asarray(layer.extent.world, float)[:, -2:]  # first and last pixel centres
    half = np.abs(np.asarray(layer.scale, float)[-2:]) / 2
    slack = 1.0 / zoom  # one screen pixel
    return bool(np.all(corners[0] - half >= centre - reach - slack)
                and np.all(corners[1] + half <= centre + reach + slack))


class ViewKeeper:
    """Keeps the layers added through it inside a viewer's canvas view (module docstring)."""

    def __init__(self, viewer: napari.Viewer) -> None:
        self._viewer = weakref.ref(viewer)
        self._layers: weakref.WeakSet[Any] = weakref.WeakSet()
        self.following = True
        """The view is one we fitted (``False`` once the user pans or zooms)."""
        self._ours = 0
        camera = _camera(viewer)
        camera.events.center.connect(self._moved)
        camera.events.zoom.connect(self._moved)
        canvas = getattr(viewer, "canvas", None)
        if canvas is not None and hasattr(canvas, "size"):
            canvas.events.size.connect(self._resized)

    @contextlib.contextmanager
    def ours(self) -> Iterator[None]:
        """Camera changes inside this block are ours (napari fits its first layer itself)."""
        self._ours += 1
        try:
            yield
        finally:
            self._ours -= 1

    def reveal(self, layer: Any) -> None:
        """``layer`` was just added: fit the view to every layer if it is not wholly in view."""
        self._layers.add(layer)
        viewer = self._viewer()
        if viewer is not None and not in_view(viewer, layer):
            self._fit(viewer)

    def _fit(self, viewer: napari.Viewer) -> None:
        with self.ours():
            viewer.reset_view()
        self.following = True

    def _moved(self, event: Any = None) -> None:
        if not self._ours:
            self.following = False

    def _resized(self, event: Any = None) -> None:
        viewer = self._viewer()
        if viewer is None or not self.following:
            return
        shown = [layer for layer in list(self._layers) if layer in viewer.layers]
        if any(not in_view(viewer, layer) for layer in shown):
            self._fit(viewer)
