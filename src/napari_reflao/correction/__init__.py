"""The ways to correct the excitation focus, side by side, and the calibrations they rely on.

- **Network correction** (``_network``): :class:`Corrector` estimates the aberrations from
  reflected focus stacks with a trained network (mirror mode: Networks 1 / 2; guide-star mode:
  Network 3 with :func:`excitation_from_detection`) and displays the conjugate phase; one shot,
  or :meth:`Corrector.closed_loop`. Its state is the microscope's record of what the SLM shows;
  it keeps only its undo steps.
- **Modal sensorless AO** (``_sensorless``): :func:`modal_sensorless` maximises a scalar metric
  (e.g. the two-photon signal) with ``2N + 1`` measurements per round: the classical baseline,
  and the fallback where there is no reflection to sense.
- **Calibration** (``_calibration``): :func:`centre_slm_half` centres an SLM half on the pupil;
  :func:`measure_correspondence` measures the excitation<->detection matrix the guide-star mode
  can use (:func:`save_matrix`, :func:`load_matrix`).

Each takes the microscope itself (:class:`napari_reflao.acquisition.Microscope`, or anything
with its ``display`` / ``snap_stack``), so a script and the widgets call the same functions.
Import from here, not from the underscore modules.
"""

from napari_reflao.correction._calibration import (
    CentringResult,
    asymmetry,
    centre_slm_half,
    centre_symmetric_pattern,
    correspondence_matrix,
    load_matrix,
    measure_correspondence,
    save_matrix,
)
from napari_reflao.correction._network import (
    GUIDE_STAR_MAPPINGS,
    Corrector,
    Estimate,
    LoopResult,
    Predictor,
    StackMicroscope,
    check_stack,
    excitation_from_detection,
)
from napari_reflao.correction._sensorless import SensorlessResult, modal_sensorless

__all__ = [
    "GUIDE_STAR_MAPPINGS",
    "CentringResult",
    "Corrector",
    "Estimate",
    "LoopResult",
    "Predictor",
    "SensorlessResult",
    "StackMicroscope",
    "asymmetry",
    "centre_slm_half",
    "centre_symmetric_pattern",
    "check_stack",
    "correspondence_matrix",
    "excitation_from_detection",
    "load_matrix",
    "measure_correspondence",
    "modal_sensorless",
    "save_matrix",
]
