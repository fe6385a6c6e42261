"""UniMMCore Python devices of the simulated rig: a bench (hub), an SLM and three cameras.

Loaded from a config file (``mm_config/reflao_sim.cfg``)::

    #py pyDevice,Bench,napari_reflao.devices,SimulatedBenchDevice
    #py pyDevice,SLM,napari_reflao.devices,SimulatedSLM
    #py pyDevice,CamBefore,napari_reflao.devices,SimulatedCamera

The SLM and the cameras share one :class:`~napari_reflao.devices.SimulatedBench`, held by the
:class:`SimulatedBenchDevice`. A UniMMCore device only sees an events proxy of its core, so the
bench devices register their bench in a module-level registry keyed by (core, label); the SLM
and cameras look it up when they need it (initialisation runs in parallel threads, in no fixed
order). Which bench: the device's ``Bench`` property (a bench device label), else its parent hub
(``Parent,CamBefore,Bench``), else the only bench loaded in that core. :func:`bench_of` gives a
script the same object.

Every property setter emits ``core.events.propertyChanged`` (pymmcore-plus 0.18.1 does not for
Python devices); the cameras' exposure setter also emits ``exposureChanged``.
"""

from __future__ import annotations

import math
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from pymmcore_plus.experimental.unicore import HubDevice, SimpleCameraDevice

from napari_reflao._util import check_float
from napari_reflao.devices._bench import SimulatedBench
from napari_reflao.devices._bench_sample import (
    REFLECTORS,
    SYMMETRY_BREAKING,
    bench_sample,
    symmetry_breaking,
)
from napari_reflao.devices._slm_base import ReflaoSLM, attr_getter, method_setter
from napari_reflao.optics import BeadField, CameraModel
from napari_reflao.optics.spectra import SPECTRA

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from numpy.typing import DTypeLike

__all__ = ["SimulatedBenchDevice", "SimulatedCamera", "SimulatedSLM", "bench_of"]

# ------------------------------------------------------------------------------ registry
_REGISTRY: dict[tuple[Any, str], SimulatedBench] = {}
_REGISTRY_LOCK = threading.Lock()


def _core_key(device: Any) -> Any:
    """An object equal for all devices of one core: its ``propertyChanged`` signal.

    psygnal returns the same ``SignalInstance`` to every proxy of a core; Qt returns bound
    signals that compare (and hash) equal.
    """
    return device.core.events.propertyChanged


def _lookup(key: Any, label: str, who: str) -> SimulatedBench:
    with _REGISTRY_LOCK:
        mine = {lbl: b for (k, lbl), b in _REGISTRY.items() if k == key}
    if label:
        if label in mine:
            return mine[label]
        raise RuntimeError(
            f"{who}: no SimulatedBenchDevice labelled {label!r} is loaded and initialised in "
            f"this core (benches: {sorted(mine) or 'none'})"
        )
    if len(mine) == 1:
        return next(iter(mine.values()))
    if not mine:
        raise RuntimeError(
            f"{who}: no SimulatedBenchDevice is loaded and initialised in this core; add "
            "'#py pyDevice,Bench,napari_reflao.devices,SimulatedBenchDevice' to the config"
        )
    raise RuntimeError(
        f"{who}: several benches are loaded ({sorted(mine)}); set its 'Bench' property"
    )


def bench_of(core: Any, label: str = "") -> SimulatedBench:
    """The :class:`SimulatedBench` a core's simulated devices share.

    Parameters
    ----------
    core
        The ``UniMMCore`` the config was loaded into.
    label
        Label of the :class:`SimulatedBenchDevice`; ``""`` for the only one.
    """
    return _lookup(core.events.propertyChanged, label, "bench_of")


