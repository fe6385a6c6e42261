"""The microscope as a script sees it: show (exc, det) coefficients, snap focus stacks, run MDAs.

A :class:`Microscope` wraps a pymmcore-plus core loaded from a config (simulated or real)::

    from napari_reflao.acquisition import from_config

    scope = from_config("mm_config/reflao_sim.cfg")
    scope.display(exc_rad, det_rad)   # coefficients -> SLM frame -> displayed, settled
    stack = scope.snap_stack()        # (3, 192, 192) uint8: before / at / behind focus

- **Display.** Coefficients become a frame with a pattern renderer built from the SLM device's
  geometry properties (``ExcCentreX_px`` ...), go to the SLM with ``setSLMImage`` /
  ``displaySLMImage``, and the call returns only once the liquid crystal has settled (it sleeps
  the SLM's ``SettleRemaining_ms``, then ``waitForDevice``): a stack snapped right after
  :meth:`Microscope.display` never sees a half-formed pattern.
- **What the SLM shows.** ``scope.exc_rad`` / ``scope.det_rad`` are the coefficients each half
  shows (the one record; ``None`` in ``display`` is a flat half), and ``scope.slm_changed``
  (psygnal) fires with them after every display.
- **Cameras.** Either a list of camera labels snapped in turn (the simulated rig: pymmcore-plus
  0.18 cannot stream two Python cameras at once), or one camera with several channels (Micro-
  Manager's Multi Camera combining the rig's three cameras). Each image is cropped to the
  ``M x M`` stack plane around the optical axis (the image centre by default).
- **Several z.** :meth:`Microscope.snap_stacks` moves the simulated bench's mirror, or the focus
  stage when there is no bench.
- **MDA.** :meth:`Microscope.mda_events` yields useq-schema ``MDAEvent`` s carrying the SLM frames
  (``useq.SLMImage``); :meth:`Microscope.run_mda` runs them through ``core.mda.run`` with a
  :class:`StackMDAEngine` (waits for the SLM, snaps every camera), so pymmcore-plus writers and
  handlers apply.

- **Two-photon detector.** :meth:`Microscope.snap_two_photon` snaps one frame of the camera
  that is the two-photon detector (``TwoPhoton`` in the config, :attr:`Microscope.two_photon`):
  the image-quality signal of sensorless and hybrid correction.
- **Counts.** :attr:`Microscope.counts` (:class:`FrameCounts`) counts every display, stack,
  camera frame, two-photon frame and axial move; :class:`RigTiming` turns counts into the
  time a real rig needs.

- **Steps and undo.** :meth:`Microscope.transaction` makes a block one step: a failure or a
  cancel inside shows again exactly what the SLM showed before (frame, record, calibration),
  and :meth:`Microscope.undo` goes back one step (:attr:`Microscope.history`).

A camera that fails or times out raises :class:`CameraError`, naming the camera.
"""

from napari_reflao.acquisition._counts import FrameCounts, RigTiming
from napari_reflao.acquisition._history import HISTORY_STEPS, SLMState
from napari_reflao.acquisition._mda import StackMDAEngine
from napari_reflao.acquisition._microscope import CameraError, Microscope, from_config

__all__ = [
    "HISTORY_STEPS",
    "CameraError",
    "FrameCounts",
    "Microscope",
    "RigTiming",
    "SLMState",
    "StackMDAEngine",
    "from_config",
]
