"""The rig profile: every instrument parameter the simulator models, in one versioned file.

A :class:`RigProfile` is what the forward model needs to be *this* rig rather than the
simulator's typical one: the optics (:class:`OpticalParams`, camera planes and their offsets
included), the imperfections (registrations of both SLM halves, the off-conjugate excitation
SLM, the beam on the SLM, the static aberration of each path) and the camera's noise. It is
plain data, written as JSON (``"format": "napari-reflao rig profile", "version": 2``), and is
what ``reflao calibrate rig`` fits and writes, what ``--rig PROFILE`` gives the simulator,
the refinement and the Corrector, and what a config's ``<config stem>.rig.json`` beside its
``.cfg`` holds.

Its scalar parameters have names (:func:`parameter_names`), e.g. ``exc_registration.shift_x``,
``camera_shift_px[2].y`` or ``det_static_rad[Z5]``, so that a fit, an uncertainty and a range
of rigs drawn at random (:func:`draw_rig`) all speak of the same numbers in the same units.

Version 2 holds the excitation's own aberration (``exc_static_rad``) in the objective pupil's
frame, as the physics does, for calibrated profiles too; version 1 recorded a two-photon
search's result in the SLM pattern's frame and is converted on reading (the SLM shows the same
system correction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from napari_reflao._util import atomic_write_text, from_plain, read_json, to_plain
from napari_reflao.optics.parameters import (
    CameraModel,
    Imperfections,
    OpticalParams,
    optical_params_plain,
)
from napari_reflao.optics.pupil import Registration
from napari_reflao.optics.zernike import parity

__all__ = [
    "PROFILE_FORMAT",
    "PROFILE_VERSION",
    "RIG_RANGES",
    "RigParameter",
    "RigProfile",
    "draw_rig",
    "parameter_names",
    "profile_beside",
]

PROFILE_FORMAT = "napari-reflao rig profile"
PROFILE_VERSION = 2

#: Static aberration modes a profile's paths hold by default: Z5..Z15. Tip, tilt and defocus of
#: a path are not separate parameters: on a mirror they are the cameras' common offset and the
#: reflector's axial position (the profile keeps them there).
STATIC_MODES = tuple(range(5, 16))


@dataclass(frozen=True)
class RigParameter:
    """One scalar of a rig profile: its name, unit, and how far real rigs scatter around typical.

    Attributes
    ----------
    name
        E.g. ``"exc_registration.shift_x"``, ``"defocus_planes_rad[0]"``,
        ``"camera_shift_px[1].y"``, ``"exc_static_rad[Z7]"``, ``"beam_apodisation"``.
    unit
        ``"pupil radii"``, ``"degrees"``, ``"mm"``, ``"rad"``, ``"px"``, ``"1/pupil radius^2"``.
    spread
        One standard deviation of this parameter over rigs aligned in an afternoon (the prior a
        calibration starts from, and the range :func:`draw_rig` draws from), in ``unit``.
    step
        Finite-difference step of a fit, in ``unit``: about a tenth of what a calibration
        resolves (a forward difference's error moves the optimum a fit converges to).
    """

    name: str
    unit: str
    spread: float
    step: float


def _registration_parameters(half: str) -> list[RigParameter]:
    p = f"{half}_registration"
    return [
        RigParameter(f"{p}.shift_x", "pupil radii", 0.04, 1e-4),
        RigParameter(f"{p}.shift_y", "pupil radii", 0.04, 1e-4),
        RigParameter(f"{p}.scale", "", 0.02, 1e-4),
        RigParameter(f"{p}.rotation_deg", "degrees", 1.5, 5e-3),
    ]


def parameter_names(profile: RigProfile | None = None,
                    static_modes: tuple[int, ...] = STATIC_MODES, *,
                    static: str = "paths") -> list[RigParameter]:
    """The scalar parameters of a profile, with units and spreads.

    Registrations of both halves (8), the excitation SLM's distance from the conjugate plane,
    the beam's apodisation (``1 / w^2``, 0 for a flat top), each camera plane's defocus and
    lateral offset (3 per plane), and static aberrations over ``static_modes`` (radians):
    with ``static="paths"`` each path's own (``exc_static_rad[Zj]``, ``det_static_rad[Zj]``);
    with ``static="return"`` only what a mirror's return light carries,
    ``return_static_rad[Zj] = (-1)^m exc + det`` (the excitation's part alone is invisible on
    a mirror at a conjugate SLM: a calibration fits this one). ``profile`` sets the number of
    camera planes (default 3).
    """
    if static not in ("paths", "return"):
        raise ValueError(f"static must be 'paths' or 'return', got {static!r}")
    planes = 3 if profile is None else profile.params.n_planes
    out = _registration_parameters("exc") + _registration_parameters("det")
    out += [
        RigParameter("exc_slm_offset_mm", "mm", 20.0, 0.5),
        RigParameter("beam_apodisation", "1/pupil radius^2", 0.4, 1e-4),
    ]
    out += [RigParameter(f"defocus_planes_rad[{k}]", "rad", 0.15, 1e-4) for k in range(planes)]
    for k in range(planes):
        out += [RigParameter(f"camera_shift_px[{k}].x", "px", 2.0, 1e-3),
                RigParameter(f"camera_shift_px[{k}].y", "px", 2.0, 1e-3)]
    for path in ("exc", "det") if static == "paths" else ("return",):
        spread = 0.15 if static == "paths" else 0.2
        out += [RigParameter(f"{path}_static_rad[Z{j}]", "rad", spread, 1e-4)
                for j in static_modes]
    return out


#: The documented ranges of random rigs (name -> one standard deviation around typical).
RIG_RANGES: dict[str, float] = {p.name: p.spread for p in parameter_names()}


@dataclass(frozen=True)
class RigProfile:
    """Every instrument parameter of one rig (see the module notes).

    Attributes
    ----------
    params
        Optics, camera sampling, camera planes (defocus in radians of ``Z_4``) and their
        lateral offsets (camera pixels).
    imperfections
        Registrations, the off-conjugate excitation SLM (mm), the beam, the static
        aberrations (radians).
    camera
        Noise model of the cameras (photons per count, read noise).
    name
        Which rig (free text).
    sigma
        One standard deviation of each fitted parameter (:func:`parameter_names`' names, in
        their units); empty for a profile nobody fitted.
    unidentified
        Parameters a calibration could not pin down (their value is the starting one).
    fit
        What the calibration that wrote the profile measured (plain data: frames, reduced
        chi-square on fitted and held-out patterns, date); empty otherwise. Its
        ``"two_photon_curvature"`` entry, where a calibration with a two-photon detector wrote
        one, is the rig's measured curvature of the two-photon signal per mode
        (:attr:`two_photon_curvature`).
    """

    params: OpticalParams = field(default_factory=OpticalParams)
    imperfections: Imperfections = field(default_factory=Imperfections.typical)
    camera: CameraModel = field(default_factory=CameraModel)
    name: str = ""
    sigma: dict[str, float] = field(default_factory=dict)
    unidentified: tuple[str, ...] = ()
    fit: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def typical(cls, params: OpticalParams | None = None) -> RigProfile:
        """The simulator's rig (what the shipped networks were trained on)."""
        return cls(params=params if params is not None else OpticalParams(),
                   imperfections=Imperfections.typical(), name="typical")

    # ------------------------------------------------------------------ named scalars
    def value(self, name: str) -> float:
        """The value of one named scalar parameter (see :func:`parameter_names`)."""
        imp, p = self.imperfections, self.params
        half, _, attr = name.partition(".")
        if half in ("exc_registration", "det_registration") and attr:
            return float(getattr(getattr(imp, half), attr))
        if name == "exc_slm_offset_mm":
            return float(imp.exc_slm_offset_mm)
        if name == "beam_apodisation":
            return 0.0 if imp.beam_waist is None else 1.0 / imp.beam_waist**2
        path, index = _indexed(name)
        if path == "defocus_planes_rad":
            return float(p.defocus_planes_rad[int(index)])
        if path == "camera_shift_px":
            k, axis = index
            return float(p.camera_shift_px(int(k))["xy".index(axis)])
        if path in ("exc_static_rad", "det_static_rad"):
            c = getattr(imp, path)
            j = int(index)
            return float(c[j - 1]) if j <= len(c) else 0.0
        if path == "return_static_rad":
            j = int(index)
            return (parity(j) * self.value(f"exc_static_rad[Z{j}]")
                    + self.value(f"det_static_rad[Z{j}]"))
        raise ValueError(f"unknown rig parameter {name!r}; see napari_reflao.optics."
                         "profile.parameter_names()")

    def values(self, names: list[str]) -> np.ndarray:
        """The values of named parameters, in order (each in its unit)."""
        return np.array([self.value(n) for n in names], dtype=float)

    def with_values(self, values: dict[str, float]) -> RigProfile:
        """A copy with some named scalar parameters changed (validated again)."""
        imp, p = self.imperfections, self.params
        regs = {"exc_registration": imp.exc_registration, "det_registration": imp.det_registration}
        changes: dict[str, Any] = {}
        planes = list(p.defocus_planes_rad)
        shifts = [list(p.camera_shift_px(k)) for k in range(p.n_planes)]
        static = {"exc_static_rad": list(imp.exc_static_rad),
                  "det_static_rad": list(imp.det_static_rad)}
        for name, v in values.items():
            v = float(v)
            half, _, attr = name.partition(".")
            if half in regs and attr:
                regs[half] = replace(regs[half], **{attr: v})
                continue
            if name == "exc_slm_offset_mm":
                changes["exc_slm_offset_mm"] = v
                continue
            if name == "beam_apodisation":
                if v < 0:
                    raise ValueError(f"beam_apodisation must be >= 0 (0: a flat beam), got {v}")
                changes["beam_waist"] = None if v == 0 else 1.0 / math.sqrt(v)
                continue
            path, index = _indexed(name)
            if path == "defocus_planes_rad":
                planes[int(index)] = v
            elif path == "camera_shift_px":
                k, axis = index
                shifts[int(k)]["xy".index(axis)] = v
            elif path in static or path == "return_static_rad":
                j = int(index)
                if path == "return_static_rad":  # the camera arm takes what exc does not
                    e = static["exc_static_rad"]
                    v = v - parity(j) * (e[j - 1] if j <= len(e) else 0.0)
                    path = "det_static_rad"
                c = static[path]
                c.extend([0.0] * (j - len(c)))
                c[j - 1] = v
            else:
                raise ValueError(f"unknown rig parameter {name!r}")
        new_imp = replace(imp, **regs, **changes,
                          exc_static_rad=tuple(static["exc_static_rad"]),
                          det_static_rad=tuple(static["det_static_rad"]))
        new_params = replace(p, defocus_planes_rad=tuple(planes),
                             camera_shifts_px=tuple((x, y) for x, y in shifts))
        return replace(self, params=new_params, imperfections=new_imp)

    # ------------------------------------------------------------------ the system correction
    @property
    def excitation_modes(self) -> tuple[int, ...]:
        """The Noll indices of the excitation's own aberration this profile holds.

        What the two-photon search measured (``fit["excitation"]["modes"]``) when it did,
        otherwise every nonzero mode of ``exc_static_rad`` from Z2 on; ``()`` for none.
        """
        rec = self.fit.get("excitation")
        if isinstance(rec, dict) and rec.get("modes"):
            return tuple(int(j) for j in rec["modes"])
        e = self.imperfections.exc_static_rad
        return tuple(j for j, v in enumerate(e, start=1) if j > 1 and v != 0.0)

    def excitation_map(self, modes: tuple[int, ...] | None = None) -> np.ndarray:
        """``K_MM``: the excitation half's pupil-to-pattern matrix over ``modes`` (``(M, M)``).

        :func:`~napari_reflao.optics.zernike.pupil_to_slm_matrix` over ``modes`` (default
        :attr:`excitation_modes`) for this profile's excitation registration: the pattern
        ``c_M = K_MM a_M`` (radians), holding only those modes, that comes closest to the
        pupil phase ``a_M`` (piston, tip and tilt free). The excitation's aberration lives in
        the pupil's frame (``exc_static_rad``, where the physics holds it); what the SLM shows
        of it and what a search over those modes finds are patterns, drawn through this matrix
        both ways.
        """
        from napari_reflao.optics.zernike import pupil_to_slm_matrix

        m = self.excitation_modes if modes is None else tuple(int(j) for j in modes)
        if not m:
            return np.zeros((0, 0))
        return pupil_to_slm_matrix(self.imperfections.exc_registration, 0, modes=m)

    @property
    def system_correction_rad(self) -> np.ndarray:
        """What the excitation half shows beneath every pattern on this rig: ``(J,)`` radians.

        The SLM pattern that cancels the excitation beam's own static aberration over
        :attr:`excitation_modes`: ``c_M = -K_MM a_M``, ``a = exc_static_rad`` (the objective
        pupil's frame) drawn through the excitation half's registration
        (:meth:`excitation_map`; Noll ``Z_1 .. Z_J``). For a calibrated profile it is the
        pattern the two-photon search found, to rounding. Zeros for a profile that has none,
        e.g. one fitted on a mirror alone, which cannot see it.
        :meth:`napari_reflao.acquisition.Microscope.use_rig` shows it.
        """
        e = np.asarray(self.imperfections.exc_static_rad, dtype=float)
        modes = self.excitation_modes
        out = np.zeros(max(e.size, max(modes, default=0)))
        if modes:
            idx = np.asarray(modes) - 1
            out[idx] = -(self.excitation_map(modes) @ np.pad(e, (0, out.size - e.size))[idx])
        return out

    def with_excitation_pattern(self, pattern_rad: np.ndarray, sigma_rad: np.ndarray | None = None,
                                *, modes: tuple[int, ...],
                                record: dict[str, Any] | None = None) -> RigProfile:
        """A copy whose excitation aberration is the one ``pattern_rad`` cancels on the SLM.

        Parameters
        ----------
        pattern_rad
            The excitation pattern that cancels the beam's own aberration, ``(J,)`` radians
            (Noll ``Z_1 .. Z_J``): what a two-photon search over ``modes`` found, the system
            correction shown beneath it included.
        sigma_rad
            The one-sigma uncertainty of the aberration, ``(J,)`` radians, in the pupil's
            frame.
        modes
            The Noll indices measured.
        record
            What the measurement did (``fit["excitation"]``); its ``pattern_rad`` is set here.

        The aberration recorded is ``a_M = -K_MM^-1 c_M`` (:meth:`excitation_map` of this
        profile's registration), so :attr:`system_correction_rad` gives back ``c_M``; what a
        mirror sees is kept the same (:meth:`with_excitation_static`).
        """
        c = np.asarray(pattern_rad, dtype=float)
        m = tuple(sorted({int(j) for j in modes}))
        if c.ndim != 1 or not np.all(np.isfinite(c)) or (m and c.size < max(m)):
            raise ValueError(f"pattern_rad must be a finite (J,) vector of radians covering "
                             f"Z{max(m, default=1)}, got shape {c.shape}")
        idx = np.asarray(m, dtype=int) - 1
        a = np.zeros(c.size)
        if m:
            a[idx] = -np.linalg.solve(self.excitation_map(m), c[idx])
        rec = None
        if record is not None:
            rec = dict(record, modes=list(m), frame="pupil",
                       pattern_rad=[float(c[i]) for i in idx],
                       exc_static_rad=[float(a[i]) for i in idx])
            if sigma_rad is not None:
                rec["sigma_rad"] = [float(np.asarray(sigma_rad, dtype=float)[i]) for i in idx]
            rec["rms_rad"] = float(np.sqrt(np.sum(a[idx] ** 2)))
        return self.with_excitation_static(a, sigma_rad, modes=m, record=rec)

    def pattern_sigma_to_pupil(self, sigma_rad: np.ndarray, modes: tuple[int, ...]) -> np.ndarray:
        """One-sigma uncertainties of a pattern's ``modes`` (``(J,)`` radians) in the pupil's frame.

        Independent errors ``sigma_c`` of the pattern's coefficients become
        ``sqrt(diag(K^-1 diag(sigma_c^2) K^-T))`` of the aberration (:meth:`excitation_map`);
        NaN elsewhere.
        """
        sg = np.asarray(sigma_rad, dtype=float)
        m = tuple(sorted({int(j) for j in modes}))
        out = np.full(sg.size, np.nan)
        if not m:
            return out
        idx = np.asarray(m) - 1
        k_inv = np.linalg.inv(self.excitation_map(m))
        out[idx] = np.sqrt(np.diag(k_inv @ np.diag(sg[idx] ** 2) @ k_inv.T))
        return out

    def as_corrected(self) -> RigProfile:
        """The rig as patterns see it while its system correction is shown.

        The excitation's static aberration is cancelled at the SLM by
        :attr:`system_correction_rad`, so a model of what a pattern does (the refinement,
        training data for this rig) sees none; everything else (the camera arm's static
        aberration, registrations, beam, planes) is unchanged.
        """
        imp = replace(self.imperfections, exc_static_rad=())
        return replace(self, imperfections=imp)

    def with_slm_windows(self, layout: Any) -> RigProfile:
        """A copy whose SLM halves end where ``layout``'s pixels do (an ``SLMLayout``).

        Beyond a half's pixel area the light meets no pattern
        (:attr:`Imperfections.exc_window`); a rig whose excitation beam overfills its half
        near an edge needs it in every model of what a pattern does (the calibration fit, the
        refinement). The windows follow the layout's geometry: re-calibrate after moving a
        half's centre.
        """
        imp = replace(self.imperfections, exc_window=layout.pupil_window("exc"),
                      det_window=layout.pupil_window("det"))
        return replace(self, imperfections=imp)

    def with_excitation_static(self, exc_rad: np.ndarray, sigma_rad: np.ndarray | None = None,
                               *, modes: tuple[int, ...] | None = None,
                               record: dict[str, Any] | None = None) -> RigProfile:
        """A copy whose excitation beam carries ``exc_rad``, what a mirror sees kept the same.

        Parameters
        ----------
        exc_rad
            The excitation's static aberration, ``(J,)`` radians (Noll ``Z_1 .. Z_J``), as a
            two-photon search measures it (the negative of the correction it finds).
        sigma_rad
            Its one-sigma uncertainty per mode, ``(J,)`` radians (recorded in :attr:`sigma`
            for ``modes``).
        modes
            The Noll indices measured (default: every nonzero entry of ``exc_rad``).
        record
            What the measurement did (frames, signal before / after), kept in
            ``fit["excitation"]``.

        Notes
        -----
        The return light of a mirror carries ``(-1)^m exc + det`` per mode; a calibration on a
        mirror fitted that sum into ``det_static_rad``. The camera arm's part becomes
        ``return - (-1)^m exc`` here, so the profile predicts the same mirror stacks.
        """
        e = np.asarray(exc_rad, dtype=float)
        if e.ndim != 1 or not np.all(np.isfinite(e)):
            raise ValueError(f"exc_rad must be a finite (J,) vector of radians, got shape "
                             f"{e.shape}")
        chosen = tuple(modes) if modes is not None else tuple(
            int(j) + 1 for j in np.flatnonzero(e))
        names = sorted({*chosen, *range(1, len(self.imperfections.exc_static_rad) + 1)})
        returned = {f"return_static_rad[Z{j}]": self.value(f"return_static_rad[Z{j}]")
                    for j in names}
        static = list(self.imperfections.exc_static_rad) + [0.0] * max(
            0, e.size - len(self.imperfections.exc_static_rad))
        for j in chosen:
            static[j - 1] = float(e[j - 1])
        out = replace(self, imperfections=replace(self.imperfections,
                                                  exc_static_rad=tuple(static)))
        out = out.with_values(returned)
        sigma = dict(self.sigma)
        if sigma_rad is not None:
            sg = np.asarray(sigma_rad, dtype=float)
            for j in chosen:
                sigma[f"exc_static_rad[Z{j}]"] = float(sg[j - 1])
        fit = dict(self.fit)
        if record is not None:
            fit["excitation"] = dict(record)
        unidentified = tuple(n for n in self.unidentified
                             if not any(n == f"exc_static_rad[Z{j}]" for j in chosen))
        return replace(out, sigma=sigma, fit=fit, unidentified=unidentified)

    # ------------------------------------------------------------------ the two-photon curvature
    @property
    def two_photon_curvature(self) -> dict[int, float] | None:
        """The rig's measured curvature ``k_j`` of ``log(two-photon signal)``, per rad^2.

        ``{noll: k_j}`` for the modes a calibration measured (``reflao calibrate rig`` with a
        two-photon detector and beads on the mirror,
        :func:`~napari_reflao.correction.calibrate_excitation`), at the rig's own optimum
        with its system correction shown; ``None`` where none was measured. The curvature
        searches use it instead of the simulator's typical values: a Gaussian beam on the SLM,
        a shifted or scaled half change them by 0.6-1.2x (docs/benchmarks.md).
        """
        rec = self.fit.get("two_photon_curvature")
        if rec is None:
            return None
        return {int(j): float(k) for j, k in zip(rec["modes"], rec["curvature_per_rad2"],
                                                 strict=True)}

    def with_two_photon_curvature(self, modes: tuple[int, ...], curvature_per_rad2: Any,
                                  *, bias_rad: float, frames: int) -> RigProfile:
        """A copy that records the measured two-photon curvature (see :attr:`two_photon_curvature`).

        Parameters
        ----------
        modes
            Noll indices measured (>= 2).
        curvature_per_rad2
            ``k_j`` of each, per rad^2 (finite, > 0: the signal has its maximum there).
        bias_rad
            The probes' bias (radians).
        frames
            Two-photon frames the measurement took.
        """
        rec = {"modes": [int(j) for j in modes],
               "curvature_per_rad2": [float(k) for k in np.asarray(curvature_per_rad2).ravel()],
               "bias_rad": float(bias_rad), "frames": int(frames)}
        _check_curvature_record(rec)
        return replace(self, fit={**self.fit, "two_photon_curvature": rec})

    # ------------------------------------------------------------------ files
    def to_plain(self) -> dict[str, Any]:
        """The profile as plain JSON data (the file's content)."""
        from dataclasses import asdict

        return to_plain({
            "format": PROFILE_FORMAT,
            "version": PROFILE_VERSION,
            "name": self.name,
            "params": optical_params_plain(self.params),
            "imperfections": self.imperfections.to_plain(),
            "camera": asdict(self.camera),
            "sigma": dict(self.sigma),
            "unidentified": list(self.unidentified),
            "fit": dict(self.fit),
        })

    @classmethod
    def from_plain(cls, data: Any, *, source: str = "rig profile") -> RigProfile:
        """A profile from plain data; ``ValueError`` naming ``source`` and the problem."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a rig profile is a JSON object, got "
                             f"{type(data).__name__}")
        if data.get("format") != PROFILE_FORMAT:
            raise ValueError(f"{source}: not a rig profile (format {data.get('format')!r}, "
                             f"expected {PROFILE_FORMAT!r}); write one with `reflao calibrate "
                             "rig` or `reflao rig typical`")
        version = data.get("version")
        if not isinstance(version, int) or isinstance(version, bool) or version > PROFILE_VERSION:
            raise ValueError(f"{source}: rig profile version {version!r} is not one this "
                             f"napari-reflao reads (<= {PROFILE_VERSION}); upgrade napari-reflao")
        known = {"format", "version", "name", "params", "imperfections", "camera", "sigma",
                 "unidentified", "fit"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{source}: unknown rig profile keys: {', '.join(unknown)}")
        try:
            d = from_plain(data)
            params = dict(d.get("params") or {})
            if "defocus_planes_rad" in params:
                params["defocus_planes_rad"] = tuple(params["defocus_planes_rad"])
            imp = dict(d.get("imperfections") or {})
            for k in ("exc_registration", "det_registration"):
                if k in imp:
                    imp[k] = Registration(**imp[k])
            sigma = {str(k): float(v) for k, v in dict(d.get("sigma") or {}).items()}
            name = d.get("name", "")
            if not isinstance(name, str):
                raise TypeError(f"name must be text, got {type(name).__name__}")
            out = cls(
                params=OpticalParams(**params),
                imperfections=Imperfections(**imp),
                camera=CameraModel(**dict(d.get("camera") or {})),
                name=name,
                sigma=sigma,
                unidentified=tuple(str(n) for n in d.get("unidentified") or ()),
                fit=_checked_fit(d.get("fit")),
            )
            return out._from_version(version)
        except (TypeError, ValueError, AttributeError, KeyError, np.linalg.LinAlgError) as e:
            raise ValueError(f"{source}: {e}") from None

    def _from_version(self, version: int) -> RigProfile:
        """The profile read from a file of ``version``, in the current version's meaning.

        Version 1 recorded a two-photon search's result as ``exc_static_rad = -pattern``, the
        SLM pattern's own frame (the physics holds it in the pupil's). Its pattern is kept --
        the SLM shows what it showed -- and the aberration is drawn back through the file's
        excitation registration (:meth:`with_excitation_pattern`), uncertainties with it.
        """
        rec = self.fit.get("excitation")
        if version >= 2 or not isinstance(rec, dict) or rec.get("frame") == "pupil":
            return self
        modes = self.excitation_modes
        e = np.asarray(self.imperfections.exc_static_rad, dtype=float)
        j = max(max(modes, default=1), e.size)
        pattern = np.zeros(j)
        pattern[: e.size] = -e
        names = [f"exc_static_rad[Z{m}]" for m in modes]
        sigma = None
        if all(n in self.sigma for n in names):
            sg = np.full(j, np.nan)
            for m, n in zip(modes, names, strict=True):
                sg[m - 1] = self.sigma[n]
            sigma = self.pattern_sigma_to_pupil(sg, modes)
        return self.with_excitation_pattern(pattern, sigma, modes=modes, record=rec)

    def save(self, path: str | Path) -> Path:
        """Write the profile as JSON, atomically (the old file kept until the new one is whole)."""
        import json

        return atomic_write_text(path, json.dumps(self.to_plain(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> RigProfile:
        """Read a profile file; ``ValueError`` for any bad content, ``OSError`` for no file."""
        path = Path(path)
        return cls.from_plain(read_json(path, what="rig profile", max_bytes=4 << 20),
                              source=f"rig profile {path}")

    def describe(self) -> dict[str, Any]:
        """Plain data of the instrument (``params``, ``imperfections``, ``camera``)."""
        d = self.to_plain()
        return {k: d[k] for k in ("name", "params", "imperfections", "camera")}


def _check_curvature_record(rec: Any) -> None:
    """Refuse a ``fit["two_photon_curvature"]`` record that is not modes with positive ``k_j``."""
    if not isinstance(rec, dict) or not {"modes", "curvature_per_rad2"} <= set(rec):
        raise ValueError("fit.two_photon_curvature must hold 'modes' and 'curvature_per_rad2'")
    modes, ks = list(rec["modes"]), list(rec["curvature_per_rad2"])
    if len(modes) != len(ks) or not modes:
        raise ValueError(f"fit.two_photon_curvature: {len(modes)} modes but {len(ks)} "
                         "curvatures")
    if any(isinstance(j, bool) or int(j) != j or j < 2 for j in modes):
        raise ValueError(f"fit.two_photon_curvature: modes must be Noll indices >= 2, got "
                         f"{modes}")
    bad = [int(j) for j, k in zip(modes, ks, strict=True)
           if not (isinstance(k, (int, float)) and math.isfinite(k) and k > 0)]
    if bad:
        raise ValueError(f"fit.two_photon_curvature: the curvature of modes {bad} is not a "
                         "finite number > 0 per rad^2; measure it again with `reflao calibrate "
                         "rig` (beads on the mirror, a two-photon detector)")


def _checked_fit(fit: Any) -> dict[str, Any]:
    """The ``fit`` record of a profile file, its two-photon curvature checked."""
    out = dict(fit or {})
    if "two_photon_curvature" in out:
        _check_curvature_record(out["two_photon_curvature"])
    return out


def _indexed(name: str) -> tuple[str, Any]:
    """Split a parameter name into its path and index.

    ``"a[3]"`` -> ``("a", "3")``, ``"a[Z5]"`` -> ``("a", "5")``, ``"a[1].x"`` ->
    ``("a", ("1", "x"))``.
    """
    if "[" not in name or "]" not in name:
        return name, None
    path, _, rest = name.partition("[")
    index, _, attr = rest.partition("]")
    index = index.lstrip("Z")
    if not index.isdigit():
        return name, None
    if attr.startswith("."):
        if attr[1:] not in ("x", "y"):
            return name, None
        return path, (index, attr[1:])
    return path, index


def draw_rig(rng: np.random.Generator | int, base: RigProfile | None = None, *,
             scale: float = 1.0, static_modes: tuple[int, ...] = STATIC_MODES) -> RigProfile:
    """A rig drawn at random around ``base`` (default typical), within the documented ranges.

    Each parameter of :func:`parameter_names` is ``base + scale * spread * N(0, 1)``, clipped
    to +/-2 spreads; the beam apodisation is ``|N|`` (a beam is never more than flat) and the
    excitation SLM's offset stays >= 0 mm. A rig "aligned in an afternoon" is ``scale=1``.
    """
    gen = np.random.default_rng(rng)
    base = base if base is not None else RigProfile.typical()
    values: dict[str, float] = {}
    for p in parameter_names(base, static_modes):
        z = float(np.clip(gen.standard_normal(), -2.0, 2.0))
        v = base.value(p.name) + scale * p.spread * z
        if p.name == "beam_apodisation":
            v = base.value(p.name) + abs(scale * p.spread * z)
        if p.name == "exc_slm_offset_mm":
            v = max(v, 0.0)
        values[p.name] = v
    return replace(base.with_values(values), name=f"drawn rig (seed {rng})"
                   if isinstance(rng, int) else "drawn rig", sigma={}, unidentified=(), fit={})


def profile_beside(config: str | Path) -> Path:
    """Where the profile of the rig that ``config`` (a ``.cfg``) describes is kept: beside it.

    ``mm_config/reflao_rig.cfg`` -> ``mm_config/reflao_rig.rig.json``.
    """
    config = Path(config)
    return config.with_name(f"{config.stem}.rig.json")