class _BenchUser:
    """Mixin: find the shared bench (``Bench`` property, parent hub, or the only one)."""

    _bench_label: str = ""

    def _register_bench_property(self) -> None:
        """The ``Bench`` property: label of the bench device ("" = parent hub or the only one)."""
        dev: Any = self
        dev.register_property(
            "Bench",
            default_value="",
            getter=attr_getter("_bench_label"),
            setter=method_setter("_set_bench_label", str),
            property_type=str,
        )

    def _set_bench_label(self, label: str) -> None:
        self._bench_label = label
        _emit(self, "Bench", label)

    def _bench(self) -> SimulatedBench:
        dev: Any = self
        label = self._bench_label or dev.get_parent_label()
        who = f"{type(self).__name__} {dev.get_label()!r}"
        return _lookup(_core_key(dev), label, who)

    def _find_bench(self) -> SimulatedBench | None:
        try:
            return self._bench()
        except (RuntimeError, AttributeError):
            return None


def _emit(device: Any, name: str, value: Any) -> None:
    try:
        core = device.core
    except AttributeError:  # not loaded into a core
        return
    core.events.propertyChanged.emit(device.get_label(), name, str(value))


def _flag(value: Any, name: str) -> bool:
    s = str(value).strip().lower()
    if s in ("on", "1", "true", "yes"):
        return True
    if s in ("off", "0", "false", "no"):
        return False
    raise ValueError(f"{name} must be 'On' or 'Off', got {value!r}")


