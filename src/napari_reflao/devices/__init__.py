"""The microscope's devices: a simulated bench, UniMMCore Python devices, the Meadowlark SLM.

- :class:`SimulatedBench` -- plain Python: renders camera images from the SLM frames displayed.
- :class:`SimulatedBenchDevice`, :class:`SimulatedSLM`, :class:`SimulatedCamera` -- UniMMCore
  devices (``#py pyDevice`` lines of ``mm_config/reflao_sim.cfg``) sharing one bench.
- :class:`SimulatedTwoPhotonDetector` -- the two-photon image of the bench's beads under the
  excitation the SLM shows, as a camera (``TwoPhoton`` in ``reflao_sim.cfg``).
- :class:`MeadowlarkSLM` -- the real SLM through the Blink SDK (``mm_config/reflao_rig.cfg``).
- :func:`load_config` -- load a config, reporting bad lines as ``file:line: problem``;
  :func:`find_config` -- where a config lies (default :data:`DEFAULT_CONFIG`, the simulated rig);
  :func:`shipped_configs` -- the configs that come with the package, by file name.
- :func:`announce_current_devices` -- tell the core's listeners which Python devices are
  its camera, SLM, ... (UniMMCore announces them as ``""``; :func:`load_config` calls it).

Import from here, not from the underscore modules.
"""

from napari_reflao.devices._bench import SimulatedBench
from napari_reflao.devices._bench_sample import (
    ABERRATION_PARITIES,
    REFLECTORS,
    SYMMETRY_BREAKING,
    bench_sample,
    symmetry_breaking,
)
from napari_reflao.devices._config import (
    DEFAULT_CONFIG,
    DEVICE_ROLES,
    ConfigError,
    ConfigProblem,
    announce_current_devices,
    find_config,
    load_config,
    shipped_configs,
    validate_config,
)
from napari_reflao.devices._meadowlark import MeadowlarkSLM, find_blink_sdk
from napari_reflao.devices._sim_devices import (
    SimulatedBenchDevice,
    SimulatedCamera,
    SimulatedSLM,
    bench_of,
)
from napari_reflao.devices._sim_two_photon import TWO_PHOTON_ROLE, SimulatedTwoPhotonDetector
from napari_reflao.devices._slm_base import GEOMETRY_PROPERTIES, ReflaoSLM

__all__ = [
    "ABERRATION_PARITIES",
    "DEFAULT_CONFIG",
    "DEVICE_ROLES",
    "GEOMETRY_PROPERTIES",
    "REFLECTORS",
    "SYMMETRY_BREAKING",
    "TWO_PHOTON_ROLE",
    "ConfigError",
    "ConfigProblem",
    "MeadowlarkSLM",
    "ReflaoSLM",
    "SimulatedBench",
    "SimulatedBenchDevice",
    "SimulatedCamera",
    "SimulatedSLM",
    "SimulatedTwoPhotonDetector",
    "announce_current_devices",
    "bench_of",
    "bench_sample",
    "find_blink_sdk",
    "find_config",
    "load_config",
    "shipped_configs",
    "symmetry_breaking",
    "validate_config",
]
