"""The simulated bench's ground truth: how good the excitation focus really is.

A real rig only knows what its cameras and PMT measure; the simulated bench also knows the
sample it put under the objective. :class:`BenchTruth` evaluates an excitation SLM pattern
against that sample with the bench's true optics (its imperfections included) and returns the
two-photon figures of merit as a :class:`FocusTruth`: the on-axis Strehl ratio, the two-photon
signal of a fluorescent plane and the RMS of the residual aberration. The demo, ``reflao
correct``, the Correction widget and ``benchmarks/bench_correction.py`` all judge a correction
with it.

The excitation focus is evaluated at the nominal focal plane (a mirror at ``z = 0``), whatever
the reflector and its position: the reflector does not change the excitation focus, and moving
it (``MirrorZ_um``, e.g. during a multi-plane estimate) is part of the measurement, not of the
sample's aberration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.slm import coefficient_vector

if TYPE_CHECKING:
    from napari_reflao.devices import SimulatedBench
    from napari_reflao.optics import ForwardModel, Sample

__all__ = ["BenchTruth", "FocusTruth"]


@dataclass(frozen=True, eq=False)
class FocusTruth:
    """The true excitation focus of one SLM pattern on the simulated bench.

    Attributes
    ----------
    strehl
        On-axis Strehl ratio (intensity at the nominal focus relative to the
        diffraction-limited peak; tip and tilt lower it).
    two_photon
        Two-photon signal of a fluorescent plane relative to diffraction limited.
    residual_rad
        ``(J,)`` Zernike coefficients (radians, piston 0) of the residual excitation
        aberration: the sample's (its layer and excitation-pass phases) plus the pattern. Exact
        for pupil-plane phases; for a layer at a finite distance, its coefficients stand for it.
    focus
        Excitation intensity around the focus (relative to the diffraction-limited peak,
        float32, pitch ``lambda / 4 NA``), when asked for with ``focus_px``; else ``None``.
    """

    strehl: float
    two_photon: float
    residual_rad: np.ndarray
    focus: np.ndarray | None = None

    @property
    def rms_rad(self) -> float:
        """RMS of :attr:`residual_rad` over ``Z2..ZJ`` (radians)."""
        return float(np.sqrt(np.sum(self.residual_rad[1:] ** 2)))


class BenchTruth:
    """The true excitation-focus metrics of SLM patterns on a simulated bench.

    Parameters
    ----------
    bench
        The simulated bench (``napari_reflao.devices.bench_of(core)``). Its sample, optics and
        imperfections are read at every call, so a sample changed meanwhile (a widget, a
        device property) is the one evaluated.
    n_modes
        Zernike modes ``J`` of the patterns (longer patterns are truncated, shorter padded).
    pupil_size_px
        Pupil grid of the evaluation (default the bench's); a finer grid samples patterns whose
        phase steps exceed pi per pixel on the bench's
        (:class:`~napari_reflao.optics.PhaseStepError`).
    """

    def __init__(
        self, bench: SimulatedBench, n_modes: int = 28, *, pupil_size_px: int | None = None
    ) -> None:
        self.bench = bench
        self.n_modes = int(n_modes)
        self.pupil_size_px = pupil_size_px
        self._model: ForwardModel | None = None
        self._model_key: tuple[Any, ...] | None = None

    @property
    def model(self) -> ForwardModel:
        """The coefficient-driven forward model of the bench's true optics (double precision).

        Rebuilt only when the bench's optics or imperfections change.
        """
        from napari_reflao.optics import ForwardModel

        # the halves end where their pixels do, as the bench renders them
        params, imperfections = self.bench.params, self.bench.true_imperfections
        key = (params, imperfections)
        if self._model is None or self._model_key != key:
            if self.pupil_size_px is not None:
                params = params.with_(pupil_size_px=int(self.pupil_size_px))
            self._model = ForwardModel(params, imperfections, self.n_modes)
            self._model_key = key
        return self._model

    @property
    def sample(self) -> Sample:
        """The bench's sample as the excitation meets it: its aberration, on a mirror at focus."""
        from napari_reflao.optics import Sample

        s = self.bench.sample
        return Sample(layer_rad=s.layer_rad, layer_distance_um=s.layer_distance_um,
                      exc_rad=s.exc_rad, det_rad=s.det_rad)

    def aberration_rad(self) -> np.ndarray:
        """The sample's excitation aberration, ``(J,)`` radians: layer plus excitation pass."""
        s = self.bench.sample
        out = np.zeros(self.n_modes)
        for c in (s.layer_rad, s.exc_rad):
            if c is not None:
                out += coefficient_vector(c, self.n_modes, "the sample's aberration")
        return out

    def __call__(self, exc_rad: Any = None, *, focus_px: int | None = None) -> FocusTruth:
        """The true focus with ``exc_rad`` on the excitation half.

        Parameters
        ----------
        exc_rad
            Excitation SLM coefficients (Noll ``Z_1 .. Z_J``, radians); ``None`` is a flat half.
        focus_px
            Also return the central ``focus_px x focus_px`` pixels of the excitation intensity
            (pitch ``lambda / 4 NA``; 32 px span 8 ``lambda / NA``).

        Raises
        ------
        napari_reflao.optics.PhaseStepError
            When the pattern plus the sample change by more than pi between pupil pixels of the
            evaluation grid (see ``pupil_size_px``).
        """
        from napari_reflao.optics import excitation_psf, excitation_strehl, two_photon_signal

        exc = coefficient_vector(exc_rad, self.n_modes, "exc_rad")
        model, sample = self.model, self.sample
        focus = None
        if focus_px is not None:
            psf = excitation_psf(model, exc, sample)
            lo = (psf.shape[-1] - int(focus_px)) // 2
            crop = psf[lo : lo + int(focus_px), lo : lo + int(focus_px)]
            focus = np.ascontiguousarray(crop, np.float32)
        return FocusTruth(
            strehl=float(excitation_strehl(model, exc, sample)),
            two_photon=float(two_photon_signal(model, exc, sample)),
            residual_rad=self.aberration_rad() + exc,
            focus=focus,
        )
