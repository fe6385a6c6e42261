"""The SLM refuses patterns it cannot draw faithfully, and draws faithfully up to the bound
(issue 27: a 1e6 rad coefficient was drawn up to 22 grey levels wrong, silently)."""

from __future__ import annotations

import numpy as np
import pytest

from napari_reflao.slm import (
    MAX_PATTERN_RAD,
    FastPatternRenderer,
    PatternRenderer,
    SLMLayout,
    frame_from_coefficients,
    pattern_bound_rad,
)


def grey_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Wrapped difference of two frames, grey levels."""
    return np.abs((a.astype(int) - b.astype(int) + 128) % 256 - 128)


@pytest.mark.parametrize("renderer", [FastPatternRenderer, PatternRenderer])
def test_a_huge_coefficient_is_refused_with_the_bound_in_the_message(renderer):
    r = renderer(SLMLayout(), 28)
    c = np.zeros(28)
    c[3] = 1e6  # Z4, max |Z4| = sqrt(3)
    with pytest.raises(ValueError, match=r"exc_rad: the pattern reaches up to 1.73e\+06 rad"
                                         r".*1e\+04 rad"):
        r.frame(c, None)
    with pytest.raises(ValueError, match="det_rad"):
        r.frame(None, c)


def test_up_to_the_bound_every_pixel_is_within_one_grey_level_of_the_exact_pattern():
    rng = np.random.default_rng(1)
    c = rng.normal(size=28)
    c[0] = 0.0
    c *= 0.999 * MAX_PATTERN_RAD / pattern_bound_rad(c)
    layout = SLMLayout()
    fast = FastPatternRenderer(layout, 28).frame(c, -c)
    exact = frame_from_coefficients(c, -c, layout)
    assert grey_error(fast, exact).max() <= 1


def test_the_bound_is_the_largest_phase_of_a_single_mode():
    from napari_reflao.optics import phase_map

    for j, amplitude in ((4, 2.0), (7, -1.5), (11, 0.8), (28, 0.3)):
        c = np.zeros(28)
        c[j - 1] = amplitude
        peak = np.abs(phase_map(c, 256)).max()
        assert peak <= pattern_bound_rad(c) <= peak * 1.05
