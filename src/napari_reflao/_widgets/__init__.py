"""napari dock widgets and sample data (Qt / magicgui live here only).

Each widget takes ``napari_viewer`` (napari passes it) and ``mmcore=`` (default: the shared
pymmcore-plus core), is a thin view of the core's :class:`~napari_reflao.rig.Rig` (the Qt-free
state the widgets of one core share) and calls the same functions a script would:
``napari_reflao.acquisition``, ``datasets``, ``training``, ``network`` and ``correction``.
"""

from napari_reflao._widgets._calibration import CalibrationWidget
from napari_reflao._widgets._correction import CorrectionWidget
from napari_reflao._widgets._dataset import DatasetWidget
from napari_reflao._widgets._focus_stack import FocusStackWidget
from napari_reflao._widgets._microscope import MicroscopeWidget
from napari_reflao._widgets._sample_data import aberrated_focus_stack, unaberrated_focus_stack
from napari_reflao._widgets._slm import SLMWidget
from napari_reflao._widgets._training import TrainingWidget

__all__ = [
    "CalibrationWidget",
    "CorrectionWidget",
    "DatasetWidget",
    "FocusStackWidget",
    "MicroscopeWidget",
    "SLMWidget",
    "TrainingWidget",
    "aberrated_focus_stack",
    "unaberrated_focus_stack",
]
