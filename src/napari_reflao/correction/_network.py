"""Network correction: estimate aberrations from reflected focus stacks, correct, close the loop.

The network sees the *total* phase the light meets: the sample's aberration plus what the SLM
displays. With a correction ``c`` on the excitation half, a stack predicts ``p ~ s + c`` and the
next correction is ``c - p`` (the negated prediction, i.e. the conjugate phase, on top of what is
displayed). A closed loop repeats this until the predicted residual stops falling.

Two modes:

- ``"mirror"`` (Network 1 / 2): the excitation prediction is used directly.
- ``"guide_star"`` (Network 3): the network predicts the *detection* path; the excitation
  aberration follows from it through a mapping that depends on the reflector
  (:func:`excitation_from_detection`, ``docs/correction.md``):

  * ``"point"`` -- a point-like scatterer re-emits a spherical wave: the return ray at pupil
    position ``rho`` crosses the sample where the excitation ray at ``rho`` did, so the
    excitation aberration equals the detection aberration (no inversion, identity mapping).
  * ``"matrix"`` -- the paper's calibrated excitation<->detection correspondence matrix ``M``
    (``d = M e`` for excitation modulations seen on a mirror, ``M ~ diag((-1)^m)``): the
    excitation estimate is ``M^-1 d``. Right for an aberration of the excitation pass *only*
    seen through a mirror-like (inverting) reflector -- the calibration experiment itself.
  * ``"mirror"`` -- a mirror-like reflector (a mirror, or the focus on the surface of a
    silver-coated sphere) under a sample aberration ``s`` crossed twice: ``d = (-1)^m s + s``, so
    even modes arrive doubled and odd modes cancel; the excitation estimate is the even part of
    ``d`` halved, and odd modes are not observable (``benchmarks/guide_star_mapping.py``).

**Uncertainty.** A network with a variance head (``reflao train-uncertainty``) gives each
coefficient a calibrated standard deviation (:attr:`Estimate.exc_sigma_rad`,
:attr:`Estimate.det_sigma_rad`). The corrector leaves alone a mode whose sigma exceeds
``uncertainty_threshold`` times its estimate (default 1: the step is not known to be right
even in sign), as it leaves alone the modes outside ``modes``; ``None`` turns the gate off.

What the SLM shows is the microscope's record (:attr:`Microscope.exc_rad
<napari_reflao.acquisition.Microscope.exc_rad>`): a :class:`Corrector` reads it before every
update and keeps only its undo steps, so a display made elsewhere (a widget, a script) is the
state its next correction starts from.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.correction._estimate import (
    GUIDE_STAR_MAPPINGS,
    Estimate,
    LoopResult,
    Predictor,
    StackMicroscope,
    _check_gain,
    _check_offsets,
    _combined_sigma,
    _mapped_sigma,
    _rms,
    check_stack,
    excitation_from_detection,
)
from napari_reflao.correction._gate import (
    DEFAULT_BOUNDS,
    CorrectionBounds,
    check_correction,
    check_correspondence_matrix,
)
from napari_reflao.correction._registration import _slm_maps, recentred
from napari_reflao.slm import coefficient_vector

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from napari_reflao.correction._refine import Refiner

__all__ = [
    "GUIDE_STAR_MAPPINGS",
    "Corrector",
    "Estimate",
    "LoopResult",
    "Predictor",
    "StackMicroscope",
    "check_stack",
    "excitation_from_detection",
]


class Corrector:
    """Aberration correction on any microscope that can display SLM patterns and snap stacks.

    Parameters
    ----------
    microscope
        Has ``display(exc_rad, det_rad)``, ``snap_stack()`` and the record ``exc_rad`` /
        ``det_rad`` of what it shows (and ``snap_stacks(z_um)`` for multi-plane estimates),
        e.g. :class:`napari_reflao.acquisition.Microscope`: the corrector's state is that
        record, read before every update.
    predictor
        Stacks -> predictions; build one from a model file with :meth:`from_model`.
    mode
        ``"mirror"`` (use the excitation prediction) or ``"guide_star"`` (map the detection
        prediction to the excitation path with ``mapping``).
    mapping, matrix
        Guide-star mapping, see :func:`excitation_from_detection`.
    n_modes
        Length ``J`` of the coefficient vectors.
    outputs
        The predictor's outputs (``"exc"``, ``"det"``).
    modes
        Noll indices the excitation corrections change (``None``: all). In mirror mode a
        stack cannot see the odd-m modes (docs/sensing.md) and applying the network's guess
        of them adds error: pass :func:`~napari_reflao.correction.visible_modes` to leave
        them as the SLM shows them (what ``reflao correct`` does without a two-photon
        detector). The detection half, when corrected, gets every mode.
    uncertainty_threshold
        The uncertainty gate: a mode whose sigma exceeds ``uncertainty_threshold * |estimate|``
        is left as the SLM shows it (on each half by its own sigma; :meth:`gated_modes`).
        Default 1: an estimate smaller than its own sigma is not known even in sign (a guard
        for estimates that are not about the truth, e.g. the modes a mirror hides;
        docs/correction.md measures what it changes). ``None`` (or a network without a
        variance head) applies every mode.
    refine
        Refine each estimate by fitting the differentiable forward model to the stacks
        (:class:`~napari_reflao.correction.Refiner`, started from the network's estimate): a
        :class:`Refiner` (its optics must be the rig's), ``True`` for one with the default
        optics (:meth:`from_model` uses the model's), or ``False`` (the network alone). The
        fit sees the return phase: in guide-star mode the sample's return aberration, in
        mirror mode the combined ``(-1)^m s_exc + s_det``, whose change is shared between the
        two paths at least norm; modes whose fitted sigma exceeds ``refine_max_sigma_rad`` keep
        the network's estimate.
    refine_max_sigma_rad
        Largest Fisher sigma (radians) of a mode the refinement's value replaces the network's.
    refine_max_chi2
        A fit whose reduced chi-square stays above this (after its restarts) did not explain the
        stacks -- a wrong basin, or a sample the model cannot describe: the network's estimate
        is kept whole (the noise gives 1; :attr:`Estimate.refinement` still records the fit).
        Default 4: a layer 0.5 mm above a mirror is no pupil phase, and 2 rad RMS of it in one
        high-order mode leaves 2-3 at the truth itself (docs/benchmarks.md); the fits in wrong
        basins measured there ended at 9-85.
    bounds
        The gate before the SLM (:class:`~napari_reflao.correction.CorrectionBounds`: per mode,
        RMS, phase step per SLM pixel; default
        :data:`~napari_reflao.correction.DEFAULT_BOUNDS`): every correction :meth:`apply`
        would display is checked against it first, and one beyond it is refused
        (:class:`~napari_reflao.correction.ImplausibleCorrectionError`) with the SLM as it was.
        A ``matrix`` is checked for conditioning
        (:func:`~napari_reflao.correction.check_correspondence_matrix`).

    Attributes
    ----------
    last_applied
        The :class:`Estimate` whose correction the SLM shows: ``None`` before the first
        :meth:`apply` and after :meth:`reset`; :meth:`revert` puts the previous one back.
    slm_maps
        ``{"exc": K, "det": K}``: per half the ``(J, J)`` map from a pupil phase's
        coefficients to the SLM pattern that makes it through the rig's registration
        (:func:`~napari_reflao.optics.zernike.pupil_to_slm_matrix`; set by :meth:`from_model`
        from a rig profile, else in guide-star mode from the registrations the model records
        -- the rig it was trained for and the refinement models), used by :meth:`apply`;
        ``None``: the SLM's coordinates are taken for the pupil's.
    """

    def __init__(
        self,
        microscope: StackMicroscope,
        predictor: Predictor,
        *,
        mode: str = "mirror",
        mapping: str = "point",
        matrix: np.ndarray | None = None,
        n_modes: int = 28,
        outputs: Sequence[str] = ("exc", "det"),
        modes: Sequence[int] | None = None,
        uncertainty_threshold: float | None = 1.0,
        refine: bool | Refiner = False,
        refine_max_sigma_rad: float = 0.1,
        refine_max_chi2: float = 4.0,
        bounds: CorrectionBounds = DEFAULT_BOUNDS,
    ) -> None:
        if not isinstance(bounds, CorrectionBounds):
            raise ValueError(f"bounds must be a CorrectionBounds, got {type(bounds).__name__}")
        if uncertainty_threshold is not None and not (
            math.isfinite(uncertainty_threshold) and uncertainty_threshold >= 0
        ):
            raise ValueError(
                f"uncertainty_threshold must be a number >= 0 or None (off), got "
                f"{uncertainty_threshold!r}"
            )
        if mode not in ("mirror", "guide_star"):
            raise ValueError(f"mode must be 'mirror' or 'guide_star', got {mode!r}")
        if mode == "mirror" and "exc" not in outputs:
            raise ValueError(
                "this network predicts the detection path only (Network 3): use "
                "mode='guide_star', or a mirror network (network1/network2) for mirror mode"
            )
        if mode == "guide_star":
            if "det" not in outputs:
                raise ValueError("guide-star mode needs a network with a detection output")
            excitation_from_detection(np.zeros(n_modes), mapping, matrix)  # validate early
            if mapping == "matrix":
                matrix = check_correspondence_matrix(matrix)
        self.microscope = microscope
        self.predictor = predictor
        self.bounds = bounds
        self.mode = mode
        self.mapping = mapping
        self.matrix = matrix
        self.n_modes = n_modes
        self.modes = None if modes is None else tuple(int(j) for j in modes)
        self.uncertainty_threshold = (
            None if uncertainty_threshold is None else float(uncertainty_threshold)
        )
        if not (math.isfinite(refine_max_sigma_rad) and refine_max_sigma_rad > 0):
            raise ValueError(f"refine_max_sigma_rad must be a number > 0, got "
                             f"{refine_max_sigma_rad!r}")
        self.refine_max_sigma_rad = float(refine_max_sigma_rad)
        if not (math.isfinite(refine_max_chi2) and refine_max_chi2 >= 1):
            raise ValueError(f"refine_max_chi2 must be a number >= 1 (the noise gives 1), got "
                             f"{refine_max_chi2!r}")
        self.refine_max_chi2 = float(refine_max_chi2)
        self.refiner: Refiner | None = None
        if refine is True:
            from napari_reflao.correction._refine import Refiner

            self.refiner = Refiner(n_modes=n_modes)
        elif refine is not False:
            if getattr(refine, "n_modes", None) != n_modes:
                raise ValueError(
                    f"the refiner fits {getattr(refine, 'n_modes', None)} modes but the "
                    f"corrector has n_modes={n_modes}: build the Refiner with n_modes={n_modes}")
            self.refiner = refine
        self._kept_refiner = self.refiner  # what use_refinement(True) puts back
        # per half ("exc", "det"): the (J, J) map from pupil to SLM coefficients of the rig's
        # registration (from_model with a rig profile); None: the SLM's coordinates are taken
        # for the pupil's
        self.slm_maps: dict[str, np.ndarray] | None = None
        self._acquired: tuple[np.ndarray, list[float] | None] | None = None
        # (exc, det, last_applied) before each step: revert() puts all three back
        self._undo: list[tuple[np.ndarray, np.ndarray, Estimate | None]] = []
        self.last_applied: Estimate | None = None  # the estimate whose correction is displayed

    @property
    def exc_rad(self) -> np.ndarray:
        """What the excitation half shows: the microscope's record (radians, a copy).

        At least ``n_modes`` long (zero-padded); modes beyond ``J`` the SLM shows are kept, and
        corrections are added on top of them.
        """
        return self._shown(self.microscope.exc_rad, "exc_rad")

    @property
    def det_rad(self) -> np.ndarray:
        """What the detection half shows (see :attr:`exc_rad`)."""
        return self._shown(self.microscope.det_rad, "det_rad")

    def _shown(self, record: Any, name: str) -> np.ndarray:
        c = np.asarray(record, dtype=float)
        return coefficient_vector(c, max(c.size, self.n_modes), name)

    @classmethod
    def from_model(
        cls, microscope: StackMicroscope, model: str = "network2", *, register: bool = True,
        **kwargs: Any
    ) -> Corrector:
        """A corrector with a model file or shipped model name (``network2``, ``network3``).

        ``rig=`` a calibrated :class:`~napari_reflao.optics.RigProfile` makes the refinement
        model that rig (:func:`~napari_reflao.correction.refiner_for`) and the microscope
        show its system correction beneath every pattern from now on
        (``microscope.use_rig(rig)``: the negative of the excitation's measured static
        aberration, :func:`~napari_reflao.correction.calibrate_excitation`), so the refinement
        models the rig as its patterns see it (:meth:`RigProfile.as_corrected
        <napari_reflao.optics.RigProfile.as_corrected>`). With ``register`` (default) every
        correction it displays is drawn through the registration of each half
        (:func:`~napari_reflao.optics.zernike.pupil_to_slm_matrix`, :attr:`slm_maps`): the
        profile's; without one, in guide-star mode, the registrations recorded in the model
        (the rig it was trained for, which the refinement models too). The estimate's sample
        phase is in the pupil's coordinates (the networks' labels and the refinement's
        unknown are), the pattern in the SLM's; shown as it is, a pattern misses the
        aberration it cancels by the half's shift and rotation -- on the typical rig (2-3 % of
        the pupil radius, half a degree) a guide star's refined estimate at 2.5 rad RMS then
        gave 0.79 of the two-photon signal instead of 0.91 (docs/design-notes.md). A mirror
        without a profile shows its shots in the SLM's coordinates: they apply the even modes
        only, and there the map gained nothing (measured, docs/design-notes.md). With a
        profile the network also reads each plane re-centred on its camera's measured offset
        (:func:`recentred`; the refinement models the stacks as taken). ``register=False``:
        the SLM's coordinates are taken for the pupil's. The other keywords go to
        :class:`Corrector`.

        Raises
        ------
        ValueError
            For a ``rig`` with an excitation static aberration and a microscope that cannot
            show a system correction (no ``use_rig``).
        """
        from napari_reflao.network import load_model, predict, resolve_model_path
        from napari_reflao.optics.parameters import optics_from_plain

        net, spec = load_model(resolve_model_path(model))
        outputs = tuple(k for k in ("exc", "det") if k in spec.outputs)
        rig = kwargs.pop("rig", None)  # a calibrated RigProfile: what the refinement models
        offsets = None
        if rig is not None and register:  # the network was trained on planes centred on axis
            offsets = [rig.params.camera_shift_px(k) for k in range(rig.params.n_planes)]

        def predictor(stacks: np.ndarray) -> dict[str, np.ndarray | None]:
            seen = stacks if offsets is None else recentred(stacks, offsets)
            return predict(net, spec, seen)

        kwargs.setdefault("n_modes", spec.n_modes)
        if rig is not None:
            if hasattr(microscope, "use_rig"):
                microscope.use_rig(rig)  # the rig's own excitation aberration cancelled
            elif np.any(rig.system_correction_rad):
                raise ValueError(
                    "the rig profile holds an excitation static aberration, but this microscope "
                    "cannot show its system correction (no use_rig): use napari_reflao."
                    "acquisition.Microscope, or a profile without it")
            rig = rig.as_corrected()
        if kwargs.get("refine") is True:
            from napari_reflao.correction._refine import refiner_for

            kwargs["refine"] = refiner_for(spec.optical_params, int(kwargs["n_modes"]), rig=rig)
        if "mode" not in kwargs:
            kwargs["mode"] = "mirror" if "exc" in outputs else "guide_star"
        maps = None
        if register and rig is not None:
            maps = _slm_maps(rig.imperfections, int(kwargs["n_modes"]))
        elif register and kwargs["mode"] == "guide_star":
            # the rig the model was trained for (and the refinement models); a mirror's
            # even-only shots gained nothing from it on the typical rig (docs/design-notes.md)
            maps = _slm_maps(optics_from_plain(spec.optical_params).get("imperfections"),
                             int(kwargs["n_modes"]))
        corr = cls(microscope, predictor, outputs=outputs, **kwargs)
        corr.spec = spec  # type: ignore[attr-defined]
        corr.rig = rig  # type: ignore[attr-defined]
        corr.slm_maps = maps
        return corr

    def use_refinement(self, on: bool = True) -> None:
        """Turn refinement on or off (the ``refine`` setting; undo steps are kept).

        On: the :attr:`refiner` given before, else one with the model's instrument
        (:func:`~napari_reflao.correction.refiner_for` of ``spec.optical_params`` after
        :meth:`from_model`; the default optics otherwise), built once and kept.
        """
        if self.refiner is not None:
            self._kept_refiner = self.refiner
        if not on:
            self.refiner = None
            return
        if self._kept_refiner is None:
            from napari_reflao.correction._refine import Refiner, refiner_for

            spec = getattr(self, "spec", None)
            self._kept_refiner = (Refiner(n_modes=self.n_modes) if spec is None
                                  else refiner_for(spec.optical_params, self.n_modes,
                                                   rig=getattr(self, "rig", None)))
        self.refiner = self._kept_refiner

    def diversity_fitter(self, frame_shape: Sequence[int]) -> Any:
        """The :class:`~napari_reflao.correction.DiversityFitter` of this corrector's rig.

        For two-photon frames of ``frame_shape`` (pixels, ``(2N, 2N)`` at ``lambda / 4 NA``):
        the rig profile's optics (:meth:`from_model` with ``rig=``) or the model's recorded
        instrument, built once per shape and kept.
        """
        from napari_reflao.correction._diversity import diversity_fitter_for

        key = tuple(int(v) for v in frame_shape)
        cache = self.__dict__.setdefault("_diversity_fitters", {})
        if key not in cache:
            spec = getattr(self, "spec", None)
            cache[key] = diversity_fitter_for(
                None if spec is None else spec.optical_params, self.n_modes, key,
                rig=getattr(self, "rig", None))
        return cache[key]

    # ------------------------------------------------------------------ estimate
    def acquire(self, z_offsets_um: Sequence[float] | None = None) -> np.ndarray:
        """Snap one stack ``(1, P, M, M)`` or one per axial offset ``(K, P, M, M)``.

        The offsets (micrometres) are remembered with the stacks: :meth:`estimate` of the
        array returned here knows where each stack was taken (what refinement needs).
        """
        z_offsets_um = _check_offsets(z_offsets_um)
        if z_offsets_um is None:
            out = np.asarray(self.microscope.snap_stack())[None]
            self._acquired = (out, None)
            return out
        snap_stacks = getattr(self.microscope, "snap_stacks", None)
        if snap_stacks is None:
            raise ValueError("this microscope cannot snap stacks at several z positions")
        out = np.asarray(snap_stacks(list(z_offsets_um)))
        self._acquired = (out, [float(z) for z in z_offsets_um])
        return out

    def estimate(
        self, stacks: np.ndarray, z_offsets_um: Sequence[float] | None = None
    ) -> Estimate:
        """Average the predictions of ``stacks`` ``(K, P, M, M)`` (the paper averages 3-5 planes).

        With refinement on, the forward model is then fitted to the stacks, started from that
        average (:attr:`refiner`). ``z_offsets_um``: the reflector's axial offset of each stack
        (micrometres); default the offsets :meth:`acquire` took these stacks at, else 0.

        Raises ``ValueError`` for an empty or saturated stack (nothing is displayed).
        """
        s = np.asarray(stacks)
        if z_offsets_um is None and self._acquired is not None and stacks is self._acquired[0]:
            z_offsets_um = self._acquired[1]
        if s.ndim == 3:
            s = s[None]
        for k, stack in enumerate(s):
            problems = check_stack(stack)
            if problems:
                raise ValueError(f"stack {k}: " + "; ".join(problems))
        pred = self.predictor(s)
        exc = pred.get("exc")
        det = pred.get("det")
        det_mean = None if det is None else np.asarray(det, dtype=float).mean(axis=0)
        det_sigma = None if det is None else _combined_sigma(pred.get("det_sigma"))
        exc_sigma = None
        if self.mode == "mirror":
            assert exc is not None
            exc_mean = np.asarray(exc, dtype=float).mean(axis=0)
            exc_sigma = _combined_sigma(pred.get("exc_sigma"))
        else:
            assert det_mean is not None
            # the detection prediction includes what the detection half displays; the sample's
            # share is what maps onto the excitation path
            n = det_mean.size
            exc_mean = excitation_from_detection(
                det_mean - coefficient_vector(self.det_rad, n), self.mapping, self.matrix
            ) + coefficient_vector(self.exc_rad, n)
            if det_sigma is not None:  # what the SLM shows is known exactly
                exc_sigma = _mapped_sigma(det_sigma, self.mapping, self.matrix)
        exc_mean = np.asarray(exc_mean, dtype=float).copy()
        exc_mean[0] = 0.0
        per_stack = {"exc": exc, "det": det}
        for key in ("exc_sigma", "det_sigma"):
            if pred.get(key) is not None:
                per_stack[key] = pred[key]
        for sig in (exc_sigma, det_sigma):
            if sig is not None:
                sig[0] = 0.0
        est = Estimate(exc_mean, det_mean, per_stack, exc_sigma, det_sigma)
        if self.refiner is not None:
            est = self._refined(est, s, z_offsets_um)
        return est

    def _refined(
        self, est: Estimate, stacks: np.ndarray, z_offsets_um: Sequence[float] | None
    ) -> Estimate:
        """``est`` with the modes a fit of the forward model to ``stacks`` saw replaced.

        The fit's unknown is the return phase ``r`` beyond what the SLM shows. Guide-star
        mode: ``r`` is the sample's return aberration (the network's detection estimate minus
        the displayed detection pattern), mapped to the excitation as the network's is. Mirror
        mode: ``r = P s_exc + s_det`` (``P = diag((-1)^m)``); the fit's change ``delta`` of
        ``r`` is shared at least norm, ``s_exc += P delta / 2``, ``s_det += delta / 2``.
        """
        from napari_reflao.optics.zernike import parity_vector

        assert self.refiner is not None
        n = self.n_modes
        exc_shown = coefficient_vector(self.exc_rad, n)
        det_shown = coefficient_vector(self.det_rad, n)
        par = parity_vector(n)
        if self.mode == "guide_star":
            assert est.det_rad is not None
            start = est.det_rad - det_shown
            reflector = "point" if self.mapping == "point" else "mirror"
        else:
            s_exc = est.exc_rad - exc_shown
            s_det = (np.zeros(n) if est.det_rad is None
                     else coefficient_vector(est.det_rad, n) - det_shown)
            start = par * s_exc + s_det
            reflector = "mirror"
        fit = self.refiner.refine(stacks, start, reflector=reflector, exc_slm_rad=exc_shown,
                                  det_slm_rad=det_shown, z_offsets_um=z_offsets_um)
        seen = np.zeros(n, dtype=bool)
        if fit.reduced_chi2 <= self.refine_max_chi2:  # else the fit did not explain the stacks
            seen[[j - 1 for j in fit.seen_modes(self.refine_max_sigma_rad)]] = True
        delta = np.where(seen, fit.return_rad - start, 0.0)
        exc_sigma = None if est.exc_sigma_rad is None else est.exc_sigma_rad.copy()
        det_sigma = None if est.det_sigma_rad is None else est.det_sigma_rad.copy()
        if self.mode == "guide_star":
            r = start + delta
            det = r + det_shown
            exc = excitation_from_detection(r, self.mapping, self.matrix) + exc_shown
            if det_sigma is not None:
                det_sigma = np.where(seen, fit.sigma_rad, det_sigma)
                exc_sigma = _mapped_sigma(det_sigma, self.mapping, self.matrix)
        else:
            exc = est.exc_rad + par * delta / 2.0
            det = None if est.det_rad is None else coefficient_vector(est.det_rad, n) + delta / 2
            # the even modes of a twice-crossed sample arrive doubled: each path's share is
            # known to half the fit's sigma; the odd split stays as uncertain as the network
            even = seen & (par > 0)
            if exc_sigma is not None:
                exc_sigma = np.where(even, fit.sigma_rad / 2.0, exc_sigma)
            if det_sigma is not None:
                det_sigma = np.where(even, fit.sigma_rad / 2.0, det_sigma)
        exc = np.asarray(exc, dtype=float)
        exc[0] = 0.0
        for sig in (exc_sigma, det_sigma):
            if sig is not None:
                sig[0] = 0.0
        return Estimate(exc, det, est.per_stack, exc_sigma, det_sigma, refinement=fit,
                        network_exc_rad=est.exc_rad)

    # ------------------------------------------------------------------ correct
    def apply(
        self, estimate: Estimate, *, detection: bool = False, gain: float = 1.0
    ) -> np.ndarray:
        """Display the correction for ``estimate`` on top of what is displayed; return it.

        The excitation half gets ``current - gain * estimate.exc_rad`` (the estimate already
        contains the current correction) in the modes :attr:`modes` names (all by default),
        except those the uncertainty gate leaves alone (:meth:`gated_modes`) and, for an
        estimate masked by :func:`~napari_reflao.correction.mask_estimate`, those outside its
        :attr:`~napari_reflao.correction.Estimate.exc_modes`; with
        ``detection=True`` the detection half is corrected likewise (gated by its own sigma).
        The previous state is kept for :meth:`revert`.

        Before anything is displayed the new pattern of both halves goes through the gate
        (:func:`~napari_reflao.correction.check_correction` with :attr:`bounds`, the SLM's
        layout, and the sigmas the uncertainty gate uses): an implausible correction raises
        :class:`~napari_reflao.correction.ImplausibleCorrectionError` and the SLM keeps what it
        showed.
        """
        _check_gain(gain)
        exc, det = self.exc_rad, self.det_rad
        n = max(exc.size, det.size)
        exc, det = coefficient_vector(exc, n, "exc_rad"), coefficient_vector(det, n, "det_rad")
        gated = self.gated_modes(estimate)
        maps = self.slm_maps or {}
        step_exc = self._applied(coefficient_vector(estimate.exc_rad, n, "estimate.exc_rad"))
        step_exc = self._through(maps.get("exc"), step_exc, self._applied(exc),
                                 self._kept_off(estimate, gated["exc"], n))
        new_exc = exc - gain * step_exc
        new_det = det.copy()
        if detection:
            if estimate.det_rad is None:
                raise ValueError("this network has no detection output to correct with")
            step_det = coefficient_vector(estimate.det_rad, n, "estimate.det_rad")
            step_det = self._through(maps.get("det"), step_det, det.copy(), gated["det"],
                                     modes=False)
            new_det = det - gain * step_det
        gate_on = self.uncertainty_threshold is not None
        check_correction(
            new_exc, new_det if detection else None, bounds=self.bounds,
            layout=getattr(self.microscope, "layout", None),
            exc_sigma_rad=estimate.exc_sigma_rad if gate_on else None,
            det_sigma_rad=estimate.det_sigma_rad if gate_on and detection else None,
            cause=self._likely_cause())
        self.microscope.display(new_exc, new_det)  # raises before the record changes if refused
        self._undo.append((exc, det, self.last_applied))
        self.last_applied = estimate
        return new_exc

    def _through(self, k: np.ndarray | None, step: np.ndarray, shown: np.ndarray,
                 gated: Sequence[int], *, modes: bool = True) -> np.ndarray:
        """The step of one half, its sample part drawn through the half's registration.

        ``step`` is the estimate (``shown + s``: the sample's phase ``s`` in pupil
        coordinates on top of what the half shows) with the left-alone modes zeroed. Without a
        map the step is ``step`` itself (the SLM's coordinates taken for the pupil's); with
        ``k`` (:func:`~napari_reflao.optics.zernike.pupil_to_slm_matrix`) it is
        ``shown + k s``, so that the new pattern ``shown - step = -k s`` cancels ``s`` on the
        pupil. ``modes``: :attr:`modes` masks this half (the excitation's).
        """
        idx = [j - 1 for j in gated if j <= step.size]
        step = step.copy()
        step[idx] = 0.0
        if k is None:
            return step
        base = shown.copy()
        base[idx] = 0.0
        if modes:
            base = self._applied(base)
        sample = step - base
        m = min(k.shape[0], sample.size)
        moved = sample.copy()
        moved[:m] = k[:m, :m] @ sample[:m]
        out = self._applied(base + moved) if modes else base + moved
        out[idx] = 0.0
        return out

    def _likely_cause(self) -> str:
        """What most likely made an estimate implausible, for the gate's message."""
        if self.mode == "guide_star" and self.mapping == "matrix":
            return ("a near-singular correspondence matrix (its inverse maps the estimate) or a "
                    "broken model output layer: check the matrix (reflao calibrate matrix) and "
                    "the model")
        return ("a broken model output layer (a model file that is not a trained network), or "
                "a stack far outside the network's training data: check the model "
                "(reflao evaluate) and the stacks")

    def gated_modes(self, estimate: Estimate) -> dict[str, tuple[int, ...]]:
        """Noll indices (Z2..ZJ) the uncertainty gate leaves alone, per half.

        A mode ``j`` is left alone when ``sigma_j > uncertainty_threshold * |estimate_j|``;
        none when the gate is off (``uncertainty_threshold=None``) or the estimate carries no
        sigma. On the excitation half only the modes :meth:`apply` would change count (those
        of :attr:`modes`; the others are left alone anyway, :meth:`left_alone`).
        ``{"exc": (...), "det": (...)}``.
        """
        out: dict[str, tuple[int, ...]] = {"exc": (), "det": ()}
        if self.uncertainty_threshold is None:
            return out
        for name, value, sigma in (("exc", estimate.exc_rad, estimate.exc_sigma_rad),
                                   ("det", estimate.det_rad, estimate.det_sigma_rad)):
            if value is None or sigma is None:
                continue
            v, s = np.asarray(value, dtype=float), np.asarray(sigma, dtype=float)
            k = min(v.size, s.size)
            bad = s[1:k] > self.uncertainty_threshold * np.abs(v[1:k])
            gated = (int(j) + 2 for j in np.flatnonzero(bad))
            out[name] = tuple(j for j in gated
                              if name == "det" or self.modes is None or j in self.modes)
        return out

    def left_alone(self, estimate: Estimate) -> tuple[int, ...]:
        """Excitation modes (Z2..ZJ) :meth:`apply` leaves as the SLM shows them.

        Those outside :attr:`modes` (what a stack cannot see), those the uncertainty gate
        leaves alone (:meth:`gated_modes`) and, for a masked estimate, those outside its
        :attr:`~napari_reflao.correction.Estimate.exc_modes`, in Noll order.
        """
        n = np.asarray(estimate.exc_rad).size
        outside = set() if self.modes is None else set(range(2, n + 1)) - set(self.modes)
        kept_off = self._kept_off(estimate, self.gated_modes(estimate)["exc"], n)
        return tuple(sorted(outside | set(kept_off)))

    @staticmethod
    def _kept_off(estimate: Estimate, gated: Sequence[int], n: int) -> tuple[int, ...]:
        """Excitation modes (Z2..Z``n``) an update with ``estimate`` leaves as shown.

        :attr:`modes` aside: the ``gated`` ones and, for a masked estimate, those outside its
        :attr:`~Estimate.exc_modes`.
        """
        off = set(gated)
        if estimate.exc_modes is not None:
            off |= {j for j in range(2, n + 1) if j not in estimate.exc_modes}
        return tuple(sorted(off))

    def revert(self) -> None:
        """Display the state before the last :meth:`apply` (no-op when there is none).

        :attr:`last_applied` goes back with it: the estimate of the update still displayed.
        """
        if self._undo:
            exc, det, last = self._undo[-1]
            self.microscope.display(exc, det)
            self._undo.pop()
            self.last_applied = last

    def reset(self) -> None:
        """Flat SLM on both halves (undone by :meth:`revert`)."""
        previous = (self.exc_rad, self.det_rad, self.last_applied)
        self.microscope.display(None, None)
        self._undo.append(previous)
        self.last_applied = None

    def _applied(self, exc_rad: np.ndarray) -> np.ndarray:
        """``exc_rad`` with the modes outside :attr:`modes` zeroed (a copy)."""
        if self.modes is None:
            return np.array(exc_rad, dtype=float)
        keep = np.zeros(np.size(exc_rad), dtype=bool)
        idx = [j - 1 for j in self.modes if 1 <= j <= keep.size]
        keep[idx] = True
        return np.where(keep, exc_rad, 0.0)

    def correct(
        self, z_offsets_um: Sequence[float] | None = None, *, detection: bool = False
    ) -> Estimate:
        """Acquire, estimate and apply once; return the estimate that was applied.

        ``z_offsets_um``: reflector offsets (micrometres) of the stacks whose predictions are
        averaged (default one stack at focus). The correction passes the gate before the SLM
        (:meth:`apply`).
        """
        est = self.estimate(self.acquire(z_offsets_um))
        self.apply(est, detection=detection)
        return est

    def closed_loop(
        self,
        max_iterations: int = 5,
        *,
        z_offsets_um: Sequence[float] | None = None,
        gain: float = 1.0,
        min_improvement: float = 0.05,
        detection: bool | None = None,
        progress: Callable[[int, int], None] | None = None,
        signal: Callable[[], float] | None = None,
    ) -> LoopResult:
        """Iterate acquire -> predict -> correct until the predicted residual stops falling.

        The predicted residual after a correction is the RMS (Z2..ZJ; only :attr:`modes` when
        set) of ``estimate - displayed``:
        the aberration the network still sees. The loop stops when it falls by less than
        ``min_improvement`` (relative), keeping the better of the last two states.

        ``signal``: a measurement of what the SLM shows now, higher is better -- on a
        two-photon rig :meth:`TwoPhotonSignal.snap
        <napari_reflao.correction.TwoPhotonSignal.snap>` (one frame's mean above dark). The
        predicted residual does not always follow the focus (a network reads a stack unlike
        its training data wrongly), the signal does: with it the loop measures the state it
        starts from and every update it displays, takes back an update that lowered the
        signal and stops there (``stopped_by="signal"``). Each measurement is one two-photon
        frame; no kept update lowers the measured signal. With a signal the predicted residual
        no longer stops the loop: the signal alone judges each update, and the loop goes on
        while it rises (up to ``max_iterations``).

        ``detection``: also correct the detection half at every iteration. ``None`` (default):
        yes in mirror mode with a network that predicts the detection path (network 1/2), no
        otherwise. A mirror network was trained on stacks whose two paths are aberrated alike
        (coupled, or independent but both random); correcting only the excitation leaves a
        stack with a flat excitation and a fully aberrated detection path, which such a network
        rarely saw, and its next prediction degrades (on the simulated rig the loop then ends
        below the one-shot correction). Correcting both keeps every iteration's stack inside
        the training distribution. In guide-star mode (a detection-only network) the loop leaves
        the detection half alone unless asked: a point-like guide star re-emits the same
        wavefront however well the excitation is corrected.

        ``progress(updates, max_iterations)`` is called after each update is displayed; an
        exception it raises stops the loop there (the SLM keeps that update).
        """
        # every argument is checked before the first frame (the signal's included)
        if isinstance(max_iterations, bool) or not isinstance(
                max_iterations, (int, np.integer)) or max_iterations < 1:
            raise ValueError(f"max_iterations must be an integer >= 1, got {max_iterations!r}")
        _check_gain(gain)
        if not (isinstance(min_improvement, (int, float)) and math.isfinite(min_improvement)
                and 0 <= min_improvement < 1):
            raise ValueError(f"min_improvement must be a fraction in [0, 1), got "
                             f"{min_improvement!r}")
        z_offsets_um = _check_offsets(z_offsets_um)
        if signal is not None and not callable(signal):
            raise ValueError(f"signal must be a callable returning a number, got {signal!r}")
        t0 = time.perf_counter()
        residuals: list[float] = []
        signals = [] if signal is None else [float(signal())]
        stacks = 0
        iterations = 0
        stopped_by = "iterations"
        for _ in range(max_iterations):
            est = self.estimate(self.acquire(z_offsets_um))
            stacks += est.n_stacks or 1
            if detection is None:
                detection = self.mode == "mirror" and est.det_rad is not None
            residual = _rms(self._applied(est.exc_rad))
            if (signal is None and residuals
                    and residual > residuals[-1] * (1 - min_improvement)):
                if residual > residuals[-1]:
                    self.revert()  # the last update made it worse
                    iterations -= 1
                residuals.append(residual)
                stopped_by = "residual"
                break
            residuals.append(residual)
            self.apply(est, detection=detection, gain=gain)
            iterations += 1
            if signal is not None:
                value = float(signal())
                if value < signals[-1]:
                    self.revert()  # the signal says this update made the focus worse
                    iterations -= 1
                    stopped_by = "signal"
                    break
                signals.append(value)
            if progress is not None:
                progress(iterations, max_iterations)
        # every measurement was kept in signals, but the one that stopped the loop
        measured = len(signals) + (stopped_by == "signal")
        return LoopResult(self.exc_rad, residuals, iterations, stacks, time.perf_counter() - t0,
                          signals, measured, stopped_by)