# ------------------------------------------------------------------------------ bench
class SimulatedBenchDevice(HubDevice):
    """The simulated bench and sample (a hub; the SLM and cameras render through it).

    Properties
    ----------
    Reflector
        ``Mirror``, ``Guide star``, ``Beads on mirror``, ``Beads in agarose`` (see
        :func:`napari_reflao.devices.bench_sample` for the approximations).
    MirrorZ_um
        Axial offset of the reflector from focus (micrometres, positive away from the objective).
    AberrationScale
        Strength of the sample's aberrating layer: the scale of one draw of the paper's recipe
        (0 = none, 1 = the literal recipe, which needs ``PupilSize_px`` 256).
    AberrationSeed
        Seed of that draw.
    LayerDistance_um
        Distance of the layer from the reflector (micrometres); 0 = in the pupil plane.
    AberrationModes
        Modes ``J`` of the draw (2..66).
    AberrationParity
        ``All`` (Z2..ZJ), ``Even`` or ``Odd``: the modes the draw is made over (azimuthal order
        m even: the modes a mirror doubles; a pupil-plane aberration on a mirror shows only
        these).
    AberrationSpectrum
        ``Recipe`` (the paper's), ``Smooth`` (falling with radial order, no tip/tilt) or
        ``Tissue`` (spherical, astigmatism, coma) or ``Concentrated`` (most of the RMS in one
        or two modes): see :mod:`napari_reflao.optics.spectra`.
    AberrationRMS_rad
        RMS wavefront of the layer, radians; 0 = the strength ``AberrationScale`` gives
        (scale x 5.98 rad for 28 modes), for every spectrum.
    SymmetryBreaking
        The bench's true imperfections: ``Typical``, ``None``, ``Registration only``,
        ``Off-conjugate only``.
    RigProfile
        Path of a rig profile (:class:`~napari_reflao.optics.RigProfile` JSON) whose
        instrument the bench *is*: its imperfections (registrations, SLM distance, beam,
        static aberrations) and camera planes (defocus, lateral offsets) replace
        ``SymmetryBreaking``'s and the default planes; ``""`` (default) for none. A bench that
        differs from what the networks assume, to calibrate and correct.
    Noise
        ``On`` / ``Off`` (photon and read noise; Off also drops the dark background).
    NoiseSeed
        Seed of the noise generator (set it to restart the stream).
    ExposureMode
        ``Auto``: every focus stack is scaled so its brightest pixel reads 240 counts (the
        cameras' Exposure and Gain are then ignored), as a user sets exposure on the rig;
        ``Manual``: counts = intensity x ``Brightness_counts_per_ms`` x Exposure x Gain.
    Brightness_counts_per_ms
        Manual exposure: counts per millisecond of the unaberrated in-focus peak.
    PupilSize_px, StackSize_px
        Pupil grid ``N`` and the rendered plane size ``M`` (192 for the networks).
    BeadCount, BeadSeed
        The fluorescent beads of the ``Beads ...`` reflectors: how many, and the seed of their
        random positions in the focal plane (:class:`~napari_reflao.optics.BeadField`); what a
        two-photon detector (:class:`SimulatedTwoPhotonDetector`) images. The other
        reflectors do not fluoresce.
    """

    def __init__(self) -> None:
        super().__init__()
        self.bench = SimulatedBench(camera=CameraModel())
        self._reflector = "Mirror"
        self._mirror_z_um = 0.0
        self._aberration_scale = 0.0
        self._aberration_seed = 0
        self._layer_distance_um = 0.0
        self._aberration_modes = 28
        self._aberration_parity = "All"
        self._aberration_spectrum = "Recipe"
        self._aberration_rms_rad = 0.0
        self._symmetry = "Typical"
        self._rig_profile = ""
        self._noise = "On"
        self._noise_seed = 0
        self._exposure_mode = "Auto"
        self._brightness = 24.0
        self._bead_count = 40
        self._bead_seed = 0
        self._key: tuple[Any, str] | None = None
        self.bench.reseed(self._noise_seed)
        names = {"Mirror": "mirror", "Guide star": "guide star"}
        self._reflectors = {
            **names,
            "Beads on mirror": "beads on mirror",
            "Beads in agarose": "beads in agarose",
        }
        assert set(self._reflectors.values()) == set(REFLECTORS)
        self._symmetries = {s.capitalize(): s for s in SYMMETRY_BREAKING}
        self._prop("Reflector", str, "_reflector", allowed=list(self._reflectors))
        self._prop("MirrorZ_um", float, "_mirror_z_um", limits=(-200.0, 200.0))
        self._prop("AberrationScale", float, "_aberration_scale", limits=(0.0, 3.0))
        self._prop("AberrationSeed", int, "_aberration_seed", limits=(0, 2**31 - 1))
        self._prop("LayerDistance_um", float, "_layer_distance_um", limits=(0.0, 100000.0))
        self._prop("AberrationModes", int, "_aberration_modes", limits=(2, 66))
        self._prop("AberrationParity", str, "_aberration_parity", allowed=["All", "Even", "Odd"])
        self._prop("AberrationSpectrum", str, "_aberration_spectrum",
                   allowed=[s.capitalize() for s in SPECTRA])
        self._prop("AberrationRMS_rad", float, "_aberration_rms_rad", limits=(0.0, 20.0))
        self._prop("SymmetryBreaking", str, "_symmetry", allowed=list(self._symmetries))
        self._prop("RigProfile", str, "_rig_profile")
        self._prop("Noise", str, "_noise", allowed=["On", "Off"])
        self._prop("NoiseSeed", int, "_noise_seed", limits=(0, 2**31 - 1))
        self._prop("ExposureMode", str, "_exposure_mode", allowed=["Auto", "Manual"])
        self._prop("Brightness_counts_per_ms", float, "_brightness", limits=(1e-6, 1e6))
        self._prop("BeadCount", int, "_bead_count", limits=(1, 10000))
        self._prop("BeadSeed", int, "_bead_seed", limits=(0, 2**31 - 1))
        for name, size, limits in (("PupilSize_px", "pupil_size_px", (16, 512)),
                                   ("StackSize_px", "camera_size_px", (16, 480))):
            self.register_property(
                name,
                default_value=getattr(self.bench.params, size),
                getter=_size_getter(size),
                setter=_size_setter(name, size),
                limits=limits,
                property_type=int,
            )
        self._apply(check=False)

    def _prop(
        self,
        name: str,
        typ: type,
        attr: str,
        *,
        allowed: Sequence[str] | None = None,
        limits: tuple[float, float] | None = None,
    ) -> None:
        def get(dev: SimulatedBenchDevice) -> Any:
            return getattr(dev, attr)

        def set_(dev: SimulatedBenchDevice, value: Any) -> None:
            if typ is int:
                f = float(value)
                if f != round(f):
                    raise ValueError(f"{name} must be an integer, got {value!r}")
                v: Any = round(f)
            else:
                v = typ(value)
            old = getattr(dev, attr)
            setattr(dev, attr, v)
            try:
                dev._apply()
            except Exception:
                setattr(dev, attr, old)
                dev._apply(check=False)
                raise
            _emit(dev, name, v)

        self.register_property(
            name,
            default_value=getattr(self, attr),
            getter=get,
            setter=set_,
            allowed_values=allowed,
            limits=limits,
            property_type=typ,
        )

    def _set_optics(self, name: str, **changes: Any) -> None:
        old = self.bench.params
        self.bench.params = old.with_(**changes)  # validates the sizes
        try:
            self.bench.intensity()  # ... and the sampling of the sample's phase
        except Exception:
            self.bench.params = old
            raise
        _emit(self, name, next(iter(changes.values())))

    def _apply(self, check: bool = True) -> None:
        """Push the property values into the bench (sample, imperfections, camera, noise).

        With ``check``, a changed sample or imperfection is rendered once at once, so a value
        the optics cannot simulate (a phase step >= pi per pupil pixel, a layer too close for
        the grid) is refused by the setter rather than by the next snap; the render is cached
        for that snap.
        """
        b = self.bench
        version = b.config_version
        sample = bench_sample(
            self._reflectors[self._reflector],
            mirror_z_um=self._mirror_z_um,
            aberration_scale=self._aberration_scale,
            aberration_seed=self._aberration_seed,
            layer_distance_um=self._layer_distance_um or None,
            n_modes=self._aberration_modes,
            aberration_parity=self._aberration_parity.lower(),
            aberration_spectrum=self._aberration_spectrum.lower(),
            aberration_rms_rad=self._aberration_rms_rad,
        )
        if not _same_sample(sample, b.sample):
            b.sample = sample
        imp = symmetry_breaking(self._symmetries[self._symmetry])
        planes: tuple[tuple[float, float, float, float], ...] = ()
        if self._rig_profile:
            from napari_reflao.optics import OpticalParams, RigProfile

            rig = RigProfile.load(self._rig_profile)  # ValueError / OSError: the setter refuses
            imp = rig.imperfections
            nominal = OpticalParams().defocus_planes_rad  # the cameras' planes, in stack order
            planes = tuple((n, t, *rig.params.camera_shift_px(k)) for k, (n, t) in
                           enumerate(zip(nominal, rig.params.defocus_planes_rad, strict=False)))
        if imp != b.imperfections:
            b.imperfections = imp
        if planes != b.camera_planes:
            b.camera_planes = planes
        noise = _flag(self._noise, "Noise")
        camera = CameraModel() if noise else CameraModel.noiseless()
        if camera != b.camera:
            b.camera = camera
        if getattr(self, "_seeded", None) != self._noise_seed:
            b.reseed(self._noise_seed)
            self._seeded = self._noise_seed
        b.manual_exposure = self._exposure_mode == "Manual"
        b.brightness_counts_per_ms = self._brightness
        fluorescent = self._reflectors[self._reflector].startswith("beads")
        b.beads = BeadField(self._bead_count, self._bead_seed) if fluorescent else None
        if b.beads is not None:
            b.beads.lattice(b.params)  # a frame too small for the bead margin is refused here
        if check and b.config_version != version:
            b.intensity()

    def get_installed_peripherals(self) -> Sequence[tuple[str, str]]:
        """Devices that render through this bench (for the hardware configuration wizard)."""
        return (
            (
                "SimulatedSLM",
                "Simulated 1920 x 1152 phase SLM (left: excitation, right: detection)",
            ),
            ("SimulatedCamera", "Simulated 640 x 480 8-bit camera (one focus-stack plane)"),
            ("SimulatedTwoPhotonDetector",
             "Simulated laser-scanning two-photon image of the beads (photon counts, 16-bit)"),
        )

    def initialize(self) -> None:
        """Register the bench so this core's SLM and cameras find it."""
        self._key = (_core_key(self), self.get_label())
        with _REGISTRY_LOCK:
            _REGISTRY[self._key] = self.bench

    def shutdown(self) -> None:
        """Unregister the bench."""
        if self._key is not None:
            with _REGISTRY_LOCK:
                _REGISTRY.pop(self._key, None)
            self._key = None


