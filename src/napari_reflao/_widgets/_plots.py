"""Small matplotlib canvases for the dock widgets (object API only: no pyplot, no backend switch).

Colours follow napari's dark theme so the plots sit quietly in a dock.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.figure import Figure
from qtpy.QtWidgets import QSizePolicy

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qtpy.QtWidgets import QWidget

__all__ = ["BarCanvas", "HeatmapCanvas", "LossCanvas", "PlotCanvas"]

_BG = "#262930"
_FG = "#d6d0ce"
_GRID = "#414851"
EXC_COLOUR = "#4fa3e0"
DET_COLOUR = "#e8924f"


class PlotCanvas(FigureCanvasQTAgg):  # type: ignore[misc]
    """A themed figure with one axes."""

    def __init__(self, parent: QWidget | None = None, height_in: float = 2.4) -> None:
        self.figure = Figure(figsize=(4.0, height_in), dpi=90, facecolor=_BG)
        super().__init__(self.figure)
        self.setParent(parent)
        self.setMinimumHeight(int(height_in * 70))
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.axes = self.figure.add_subplot(1, 1, 1)
        self._style(self.axes)

    @staticmethod
    def _style(ax: Any) -> None:
        ax.set_facecolor(_BG)
        for spine in ax.spines.values():
            spine.set_color(_GRID)
        ax.tick_params(colors=_FG, labelsize=8)
        ax.xaxis.label.set_color(_FG)
        ax.yaxis.label.set_color(_FG)
        ax.title.set_color(_FG)
        ax.grid(True, color=_GRID, linewidth=0.5)

    def redraw(self) -> None:
        """Lay out and repaint."""
        self.figure.tight_layout(pad=0.6)
        self.draw_idle()

    def draw(self) -> None:
        """Render the figure and repaint; nothing once Qt has deleted the widget.

        A repaint queued (``draw_idle``) just before the widget closes can run while Qt
        deletes it; matplotlib would print the ``RuntimeError`` of the repaint request as a
        traceback on the terminal. Nothing is left to paint then; any other error propagates.
        """
        try:
            super().draw()
        except RuntimeError as e:
            if "has been deleted" not in str(e):
                raise


class LossCanvas(PlotCanvas):
    """Training loss per step and validation MAE per epoch (radians), log scale."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.steps: list[int] = []
        self.losses: list[float] = []
        self.epoch_steps: list[int] = []
        self.val: list[float] = []
        self._train_line = self.axes.plot([], [], color=EXC_COLOUR, lw=1, label="train loss")[0]
        self._val_line = self.axes.plot(
            [], [], "o-", color=DET_COLOUR, ms=4, lw=1.2, label="val MAE"
        )[0]
        self.axes.set_xlabel("optimisation step")
        self.axes.set_ylabel("rad")
        legend = self.axes.legend(loc="upper right", fontsize=8, facecolor=_BG, edgecolor=_GRID)
        for text in legend.get_texts():
            text.set_color(_FG)
        self.redraw()

    def clear(self) -> None:
        """Forget every point."""
        self.steps.clear()
        self.losses.clear()
        self.epoch_steps.clear()
        self.val.clear()
        self._update()

    def add_step(self, step: int, loss: float) -> None:
        """One optimisation step's loss."""
        self.steps.append(int(step))
        self.losses.append(float(loss))
        self._update()

    def add_epoch(self, step: int, val_mae: float) -> None:
        """One epoch's validation MAE, at the step it ended."""
        self.epoch_steps.append(int(step))
        self.val.append(float(val_mae))
        self._update()

    def _update(self) -> None:
        self._train_line.set_data(self.steps, self.losses)
        self._val_line.set_data(self.epoch_steps, self.val)
        values = [v for v in (*self.losses, *self.val) if np.isfinite(v) and v > 0]
        if values:
            self.axes.set_yscale("log")
            lo, hi = min(values), max(values)
            self.axes.set_ylim(lo / 1.3, hi * 1.3)
            x_max = max([*self.steps, *self.epoch_steps, 1])
            self.axes.set_xlim(0, x_max * 1.05 + 1)
        self.redraw()


