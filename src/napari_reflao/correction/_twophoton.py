"""The sensorless metric from the instrument's two-photon detector, not from a simulator.

Sensorless and hybrid correction maximise an image-quality signal over SLM settings. On a
two-photon microscope that signal is the scanned fluorescence image. Of the usual choices:

- **the frame's mean** (total fluorescence) -- chosen here. For fluorescent beads (or any thin
  fluorescent structure) in the focal plane, the frame's sum is ``sum_k int I_exc^2``: the
  number of beads times the two-photon signal of a fluorescent plane ``T = int I^2 / int I_0^2``
  (:mod:`napari_reflao.optics.scanning`), the very figure of merit a correction is judged by.
  It is linear in the photon counts, so shot noise only adds variance (no bias), and it does not
  care where the focus lies (tip, tilt and a lateral shift of the beads leave it unchanged);
- the mean of the squared image (``sum I^2`` over pixels, a sharpness) rises faster with the
  correction but is biased by shot noise (``E[n^2] = n + n^2``) and weights the brightest beads;
- the peak pixel follows the Strehl ratio and is noisy (one pixel's counts).

:class:`TwoPhotonSignal` is the ``measure`` callable the searches take: it displays an excitation
correction (leaving the detection half as it is: the two-photon signal does not depend on it),
snaps one frame (or averages several) through
:meth:`Microscope.snap_two_photon <napari_reflao.acquisition.Microscope.snap_two_photon>` and
returns the frame's mean above the dark level, in photon counts per pixel.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from napari_reflao.correction._gate import DEFAULT_BOUNDS, CorrectionBounds, check_correction

if TYPE_CHECKING:
    from napari_reflao.acquisition import FrameCounts

__all__ = ["DarkFrameError", "TwoPhotonMicroscope", "TwoPhotonSignal", "frame_metric"]

_MIN_PHOTONS = 50.0  # a first frame with fewer detected photons above dark is "no signal"


class DarkFrameError(ValueError):
    """The two-photon detector sees (almost) nothing: no fluorescent sample or no excitation."""


class TwoPhotonMicroscope(Protocol):
    """What :class:`TwoPhotonSignal` needs (``napari_reflao.acquisition.Microscope``)."""

    two_photon: str | None

    @property
    def det_rad(self) -> np.ndarray: ...

    def display(self, exc_rad: Any, det_rad: Any) -> None: ...

    def snap_two_photon(self) -> np.ndarray: ...

    @property
    def counts(self) -> FrameCounts: ...


def frame_metric(frame: np.ndarray, dark_counts_per_px: float = 0.0) -> float:
    """The sensorless metric of one two-photon frame: its mean above the dark level.

    Parameters
    ----------
    frame
        The detector's image (photon counts or PMT digitiser levels), any 2-D shape.
    dark_counts_per_px
        Mean dark level per pixel (counts) to subtract: PMT dark counts, digitiser offset.

    Returns
    -------
    float
        Mean counts per pixel above the dark level; proportional to the number of beads times
        the two-photon signal of a plane (module docstring). May be slightly negative for a
        frame at the dark level (noise).
    """
    f = np.asarray(frame)
    if f.ndim != 2 or f.size == 0:
        raise ValueError(f"a two-photon frame must be a 2-D image, got shape {f.shape}")
    d = float(dark_counts_per_px)
    if not math.isfinite(d):
        raise ValueError(f"dark_counts_per_px must be finite, got {dark_counts_per_px!r}")
    return float(f.mean(dtype=np.float64)) - d


class TwoPhotonSignal:
    """``measure(exc_rad) -> metric``: display an excitation correction, snap, return the mean.

    Parameters
    ----------
    microscope
        Has ``display``, ``det_rad`` and ``snap_two_photon`` (a
        :class:`~napari_reflao.acquisition.Microscope` whose config has a two-photon detector).
    dark_counts_per_px
        Dark level to subtract (counts per pixel); default: the detector's
        ``DarkCounts_per_px`` property when it has one, else 0.
    frames_per_measurement
        Frames averaged per measurement (>= 1): fewer photons per frame, more frames.
    saturation_fraction
        Largest tolerated fraction of pixels at the detector's full scale (an analog PMT that
        clips no longer reports the signal).
    bounds
        The gate before the SLM (:class:`~napari_reflao.correction.CorrectionBounds`): every
        correction a call displays (a search's probes and centres) is checked first
        (:func:`~napari_reflao.correction.check_correction`), and one beyond it raises
        :class:`~napari_reflao.correction.ImplausibleCorrectionError` before the SLM changes.

    Attributes
    ----------
    measurements
        Calls so far.
    history
        ``(exc_rad, metric)`` of every call, in order.
    recorded
        ``None``, or (set it to ``[]``) the ``(frame, exc_rad)`` of every measurement since:
        frames a phase-diversity fit reads later (``diversity_search(prior_frames=...)``).

    Raises
    ------
    ValueError
        At construction, without a two-photon detector.
    DarkFrameError
        At the first measurement, when it holds fewer than 50 photons above the dark level
        (no fluorescent sample, laser off, PMT off).
    """

    def __init__(
        self,
        microscope: TwoPhotonMicroscope,
        *,
        dark_counts_per_px: float | None = None,
        frames_per_measurement: int = 1,
        saturation_fraction: float = 0.01,
        bounds: CorrectionBounds = DEFAULT_BOUNDS,
    ) -> None:
        if getattr(microscope, "two_photon", None) is None:
            raise ValueError(
                "this microscope has no two-photon detector, so sensorless correction has no "
                "signal: add one to the config (a laser-scanning two-photon image delivered as a "
                "camera labelled 'TwoPhoton', docs/hardware.md)"
            )
        if isinstance(frames_per_measurement, bool) or int(frames_per_measurement) < 1:
            raise ValueError(f"frames_per_measurement must be >= 1, got {frames_per_measurement}")
        self.microscope = microscope
        self.bounds = bounds
        if dark_counts_per_px is None:
            dark_counts_per_px = 0.0
            core = getattr(microscope, "core", None)
            label = microscope.two_photon
            if core is not None and core.hasProperty(label, "DarkCounts_per_px"):
                dark_counts_per_px = float(core.getProperty(label, "DarkCounts_per_px"))
        self.dark_counts_per_px = float(dark_counts_per_px)
        self.frames_per_measurement = int(frames_per_measurement)
        self.saturation_fraction = float(saturation_fraction)
        self.measurements = 0
        self.history: list[tuple[np.ndarray, float]] = []
        # while a list: (frame counts float64, record displayed in radians) of each measurement
        self.recorded: list[tuple[np.ndarray, np.ndarray]] | None = None

    def snap(self) -> float:
        """The metric of what the SLM shows now (``frames_per_measurement`` frames averaged)."""
        return self._snap(None)

    def _snap(self, kept: list[np.ndarray] | None) -> float:
        values = []
        for _ in range(self.frames_per_measurement):
            frame = np.asarray(self.microscope.snap_two_photon())
            if np.issubdtype(frame.dtype, np.integer) and frame.size:
                full = np.iinfo(frame.dtype).max
                clipped = float(np.mean(frame >= full))
                if clipped > self.saturation_fraction:
                    raise ValueError(
                        f"the two-photon frame is saturated ({100 * clipped:.1f} % of pixels at "
                        f"{full}): lower the PMT gain or the laser power"
                    )
            values.append(frame_metric(frame, self.dark_counts_per_px))
            if kept is not None:
                kept.append(frame.astype(np.float64))
            if self.measurements == 0 and len(values) == 1:
                photons = values[0] * frame.size
                if photons < _MIN_PHOTONS:
                    raise DarkFrameError(
                        f"the two-photon frame is dark ({photons:.0f} counts above the dark "
                        "level in all): no fluorescence to correct on. Check the laser and the "
                        "PMT, and that the sample fluoresces (on the simulated rig: Reflector "
                        "'Beads on mirror' or 'Beads in agarose')"
                    )
        return float(np.mean(values))

    def frame(self, exc_rad: Any) -> tuple[np.ndarray, float]:
        """Display ``exc_rad`` (radians; through the gate), snap: ``(frame, metric)``.

        The frame is the mean of ``frames_per_measurement`` frames (counts, float64): what a
        phase-diversity fit reads (:func:`~napari_reflao.correction.diversity_search`). Counted
        and recorded like :meth:`__call__`.
        """
        exc = self.display_record(exc_rad, cause="a diversity fit that ran away, or a pattern "
                                                 "in the wrong units (radians)")
        kept: list[np.ndarray] = []
        value = self._snap(kept)
        self.measurements += 1
        self.history.append((exc, value))
        frame = np.mean(kept, axis=0)
        if self.recorded is not None:
            self.recorded.append((frame, exc))
        return frame, value

    def display_record(self, exc_rad: Any, *,
                       cause: str = "a search result beyond the bounds") -> np.ndarray:
        """Display ``exc_rad`` on the excitation half (detection kept), through the gate.

        ``cause`` names the likely reason in the gate's refusal. Returns what was displayed
        (radians, a copy).
        """
        exc = np.asarray(exc_rad, dtype=float).copy()
        check_correction(exc, None, bounds=self.bounds,
                         layout=getattr(self.microscope, "layout", None), cause=cause)
        self.microscope.display(exc, self.microscope.det_rad)
        return exc

    def __call__(self, exc_rad: Any) -> float:
        """Display ``exc_rad`` (radians) on the excitation half (detection kept); measure.

        ``exc_rad`` passes the gate before the SLM first (:attr:`bounds`, the SLM's layout).
        """
        exc = self.display_record(exc_rad, cause="a search probe from a start beyond the "
                                                 "bounds, or a bias in the wrong units (radians)")
        kept: list[np.ndarray] | None = None if self.recorded is None else []
        value = self._snap(kept)
        self.measurements += 1
        self.history.append((exc, value))
        if self.recorded is not None and kept:
            self.recorded.append((np.mean(kept, axis=0), exc))
        return value
