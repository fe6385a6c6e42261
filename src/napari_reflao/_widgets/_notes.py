"""What the Correction widget says of an estimate, and where it finds the rig's profile.

Qt-free text: the uncertainty gate's note, the warning for a prediction far beyond what the
network was trained on, and the rig profile beside a config (issue 26).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from napari_reflao._util import noll_ranges
from napari_reflao.optics import rms_wavefront

if TYPE_CHECKING:
    from pathlib import Path

__all__ = ["FAR_BEYOND_TRAINING", "modes_text", "plausibility_note", "profile_beside_config",
           "trained_rms", "uncertain_note"]


def modes_text(modes: Any) -> str:
    """Noll indices as ``"Z4 Z5"`` (``"none"`` for none)."""
    return " ".join(f"Z{j}" for j in modes) or "none"


def uncertain_note(corrector: Any, among: Any = None) -> str:
    """``"; uncertain, left alone: Z…"``: the excitation modes the uncertainty gate kept off.

    Of the update the SLM shows (``corrector.last_applied``), those of ``among`` (Noll
    indices; ``None``: all) whose sigma exceeded the gate; ``""`` when there are none, the gate
    is off, the network has no variance head or nothing was applied.
    """
    est = getattr(corrector, "last_applied", None)
    if est is None:
        return ""
    gated = [j for j in corrector.gated_modes(est)["exc"] if among is None or j in among]
    return "; uncertain, left alone: " + noll_ranges(gated) if gated else ""


FAR_BEYOND_TRAINING = 2.0
"""A prediction whose RMS (either path) exceeds this many times the strongest aberration the
network was trained on gets a warning: the network has never seen such a stack, and its
reading of one is not to be trusted (the gate refuses only what the SLM cannot show)."""


def trained_rms(spec: Any) -> tuple[float, str] | None:
    """The strongest RMS aberration per path (rad) a model was trained on, and what it was.

    From the model's recorded optics (``spec.optical_params``): its draw of strengths
    (``draw``: the upper bound of the range) or the paper's recipe at its ``scale``
    (``napari_reflao.datasets.recipe_rms``). ``None`` when the model records neither.
    """
    from napari_reflao.datasets import Draw

    optics = getattr(spec, "optical_params", None) or {}
    n_modes = int(getattr(spec, "n_modes", 0) or 0)
    if "scale" not in optics or n_modes < 2:
        return None
    try:
        draw = Draw.from_plain(optics.get("draw"))
        scale = float(optics["scale"])
        top = float(draw.max_rms_rad(n_modes, scale))
    except (TypeError, ValueError):
        return None
    what = (f"the paper's recipe at scale {scale:g}" if draw.is_recipe
            else f"strengths up to {top:.3g} rad RMS")
    return top, what


def plausibility_note(estimate: Any, spec: Any, name: str = "the network") -> str:
    """``" <b>Warning</b>: …"`` when a prediction lies far beyond the model's training data.

    Far beyond: an RMS (excitation or detection) above :data:`FAR_BEYOND_TRAINING` times
    :func:`trained_rms`; ``""`` otherwise, or when the model records no training strength.
    """
    trained = trained_rms(spec)
    if trained is None:
        return ""
    top, what = trained
    worst = [(path, float(rms_wavefront(c))) for path, c in
             (("excitation", estimate.exc_rad), ("detection", estimate.det_rad))
             if c is not None]
    path, rms = max(worst, key=lambda x: x[1])
    if rms <= FAR_BEYOND_TRAINING * top:
        return ""
    return (f" <b>Warning</b>: the predicted {path} RMS, {rms:.3g} rad, is {rms / top:.0f}x "
            f"the strongest aberration {name} was trained on ({top:.3g} rad RMS, {what}): "
            "this stack is unlike its training data and the prediction is not to be trusted; "
            "check the stack (exposure, focus, sample) before <b>Apply</b>.")


def profile_beside_config(config: str | None) -> Path | None:
    """The rig profile ``reflao calibrate rig`` wrote for ``config``, if there is one."""
    from napari_reflao.cli._rig import default_profile_path

    path = default_profile_path(config)
    return path if path.is_file() else None