def _size_getter(size: str) -> Any:
    """A property getter reading the bench's ``OpticalParams.<size>`` (pixels)."""

    def get(dev: Any) -> int:
        return int(getattr(dev.bench.params, size))

    return get


def _size_setter(name: str, size: str) -> Any:
    """A property setter changing the bench's ``OpticalParams.<size>`` (pixels)."""

    def set_(dev: Any, value: Any) -> None:
        dev._set_optics(name, **{size: int(float(value))})

    return set_


def _same_sample(a: Any, b: Any) -> bool:
    if (a.reflector, a.mirror_z_um, a.layer_distance_um, a.guide_star_um) != (
        b.reflector,
        b.mirror_z_um,
        b.layer_distance_um,
        b.guide_star_um,
    ):
        return False
    for name in ("exc_rad", "det_rad", "layer_rad"):
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None) or (x is not None and not np.array_equal(x, y)):
            return False
    return True


# ------------------------------------------------------------------------------ SLM
class SimulatedSLM(_BenchUser, ReflaoSLM):
    """Simulated phase SLM (1920 x 1152, uint8): displayed frames go to the shared bench.

    Without a bench the SLM still works (validation, settle timing), it just lights nothing.
    ``Bench``: label of the bench device ("" = parent hub or the only bench).
    """

    def __init__(self) -> None:
        super().__init__()
        self._register_bench_property()

    def _write_frame(self, frame: np.ndarray, now_s: float) -> float | None:
        bench = self._find_bench()
        if bench is None:
            return None
        bench.settle_ms = self.settle_ms
        # the bench checks the frame against its own SLM layout (a bench built for another SLM)
        bench.display(frame, now_s)  # the pixels start to change now (prerender inside)
        return now_s

    def _settle_changed(self, settle_ms: float) -> None:
        bench = self._find_bench()
        if bench is not None:
            bench.settle_ms = settle_ms


