"""Physics of the reflected-light microscope: pure numpy (and optional torch), no devices, no GUI.

Import from here, not from the underscore modules.
"""

from napari_reflao.optics.differentiable import DifferentiableModel
from napari_reflao.optics.forward import (
    ForwardModel,
    InsufficientMemoryError,
    PhaseStepError,
    available_memory_bytes,
    max_phase_step,
)
from napari_reflao.optics.metrics import (
    bead_image,
    bead_peak_signal,
    excitation_psf,
    excitation_strehl,
    rms_wavefront,
    strehl_ratio,
    two_photon_signal,
)
from napari_reflao.optics.parameters import (
    CameraModel,
    Imperfections,
    OpticalParams,
    Registration,
    Sample,
    SLMWindow,
)
from napari_reflao.optics.profile import (
    RigParameter,
    RigProfile,
    draw_rig,
    parameter_names,
    profile_beside,
)
from napari_reflao.optics.pupil import (
    focal_coordinates,
    mirror_defocus_phase,
    pupil_coordinates,
    pupil_disk,
    pupil_polar,
)
from napari_reflao.optics.scanning import BeadField, scanned_two_photon_image
from napari_reflao.optics.zernike import (
    fit_coefficients,
    nm_to_noll,
    noll_to_nm,
    parity,
    parity_vector,
    phase_map,
    zernike,
    zernike_basis,
    zernike_radial,
)

__all__ = [
    "BeadField",
    "CameraModel",
    "DifferentiableModel",
    "ForwardModel",
    "Imperfections",
    "InsufficientMemoryError",
    "OpticalParams",
    "PhaseStepError",
    "Registration",
    "RigParameter",
    "RigProfile",
    "SLMWindow",
    "Sample",
    "available_memory_bytes",
    "bead_image",
    "bead_peak_signal",
    "draw_rig",
    "excitation_psf",
    "excitation_strehl",
    "fit_coefficients",
    "focal_coordinates",
    "max_phase_step",
    "mirror_defocus_phase",
    "nm_to_noll",
    "noll_to_nm",
    "parameter_names",
    "parity",
    "parity_vector",
    "phase_map",
    "profile_beside",
    "pupil_coordinates",
    "pupil_disk",
    "pupil_polar",
    "rms_wavefront",
    "scanned_two_photon_image",
    "strehl_ratio",
    "two_photon_signal",
    "zernike",
    "zernike_basis",
    "zernike_radial",
]
