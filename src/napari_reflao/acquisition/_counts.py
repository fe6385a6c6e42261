"""What an acquisition cost: every frame counted, and the time a real rig would need for it.

A correction is judged by what it achieves *and* by what it took from the sample: camera frames
(reflected light, harmless) and two-photon frames (each one excites the sample: photobleaching,
and on a rig 0.1-1 s each). The :class:`~napari_reflao.acquisition.Microscope` counts what it
does itself -- SLM displays, focus stacks and their camera frames, two-photon frames, axial
moves -- so that no method's own bookkeeping can leave a frame out: take
``before = scope.counts`` and ``scope.counts - before`` after the work.

The simulation runs faster (or slower) than a rig. :class:`RigTiming` holds the rig's stated
times and :meth:`FrameCounts.rig_time_s` the resulting acquisition time:

    ``t = displays * settle + stacks * camera exposure + two-photon frames * frame time
    + z moves * move time``

(the planes of one stack are exposed together on the rig: Micro-Manager's Multi Camera triggers
the three cameras at once). Computation (network inference, the search's arithmetic) is not in
it: milliseconds, next to hundreds of ms of two-photon frames.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from napari_reflao._util import check_fields

__all__ = ["FrameCounts", "RigTiming"]


@dataclass(frozen=True)
class RigTiming:
    """The times a real rig takes per action (milliseconds).

    Attributes
    ----------
    settle_ms
        Liquid-crystal settle time per SLM display (the SLM's ``SettleTime_ms``).
    camera_exposure_ms
        Exposure (frame period) of one focus stack: the reflected-light cameras' ``Exposure``;
        the planes are exposed together.
    two_photon_frame_ms
        Time of one two-photon frame (the detector's frame time).
    z_move_ms
        Axial move and settle of the reflector / focus stage for a multi-plane estimate
        (default 20 ms: a piezo objective scanner's step and settle).
    """

    settle_ms: float = 10.0
    camera_exposure_ms: float = 2.0
    two_photon_frame_ms: float = 100.0
    z_move_ms: float = 20.0

    def __post_init__(self) -> None:
        check_fields(
            self, "settle_ms", "camera_exposure_ms", "two_photon_frame_ms", "z_move_ms", ge=0
        )

    def to_dict(self) -> dict[str, float]:
        """Plain dict (milliseconds)."""
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class FrameCounts:
    """Counts of what a microscope did (integers >= 0).

    Attributes
    ----------
    camera_frames
        Reflected-light camera images (one per plane of each stack).
    stacks
        Focus stacks snapped.
    two_photon_frames
        Two-photon frames (each one excites the sample).
    slm_displays
        SLM patterns displayed (each one waits the settle time).
    z_moves
        Axial moves of the reflector or focus stage (going back counts).
    """

    camera_frames: int = 0
    stacks: int = 0
    two_photon_frames: int = 0
    slm_displays: int = 0
    z_moves: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"FrameCounts.{f.name} must be an integer >= 0, got {v!r}")

    @property
    def frames(self) -> int:
        """All frames: camera frames plus two-photon frames."""
        return self.camera_frames + self.two_photon_frames

    def __add__(self, other: FrameCounts) -> FrameCounts:
        return FrameCounts(**{f.name: getattr(self, f.name) + getattr(other, f.name)
                              for f in fields(self)})

    def __sub__(self, other: FrameCounts) -> FrameCounts:
        """What was done since ``other`` (an earlier reading of the same counter)."""
        diff = {f.name: getattr(self, f.name) - getattr(other, f.name) for f in fields(self)}
        if any(v < 0 for v in diff.values()):
            raise ValueError(f"{other} is not an earlier reading than {self}")
        return FrameCounts(**diff)

    def rig_time_s(self, timing: RigTiming) -> float:
        """Acquisition time on a real rig with ``timing`` (seconds; module docstring)."""
        ms = (self.slm_displays * timing.settle_ms + self.stacks * timing.camera_exposure_ms
              + self.two_photon_frames * timing.two_photon_frame_ms
              + self.z_moves * timing.z_move_ms)
        return ms / 1e3

    def to_dict(self, timing: RigTiming | None = None) -> dict[str, Any]:
        """Plain dict of the counts and ``frames``; with ``timing``, also ``rig_time_s``."""
        d: dict[str, Any] = asdict(self)
        d["frames"] = self.frames
        if timing is not None:
            d["rig_time_s"] = self.rig_time_s(timing)
            d["timing_ms"] = timing.to_dict()
        return d
