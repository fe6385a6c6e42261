"""The ways to correct the excitation focus, side by side, and the calibrations they rely on.

- **Network correction** (``_network``): :class:`Corrector` estimates the aberrations from
  reflected focus stacks with a trained network (mirror mode: Networks 1 / 2; guide-star mode:
  Network 3 with :func:`excitation_from_detection`) and displays the conjugate phase; one shot,
  or :meth:`Corrector.closed_loop`. Its state is the microscope's record of what the SLM shows;
  it keeps only its undo steps.
- **Refinement** (``_refine``): :class:`Refiner` fits the differentiable forward model to
  the stacks already taken, started from the network's estimate (the return phase, with each
  stack's exposure and dark pedestal; Levenberg–Marquardt, Fisher sigmas);
  ``Corrector(refine=...)`` puts it in every estimate.
- **Two-photon phase diversity** (``_diversity``): :class:`DiversityFitter` fits the excitation
  phase to two-photon frames of beads taken with known SLM patterns (Gonsalves' metric: the
  bead map eliminated), every mode included; :func:`diversity_search` corrects with it
  (``search="diversity"`` in :func:`hybrid_correct` and :func:`loop_and_search`).
- **Modal sensorless AO** (``_sensorless``): :func:`modal_sensorless` maximises a scalar metric
  (e.g. the two-photon signal) with ``2N + 1`` measurements per round: the classical baseline,
  and the fallback where there is no reflection to sense.
- **Two-photon signal** (``_twophoton``): :class:`TwoPhotonSignal` is the sensorless metric
  from the instrument's two-photon detector (the frame's mean above dark, proportional to the
  two-photon signal of a plane), counted by the microscope.
- **Searches with a calibrated curvature** (``_search``): :func:`curvature_sensorless`
  (``N + 2`` frames a round) and :func:`model_sensorless`; :func:`calibrate_curvature` measures
  the curvature once.
- **Hybrid correction** (``_hybrid``): :func:`hybrid_correct` takes one network shot for the
  modes a reflected stack can see (:func:`visible_modes`: the even ones on a mirror) and
  searches the blind ones (:data:`BLIND_MODES`) on the two-photon signal; :func:`apply_visible`
  is mirror mode without a two-photon detector (the modes a stack cannot see left alone).
  :func:`loop_and_search` is the guide stars' counterpart: the network's watched closed loop,
  then a short search of its residual (:data:`GUIDE_STAR_SEARCH_MODES`) on the same signal.
- **Calibration** (``_calibration``): :func:`centre_slm_half` centres an SLM half on the pupil;
  :func:`measure_correspondence` measures the excitation<->detection matrix the guide-star mode
  can use (:func:`save_matrix`, :func:`load_matrix`; ``_parity``: :func:`deviation_from_parity`,
  its distance from an ideal mirror's ``diag((-1)^m)``).
- **Rig calibration** (``_rig_calibration``): :func:`calibrate_rig` displays a designed set of
  known patterns on a mirror and :func:`fit_rig_profile` fits the rig's
  :class:`~napari_reflao.optics.RigProfile` to the stacks (registrations, SLM distance, beam,
  camera planes, static aberrations), with uncertainties and a held-out check.

- **The excitation's own aberration** (``_excitation``): :func:`calibrate_excitation`
  measures it once per rig with the two-photon search on a calibration sample and writes it
  into the :class:`~napari_reflao.optics.RigProfile`, whose system correction the microscope
  then shows beneath every pattern (``Microscope.use_rig``); :func:`replay_excitation_search`
  replays that search on the measured rig's model for its own error and offset.

- **The gate before the SLM** (``_gate``): :func:`check_correction` checks every correction
  about to be displayed against :class:`CorrectionBounds` (per mode, RMS, the phase step per
  SLM pixel, finite sigmas) and raises :class:`ImplausibleCorrectionError` before anything is
  displayed; :func:`check_correspondence_matrix` refuses a near-singular matrix.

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
from napari_reflao.correction._diversity import (
    DiversityFit,
    DiversityFitter,
    diversity_fitter_for,
    diversity_search,
)
from napari_reflao.correction._excitation import (
    ExcitationCalibration,
    ExcitationReplay,
    calibrate_excitation,
    excitation_min_frames,
    replay_excitation_search,
)
from napari_reflao.correction._gate import (
    DEFAULT_BOUNDS,
    CorrectionBounds,
    IllConditionedMatrixError,
    ImplausibleCorrectionError,
    check_correction,
    check_correspondence_matrix,
    max_phase_step_rad_per_px,
)
from napari_reflao.correction._hybrid import (
    BLIND_MODES,
    DEFAULT_CURVATURE,
    GUIDE_STAR_SEARCH_MODES,
    MIRROR_SEARCH,
    SEARCHES,
    HybridResult,
    apply_visible,
    auto_search,
    blind_modes,
    calibrate_blind_curvature,
    curvature_span,
    hybrid_correct,
    hybrid_min_frames,
    loop_and_search,
    loop_and_search_min_frames,
    mask_estimate,
    rig_curvature,
    search_min_frames,
    visible_modes,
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
from napari_reflao.correction._parity import deviation_from_parity
from napari_reflao.correction._refine import Refinement, Refiner, refiner_for
from napari_reflao.correction._registration import recentred
from napari_reflao.correction._rig_calibration import (
    RigCalibration,
    RigCalibrationError,
    calibrate_rig,
    calibration_patterns,
    fit_rig_profile,
    heldout_patterns,
)
from napari_reflao.correction._search import (
    CurvatureCalibration,
    calibrate_curvature,
    curvature_sensorless,
    model_sensorless,
)
from napari_reflao.correction._sensorless import SensorlessResult, modal_sensorless
from napari_reflao.correction._twophoton import (
    DarkFrameError,
    TwoPhotonMicroscope,
    TwoPhotonSignal,
    frame_metric,
)

__all__ = [
    "BLIND_MODES",
    "DEFAULT_BOUNDS",
    "DEFAULT_CURVATURE",
    "GUIDE_STAR_MAPPINGS",
    "GUIDE_STAR_SEARCH_MODES",
    "MIRROR_SEARCH",
    "SEARCHES",
    "CentringResult",
    "CorrectionBounds",
    "Corrector",
    "CurvatureCalibration",
    "DarkFrameError",
    "DiversityFit",
    "DiversityFitter",
    "Estimate",
    "ExcitationCalibration",
    "ExcitationReplay",
    "HybridResult",
    "IllConditionedMatrixError",
    "ImplausibleCorrectionError",
    "LoopResult",
    "Predictor",
    "Refinement",
    "Refiner",
    "RigCalibration",
    "RigCalibrationError",
    "SensorlessResult",
    "StackMicroscope",
    "TwoPhotonMicroscope",
    "TwoPhotonSignal",
    "apply_visible",
    "asymmetry",
    "auto_search",
    "blind_modes",
    "calibrate_blind_curvature",
    "calibrate_curvature",
    "calibrate_excitation",
    "calibrate_rig",
    "calibration_patterns",
    "centre_slm_half",
    "centre_symmetric_pattern",
    "check_correction",
    "check_correspondence_matrix",
    "check_stack",
    "correspondence_matrix",
    "curvature_sensorless",
    "curvature_span",
    "deviation_from_parity",
    "diversity_fitter_for",
    "diversity_search",
    "excitation_from_detection",
    "excitation_min_frames",
    "fit_rig_profile",
    "frame_metric",
    "heldout_patterns",
    "hybrid_correct",
    "hybrid_min_frames",
    "load_matrix",
    "loop_and_search",
    "loop_and_search_min_frames",
    "mask_estimate",
    "max_phase_step_rad_per_px",
    "measure_correspondence",
    "modal_sensorless",
    "model_sensorless",
    "recentred",
    "refiner_for",
    "replay_excitation_search",
    "rig_curvature",
    "save_matrix",
    "search_min_frames",
    "visible_modes",
]