# ------------------------------------------------------------------------------ camera
_FAULTS = ("None", "Timeout", "Error")


class _BenchCamera(_BenchUser, SimpleCameraDevice):
    """A camera of the simulated bench: an exposure, ``Bench`` and ``SimulatedFault``.

    ``SimulatedFault`` (``None``, ``Timeout`` or ``Error``) makes the next snaps fail, to test
    fault handling; :meth:`_check_fault` raises it at the start of a snap.
    """

    _EXPOSURE_NAME = "exposure"  # what the exposure is called in an error

    def __init__(self, exposure_ms: float) -> None:
        super().__init__()
        self._exposure_ms = exposure_ms
        self._fault = "None"

    def _register_bench_and_fault(self) -> None:
        """The ``Bench`` and ``SimulatedFault`` properties (after a camera's own)."""
        self._register_bench_property()
        self.register_property(
            "SimulatedFault",
            default_value="None",
            getter=attr_getter("_fault"),
            setter=method_setter("_set_fault", str),
            allowed_values=list(_FAULTS),
            property_type=str,
        )

    def get_exposure(self) -> float:
        """Exposure (a scanned detector's frame time), milliseconds."""
        return self._exposure_ms

    def set_exposure(self, exposure: float) -> None:
        """Set the exposure (milliseconds, > 0)."""
        v = check_float(exposure, self._EXPOSURE_NAME, gt=0, unit="ms")
        self._exposure_ms = v
        try:
            self.core.events.exposureChanged.emit(self.get_label(), v)
        except AttributeError:
            return
        _emit(self, "Exposure", v)

    def _set_fault(self, value: str) -> None:
        self._fault = value
        _emit(self, "SimulatedFault", value)

    def _check_fault(self) -> str:
        """The camera's label, or the simulated fault raised, if one is set."""
        label = self.get_label()
        if self._fault == "Timeout":
            raise TimeoutError(f"camera {label!r} timed out waiting for a frame (simulated fault)")
        if self._fault == "Error":
            raise RuntimeError(f"camera {label!r} reported an error (simulated fault)")
        return str(label)


