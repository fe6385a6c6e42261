"""The pymmcore-plus MDA engine for focus stacks: wait for the SLM, snap every plane."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from pymmcore_plus.mda import MDAEngine

if TYPE_CHECKING:
    from collections.abc import Iterator

    import useq

    from napari_reflao.acquisition._microscope import Microscope


class StackMDAEngine(MDAEngine):
    """pymmcore-plus ``MDAEngine`` for focus stacks: waits for the SLM, snaps every plane.

    The stock engine displays an event's SLM image and snaps immediately (no settle wait), and
    snaps only the current camera. This engine displays, waits until the SLM has settled
    (:meth:`Microscope.wait_for_slm`), then snaps each of the microscope's cameras (or the
    channels of its multi-channel camera), yielding one frame per plane with index ``"cam"``
    (as pymmcore-plus does for Multi Camera). Frames are full camera images. The yielded events
    drop ``slm_image`` (2.2 MB per frame in metadata); ``metadata["reflao"]`` keeps the
    coefficients. A camera error raises :class:`CameraError` (the stock engine only logs it).

    An image shown on the microscope's SLM updates its record (:attr:`Microscope.exc_rad`,
    :attr:`Microscope.det_rad`): to ``metadata["reflao"]`` (the events of
    :meth:`Microscope.mda_events`), else to the coefficients fitted to the frame.
    """

    def __init__(self, microscope: Microscope, **kwargs: Any) -> None:
        super().__init__(microscope.core, **kwargs)
        self.microscope = microscope

    def exec_single_event(self, event: useq.MDAEvent) -> Iterator[Any]:
        """Display the event's SLM image, wait for it to settle, snap every plane."""
        scope = self.microscope
        core = self.mmcore
        if event.slm_image is not None:
            slm = event.slm_image.device or core.getSLMDevice()
            core.displaySLMImage(slm)
            scope.wait_for_slm()
            if slm == scope.slm:
                scope._record_event(event)
            event = event.model_copy(update={"slm_image": None})
        t0 = event.metadata.get("runner_t0") or time.perf_counter()
        frames = list(scope.snap_frames())
        elapsed_ms = (time.perf_counter() - t0) * 1000
        for k, (label, img) in enumerate(frames):
            sub = event
            if len(frames) > 1:
                sub = event.model_copy(update={"index": {**event.index, "cam": k}})
            device = core.getPhysicalCameraDevice(k) if scope.multi_channel else label
            meta = self.get_frame_metadata(sub, runner_time_ms=elapsed_ms, camera_device=device)
            yield img, sub, meta
