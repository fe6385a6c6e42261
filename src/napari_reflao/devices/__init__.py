"""The microscope's devices: a simulated bench, UniMMCore Python devices, the Meadowlark SLM.

- :class:`SimulatedBench` -- plain Python: renders camera images from the SLM frames displayed.
- :class:`SimulatedBenchDevice`, :class:`SimulatedSLM`, :class:`SimulatedCamera` -- UniMMCore
  devices (``#py pyDevice`` lines of ``mm_config/reflao_sim.cfg``) sharing one bench.
- :class:`MeadowlarkSLM` -- the real SLM through the Blink SDK (``mm_config/reflao_rig.cfg``).
- :func:`load_config` -- load a config, reporting bad lines as ``file:line: problem``.

Import from here, not from the underscore modules.
"""

from napari_reflao.devices._bench import (
    ABERRATION_PARITIES,
    REFLECTORS,
    SYMMETRY_BREAKING,
    SimulatedBench,
    bench_sample,
    symmetry_breaking,
)
from napari_reflao.devices._config import (
    ConfigError,
    ConfigProblem,
    load_config,
    validate_config,
)
from napari_reflao.devices._meadowlark import MeadowlarkSLM, find_blink_sdk
from napari_reflao.devices._sim_devices import (
    SimulatedBenchDevice,
    SimulatedCamera,
    SimulatedSLM,
    bench_of,
)
from napari_reflao.devices._slm_base import GEOMETRY_PROPERTIES, ReflaoSLM

__all__ = [
    "ABERRATION_PARITIES",
    "GEOMETRY_PROPERTIES",
    "REFLECTORS",
    "SYMMETRY_BREAKING",
    "ConfigError",
    "ConfigProblem",
    "MeadowlarkSLM",
    "ReflaoSLM",
    "SimulatedBench",
    "SimulatedBenchDevice",
    "SimulatedCamera",
    "SimulatedSLM",
    "bench_of",
    "bench_sample",
    "find_blink_sdk",
    "load_config",
    "symmetry_breaking",
    "validate_config",
]