class SimulatedCamera(_BenchCamera):
    """Simulated 640 x 480 8-bit camera showing one plane of the bench's focus stack.

    The rendered plane (``StackSize_px``, 192 x 192) sits at the sensor centre, around the
    optical axis; the rest of the sensor is dark noise. ROI is software (base class).

    Properties
    ----------
    Exposure
        Milliseconds; scales counts when the bench's ``ExposureMode`` is ``Manual``.
    Gain
        Multiplies counts (and shot noise) in ``Manual`` mode.
    FocalPlaneOffset_rad
        The camera plane as a Z4 defocus coefficient (radians): -2, 0, +2 on the rig.
    Bench
        Label of the bench device ("" = parent hub or the only bench).
    SimulatedFault
        ``None``, ``Timeout`` or ``Error``: make the next snaps fail (to test fault handling).
    """

    SENSOR_SHAPE = (480, 640)

    def __init__(self) -> None:
        super().__init__(exposure_ms=10.0)
        self._gain = 1.0
        self._offset_rad = 0.0
        self.set_property_limits("Gain", (0.01, 100.0))
        self.set_property_limits("Exposure", (0.001, 10000.0))
        self.register_property(
            "FocalPlaneOffset_rad",
            default_value=0.0,
            getter=attr_getter("_offset_rad"),
            setter=method_setter("_set_offset"),
            limits=(-50.0, 50.0),
            property_type=float,
        )
        self._register_bench_and_fault()

    # ------------------------------------------------------------------ properties
    def get_gain(self) -> float:
        """Gain (dimensionless)."""
        return self._gain

    def set_gain(self, value: float) -> None:
        """Set the gain (dimensionless, > 0)."""
        v = check_float(value, "Gain", gt=0)
        self._gain = v
        _emit(self, "Gain", v)

    def _set_offset(self, value: Any) -> None:
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"FocalPlaneOffset_rad must be finite, got {value!r}")
        self._offset_rad = v
        bench = self._find_bench()
        if bench is not None:
            bench.plane_index(v)  # a new plane rebuilds the model now, not at the next snap
        _emit(self, "FocalPlaneOffset_rad", v)

    @property
    def focal_plane_offset_rad(self) -> float:
        """The camera plane's Z4 defocus, radians."""
        return self._offset_rad

    # ------------------------------------------------------------------ camera API
    def sensor_shape(self) -> tuple[int, int]:
        """Sensor ``(rows, cols)`` = (480, 640)."""
        return self.SENSOR_SHAPE

    def dtype(self) -> DTypeLike:
        """uint8 (8-bit, as the rig's Basler acA640-750um)."""
        return np.uint8

    def snap(self, buffer: np.ndarray) -> Mapping[str, str]:
        """Render this camera's plane of what the SLM displays now into ``buffer``."""
        self._check_fault()
        bench = self._bench()
        now = time.perf_counter()
        scale = bench.camera_scale(self._exposure_ms)
        gain = 1.0 if scale is None else self._gain
        plane = bench.plane_index(self._offset_rad)
        bench.sensor_image(plane, buffer.shape, scale=scale, gain=gain, now_s=now, out=buffer)
        return {
            "reflao_frame_version": str(bench.frame_version),
            "reflao_defocus_rad": str(self._offset_rad),
            "reflao_settled": str(bench.is_settled(now)),
        }