class BarCanvas(PlotCanvas):
    """Zernike coefficients per mode (Noll j = 2..J) for excitation and detection."""

    def __init__(self, parent: QWidget | None = None, title: str = "") -> None:
        super().__init__(parent)
        self._title = title
        self.show_coefficients({})

    def show_coefficients(
        self, series: dict[str, np.ndarray | None], title: str = "",
        errors: dict[str, np.ndarray | None] | None = None,
    ) -> None:
        """Bars for each named ``(J,)`` vector (radians), ± ``errors[name]``; no piston."""
        ax = self.axes
        ax.clear()
        self._style(ax)
        present = [(k, np.asarray(v, float)) for k, v in series.items() if v is not None]
        width = 0.8 / max(len(present), 1)
        colours = [EXC_COLOUR, DET_COLOUR, "#8fd19e", "#c792ea"]
        self.errors_shown: list[str] = []  # the series drawn with error bars
        for i, (name, v) in enumerate(present):
            j = np.arange(2, v.size + 1)
            sigma = (errors or {}).get(name)
            yerr = None if sigma is None else np.asarray(sigma, float)[1:v.size]
            if yerr is not None:
                self.errors_shown.append(name)
            ax.bar(j + (i - (len(present) - 1) / 2) * width, v[1:], width, label=name,
                   color=colours[i % len(colours)], yerr=yerr,
                   error_kw={"ecolor": _FG, "elinewidth": 0.6, "capsize": 0})
        ax.axhline(0, color=_FG, lw=0.6)
        ax.set_xlabel("Zernike mode (Noll j)")
        ax.set_ylabel("rad")
        if present:
            legend = ax.legend(loc="upper right", fontsize=8, facecolor=_BG, edgecolor=_GRID)
            for text in legend.get_texts():
                text.set_color(_FG)
        else:
            ax.text(0.5, 0.5, "nothing predicted yet", ha="center", va="center",
                    transform=ax.transAxes, color=_FG)
        ax.set_title(title or self._title, fontsize=9)
        self.redraw()


class HeatmapCanvas(PlotCanvas):
    """A square matrix (modes Z2..ZJ on both axes), diverging colours."""

    def __init__(self, parent: QWidget | None = None, height_in: float = 3.4) -> None:
        super().__init__(parent, height_in=height_in)
        self._colorbar: Any = None
        self.show_matrix(None)

    def show_matrix(
        self,
        matrix: np.ndarray | None,
        title: str = "",
        labels: Sequence[str] = ("excitation mode (Noll j)", "detection mode (Noll j)"),
    ) -> None:
        """Draw ``matrix`` (``(J, J)``, piston row/column dropped), or a placeholder."""
        ax = self.axes
        if self._colorbar is not None:
            self._colorbar.remove()
            self._colorbar = None
        ax.clear()
        self._style(ax)
        ax.grid(False)
        if matrix is None:
            ax.text(0.5, 0.5, "no correspondence matrix yet", ha="center", va="center",
                    transform=ax.transAxes, color=_FG)
            ax.set_xticks([])
            ax.set_yticks([])
        else:
            m = np.asarray(matrix, dtype=float)[1:, 1:]
            j = m.shape[0] + 1
            im = ax.imshow(m, cmap="RdBu_r", vmin=-1.2, vmax=1.2,
                           extent=(1.5, j + 0.5, j + 0.5, 1.5), interpolation="nearest")
            ax.set_xlabel(labels[0])
            ax.set_ylabel(labels[1])
            self._colorbar = self.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            self._colorbar.ax.tick_params(colors=_FG, labelsize=8)
            self._colorbar.set_label("d_i / e_j", color=_FG)
        ax.set_title(title, fontsize=9)
        self.redraw()
