"""What a generation is asked for: the one list of the keywords of :func:`generate_dataset`.

:func:`~napari_reflao.datasets.generate_dataset`, :func:`~napari_reflao.datasets.iter_generate`
and :func:`~napari_reflao.datasets.repair_store` all build a :class:`_Request`; its fields (names,
types, defaults) are the keywords, and :func:`generation_signature` shows them to ``help()``.
"""

from __future__ import annotations

import inspect
from dataclasses import MISSING, dataclass, fields, replace
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from napari_reflao._util import check_int
from napari_reflao.datasets._recipes import Draw, draw_modulations

if TYPE_CHECKING:
    from pathlib import Path

    from napari_reflao.optics import CameraModel, Imperfections, OpticalParams, Sample

__all__ = ["BACKENDS", "DEFAULT_SCALE", "Acquisition"]

BACKENDS: tuple[str, ...] = ("direct", "devices")
"""Generation backends: direct simulation, or a microscope through an acquisition object."""

DEFAULT_SCALE = 0.25
"""Default recipe scale: the largest round value the default 128-pixel pupil grid samples
(the literal recipe, ``scale = 1``, needs ``pupil_size_px = 256``)."""


@runtime_checkable
class Acquisition(Protocol):
    """What the ``devices`` backend needs from a microscope.

    :mod:`napari_reflao.acquisition` provides the real implementation (UniMMCore devices from a
    config file); tests use a small stand-in that renders with the forward model.
    """

    def display(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        """Show excitation and detection coefficients (``(J,)``, radians) on the SLM halves."""

    def snap_stack(self) -> np.ndarray:
        """Snap the cameras: one focus stack ``(P, M, M)`` uint8."""


@dataclass(frozen=True, kw_only=True, eq=False)
class _Request:
    """The keywords of :func:`~napari_reflao.datasets.generate_dataset` (documented there)."""

    kind: str
    n_samples: int
    scale: float = DEFAULT_SCALE
    seed: int = 0
    n_modes: int = 28
    coupling: float = 0.3
    draw: Draw | None = None
    params: OpticalParams | None = None
    imperfections: Imperfections | None = None
    camera: CameraModel | None = None
    sample: Sample | None = None
    batch_size: int = 64
    chunk_size: int | None = None
    backend: str | None = None
    acquisition: Acquisition | None = None
    config: str | Path | None = None
    resume: bool = False
    overwrite: bool = False
    repair: bool = False
    background_writes: bool = True
    scheduler: Any = None

    def checked(self) -> _Request:
        """The request with its backend chosen and its sizes checked (``ValueError`` if bad)."""
        backend = self.backend
        acquisition = self.acquisition
        if backend is None:
            backend = "direct" if acquisition is None else "devices"
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; allowed backends are {BACKENDS}")
        if backend == "direct" and acquisition is not None:
            raise ValueError("acquisition= is only used by backend='devices'")
        if backend == "devices" and acquisition is None:
            raise ValueError(
                "backend='devices' needs acquisition= (an object with display(exc_rad, det_rad) "
                "and snap_stack(), e.g. built from a config file by napari_reflao.acquisition)"
            )
        simulated = (self.params, self.imperfections, self.camera, self.sample)
        if backend == "devices" and any(x is not None for x in simulated):
            raise ValueError(
                "params, imperfections, camera and sample describe the direct simulation; with "
                "backend='devices' the microscope (its config file) defines them"
            )
        if backend == "direct" and self.config is not None:
            raise ValueError(
                "config= describes the devices of backend='devices'; not used by 'direct'"
            )
        if self.resume and self.overwrite:
            raise ValueError(
                "choose resume=True (continue the store) or overwrite=True (replace it)"
            )
        if self.repair and not self.resume:
            raise ValueError(
                "repair=True re-renders the damaged chunks of an existing store: use it with "
                "resume=True (reflao simulate --resume --repair)"
            )
        if self.scheduler is not None:
            from napari_reflao.datasets._dask import parse_scheduler

            parse_scheduler(self.scheduler)  # the form only: nothing is imported or started
            if backend != "direct":
                raise ValueError(
                    "scheduler= renders on Dask workers with the forward model (backend "
                    "'direct'); a microscope (backend 'devices') is one machine"
                )
        chunk_size = self.chunk_size
        checked = replace(
            self,
            backend=backend,
            n_samples=check_int(self.n_samples, "n_samples", 1),
            n_modes=check_int(self.n_modes, "n_modes", 2),
            batch_size=check_int(self.batch_size, "batch_size", 1),
            chunk_size=None if chunk_size is None else check_int(chunk_size, "chunk_size", 1),
        )
        checked.coefficients(0, 0)  # validates kind, seed, scale, draw...
        if backend == "direct" and checked.draw is not None and not checked.draw.is_recipe:
            # a range draw mixes strengths: check every sample's phase steps before rendering
            # the first, and name the grid that samples them (the recipe's one norm is
            # refused, as before, by the forward model itself)
            from napari_reflao.datasets._sampling import (
                check_pupil_sampling,
                check_strength_bound,
            )
            from napari_reflao.optics import Imperfections, OpticalParams

            # a bound no sample could have is refused at once, before any is drawn (checking
            # them one by one took minutes: issue 30, class F)
            check_strength_bound(
                checked.kind, checked.draw,
                self.params if self.params is not None else OpticalParams(),
                self.imperfections if self.imperfections is not None else Imperfections.typical(),
                checked.n_modes, checked.coupling,
            )
            check_pupil_sampling(
                checked.coefficients(0, checked.n_samples),
                self.params if self.params is not None else OpticalParams(),
                self.imperfections if self.imperfections is not None else Imperfections.typical(),
            )
        return checked

    def coefficients(self, lo: int, n: int) -> np.ndarray:
        """Coefficients ``(n, 2, J)`` float32 (radians) of samples ``lo .. lo + n - 1``.

        float32: what is stored is exactly what is shown.
        """
        drawn = draw_modulations(
            self.kind, self.seed, lo, n, self.n_modes, self.scale, self.coupling, self.draw
        )
        return drawn.astype(np.float32)


def generation_signature(*extra: inspect.Parameter) -> inspect.Signature:
    """``(path, *, <the keywords of a request>, <extra>)``: what ``help()`` shows."""
    keyword = inspect.Parameter.KEYWORD_ONLY
    path = inspect.Parameter(
        "path", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation="str | Path"
    )
    keywords = [
        inspect.Parameter(
            f.name, keyword, annotation=f.type,
            default=inspect.Parameter.empty if f.default is MISSING else f.default,
        )
        for f in fields(_Request)
    ]
    return inspect.Signature([path, *keywords, *extra])
