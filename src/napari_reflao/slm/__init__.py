"""Zernike coefficients <-> SLM frames: two halves, pupil geometry, phase wrapping, grey levels.

The SLM (Meadowlark HSP1920: 1920 x 1152 pixels, 8-bit) is split into a left half for the
excitation path and a right half for the detection path (:data:`HALVES`).

- :class:`SLMLayout`, :class:`SLMGeometry` -- the frame size and where each half's pupil lies.
- :func:`frame_from_coefficients`, :func:`pattern_phase` -- the reference pattern;
  :class:`PatternRenderer` caches each half's basis; :class:`FastPatternRenderer` draws the same
  frames in a few milliseconds (what an acquisition uses).
- :func:`phase_from_frame`, :func:`half_field_at`, :func:`coefficients_from_frame` -- read a
  frame back.
- :func:`coefficient_vector`, :func:`check_frame`, :func:`check_grey_level` -- the one check of
  a coefficient vector, of a frame (uint8, or integers 0..255) and of a uniform grey level,
  shared by every path to the SLM.
- :func:`save_coefficients`, :func:`load_coefficients`, :func:`read_coefficients` -- both
  halves' coefficients as a ``.json`` or ``.npy`` file (what the SLM and Correction widgets
  save and load), an SLM pattern or a prediction (:class:`CoefficientFile`).

Import from here, not from the underscore modules.
"""

from napari_reflao.slm._checks import (
    MAX_PATTERN_RAD,
    check_frame,
    check_grey_level,
    check_pattern_range,
    coefficient_vector,
    pattern_bound_rad,
)
from napari_reflao.slm._fast import FastPatternRenderer
from napari_reflao.slm._files import (
    CoefficientFile,
    load_coefficients,
    read_coefficients,
    save_coefficients,
)
from napari_reflao.slm._layout import HALVES, SLMGeometry, SLMLayout
from napari_reflao.slm._readback import coefficients_from_frame, half_field_at, phase_from_frame
from napari_reflao.slm._render import PatternRenderer, frame_from_coefficients, pattern_phase

__all__ = [
    "HALVES",
    "MAX_PATTERN_RAD",
    "CoefficientFile",
    "FastPatternRenderer",
    "PatternRenderer",
    "SLMGeometry",
    "SLMLayout",
    "check_frame",
    "check_grey_level",
    "check_pattern_range",
    "coefficient_vector",
    "coefficients_from_frame",
    "frame_from_coefficients",
    "half_field_at",
    "load_coefficients",
    "pattern_bound_rad",
    "pattern_phase",
    "phase_from_frame",
    "read_coefficients",
    "save_coefficients",
]
