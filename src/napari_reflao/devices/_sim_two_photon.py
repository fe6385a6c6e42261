"""A simulated two-photon detector: the laser-scanning image of the bench's beads, as a camera.

On a two-photon microscope the image-quality signal of sensorless adaptive optics comes from the
scanned fluorescence image (a PMT behind the objective, one frame per scan). Micro-Manager sees
such a scanner as a camera (OpenScan with an NI-DAQ and a PMT, or a bridge from the scanning
software); this device is that camera on the simulated rig::

    #py pyDevice,TwoPhoton,napari_reflao.devices,SimulatedTwoPhotonDetector
    #py Parent,TwoPhoton,Bench

Each snap renders, from the SLM pixels the **excitation** half actually shows (settle blend
included), the excitation focus through the bench's true optics and sample, and scans it over
the bench's beads (:meth:`~napari_reflao.devices.SimulatedBench.two_photon_frame`):
``I_exc^2`` correlated with the bead map, photon counts with Poisson (shot) noise. The detection
half of the SLM does not enter: non-descanned detection collects the fluorescence whatever its
wavefront. Only the ``Beads on mirror`` / ``Beads in agarose`` reflectors fluoresce; other
samples give a dark frame.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.devices._sim_devices import _BenchCamera, _emit
from napari_reflao.devices._slm_base import attr_getter

if TYPE_CHECKING:
    from collections.abc import Mapping

    from numpy.typing import DTypeLike

__all__ = ["TWO_PHOTON_ROLE", "SimulatedTwoPhotonDetector"]

TWO_PHOTON_ROLE = "TwoPhoton"
"""Value of a camera's ``ReflaoRole`` property that marks it as the two-photon detector."""


class SimulatedTwoPhotonDetector(_BenchCamera):
    """Simulated photon-counting two-photon frame of the bench's beads (uint16).

    The frame is one period of the simulated focal field, ``2N x 2N`` pixels at
    ``lambda / 4 NA`` (256 x 256 pixels, 73.6 um at the default ``N = 128``, 920 nm, NA 0.8),
    the optical axis between the four centre pixels.

    Properties
    ----------
    Exposure
        Frame time, milliseconds (default 100: a 256-line frame of a resonant scanner with
        averaging, or a galvo frame). The counts grow with it; the reported rig time uses it.
    Brightness_photons_per_ms
        Detected photons per millisecond from one bead under a diffraction-limited focus
        (default 10: 1000 photons per bead and 100 ms frame). An aberrated bead gives its
        two-photon signal times this.
    DarkCounts_per_px
        Mean dark counts per pixel and frame (PMT dark current, stray light; default 0).
    ReflaoRole
        ``TwoPhoton`` (read-only): how :class:`~napari_reflao.acquisition.Microscope` finds
        the two-photon detector.
    Bench
        Label of the bench device ("" = parent hub or the only bench).
    SimulatedFault
        ``None``, ``Timeout`` or ``Error``: make the next snaps fail (to test fault handling).

    Notes
    -----
    Shot noise follows the bench's ``Noise`` property (Off: the expected counts, rounded).
    """

    _EXPOSURE_NAME = "the frame time"

    def __init__(self) -> None:
        super().__init__(exposure_ms=100.0)
        self._brightness = 10.0
        self._dark = 0.0
        self.set_property_limits("Exposure", (0.1, 100000.0))
        for name, attr, limits in (("Brightness_photons_per_ms", "_brightness", (0.0, 1e6)),
                                   ("DarkCounts_per_px", "_dark", (0.0, 1000.0))):
            self.register_property(
                name,
                default_value=getattr(self, attr),
                getter=attr_getter(attr),
                setter=_non_negative_setter(name, attr),
                limits=limits,
                property_type=float,
            )
        self.register_property(
            "ReflaoRole",
            default_value=TWO_PHOTON_ROLE,
            getter=_role,
            property_type=str,
            is_read_only=True,
        )
        self._register_bench_and_fault()

    # ------------------------------------------------------------------ camera API
    def sensor_shape(self) -> tuple[int, int]:
        """Frame ``(rows, cols)`` = ``(2N, 2N)`` of the bench's pupil grid (256 x 256 default)."""
        bench = self._find_bench()
        if bench is None:
            return (256, 256)
        return bench.two_photon_shape

    def dtype(self) -> DTypeLike:
        """uint16 photon counts."""
        return np.uint16

    def snap(self, buffer: np.ndarray) -> Mapping[str, str]:
        """Render a two-photon frame of what the excitation half shows now into ``buffer``."""
        label = self._check_fault()
        bench = self._bench()
        now = time.perf_counter()
        frame = bench.two_photon_frame(
            self._brightness * self._exposure_ms, dark_counts_per_px=self._dark, now_s=now
        )
        if frame.shape != buffer.shape:
            raise RuntimeError(
                f"camera {label!r}: the frame is {frame.shape[1]} x {frame.shape[0]} but the "
                f"buffer {buffer.shape[1]} x {buffer.shape[0]} (the pupil grid changed during "
                "the snap)"
            )
        buffer[...] = frame
        return {
            "reflao_frame_version": str(bench.frame_version),
            "reflao_frame_time_ms": str(self._exposure_ms),
            "reflao_settled": str(bench.is_settled(now)),
        }


def _role(dev: Any) -> str:
    return TWO_PHOTON_ROLE


def _non_negative_setter(name: str, attr: str) -> Any:
    """A property setter storing a finite number >= 0 in ``device.<attr>`` (and saying so)."""

    def set_(dev: Any, value: Any) -> None:
        v = float(value)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        setattr(dev, attr, v)
        _emit(dev, name, v)

    return set_
