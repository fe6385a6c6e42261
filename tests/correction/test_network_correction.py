import numpy as np
import pytest

from napari_reflao.correction import Corrector, check_stack, excitation_from_detection
from napari_reflao.optics import parity_vector

J = 11


class FakeScope:
    """A microscope whose 'network' reads the total aberration (sample + displayed)."""

    def __init__(self, sample_exc, sample_det=None, error=0.0, noise=0.0, fail_display=False):
        self.sample_exc = np.asarray(sample_exc, float)
        self.sample_det = np.zeros(J) if sample_det is None else np.asarray(sample_det, float)
        self.exc = np.zeros(J)
        self.det = np.zeros(J)
        self.error = error
        self.noise = noise  # random misreading per stack (rad RMS per mode), a network's limit
        self.rng = np.random.default_rng(0)
        self.fail_display = fail_display
        self.snaps = 0

    @property
    def exc_rad(self):  # the record of what the SLM shows, as the Microscope keeps it
        return self.exc.copy()

    @property
    def det_rad(self):
        return self.det.copy()

    def display(self, exc, det):
        if self.fail_display:
            raise RuntimeError("SLM refused the frame")
        self.exc = np.zeros(J) if exc is None else np.asarray(exc, float)
        self.det = np.zeros(J) if det is None else np.asarray(det, float)

    def snap_stack(self):
        self.snaps += 1
        stack = np.full((3, 16, 16), 2, np.uint8)
        stack[:, 8, 8] = 200
        return stack

    def predictor(self, stacks):
        k = len(stacks)
        exc = (1 + self.error) * (self.sample_exc + self.exc) + self.rng.normal(0, self.noise, J)
        det = (1 + self.error) * (self.sample_det + self.det)
        return {"exc": np.tile(exc, (k, 1)), "det": np.tile(det, (k, 1))}


def aberration():
    s = np.zeros(J)
    s[[3, 4, 6, 10]] = [0.8, -0.5, 0.3, 0.4]
    return s


def test_the_correction_is_the_negated_prediction_and_revert_restores_the_slm():
    scope = FakeScope(aberration())
    corr = Corrector(scope, scope.predictor, n_modes=J)
    est = corr.correct()
    assert np.allclose(scope.exc, -aberration())
    assert np.allclose(est.exc_rad, aberration())
    corr.revert()
    assert np.allclose(scope.exc, 0)


def test_closed_loop_converges_and_stops_when_the_residual_stops_falling():
    # a network that overshoots by 30 % and misreads each mode by 0.01 rad RMS
    scope = FakeScope(aberration(), error=0.3, noise=0.01)
    corr = Corrector(scope, scope.predictor, n_modes=J)
    res = corr.closed_loop(max_iterations=10)
    assert np.abs(scope.exc + aberration()).max() < 0.03
    assert res.residual_rms_rad[0] > 10 * res.residual_rms_rad[-2]
    assert res.iterations < 10 and res.stacks_used == len(res.residual_rms_rad)


def _true_signal(scope):
    """A two-photon-like figure of merit of what the scope shows: exp(-residual variance)."""
    return lambda: float(np.exp(-np.sum((scope.sample_exc + scope.exc)[1:] ** 2)))


class MisreadingScope(FakeScope):
    """A network that reads a stack unlike its training data wrongly: it sees the aberration with
    the wrong sign however the SLM is set, so its predicted residual never grows."""

    def predictor(self, stacks):
        return {"exc": np.tile(-self.sample_exc, (len(stacks), 1)), "det": None}


def test_a_loop_watching_the_signal_takes_back_an_update_that_lowers_it():
    scope = MisreadingScope(aberration())
    blind = Corrector(scope, scope.predictor, n_modes=J).closed_loop(max_iterations=4)
    # the residual rule alone keeps the update that doubles the aberration
    assert blind.iterations == 1 and np.allclose(scope.exc, aberration())
    assert blind.stopped_by == "residual" and blind.signal_measurements == 0

    scope = MisreadingScope(aberration())
    start = _true_signal(scope)()
    res = Corrector(scope, scope.predictor, n_modes=J).closed_loop(
        max_iterations=4, signal=_true_signal(scope))
    assert np.allclose(scope.exc, 0) and res.iterations == 0 and res.stopped_by == "signal"
    assert res.signal_history == [start] and res.signal_measurements == 2
    assert _true_signal(scope)() == start  # what the loop ends on is what it started from


def test_a_loop_watching_the_signal_still_converges_and_never_keeps_a_drop():
    scope = FakeScope(aberration(), error=0.3, noise=0.01)
    res = Corrector(scope, scope.predictor, n_modes=J).closed_loop(
        max_iterations=10, signal=_true_signal(scope))
    assert np.abs(scope.exc + aberration()).max() < 0.03
    h = res.signal_history
    assert len(h) == res.iterations + 1 and h == sorted(h)
    assert res.signal_measurements == len(h) + (res.stopped_by == "signal")
    assert res.stopped_by in ("iterations", "signal")  # the residual does not stop it
    assert h[-1] == pytest.approx(_true_signal(scope)())


class CoupledPriorScope(FakeScope):
    """A mirror network trained on coupled data: it reads both paths as their mean."""

    def predictor(self, stacks):
        mean = 0.5 * (self.sample_exc + self.exc + self.sample_det + self.det)
        return {"exc": np.tile(mean, (len(stacks), 1)), "det": np.tile(mean, (len(stacks), 1))}


def test_the_mirror_loop_corrects_both_halves_to_stay_where_a_coupled_network_was_trained():
    s = aberration()
    scope = CoupledPriorScope(s, sample_det=s)
    Corrector(scope, scope.predictor, n_modes=J).closed_loop(max_iterations=6)
    assert np.allclose(scope.exc, -s) and np.allclose(scope.det, -s)
    # correcting the excitation alone drives such a network off its training data: the loop
    # overshoots (each iteration sees a flat excitation and an aberrated detection path)
    scope = CoupledPriorScope(s, sample_det=s)
    Corrector(scope, scope.predictor, n_modes=J).closed_loop(max_iterations=6, detection=False)
    assert np.allclose(scope.det, 0) and np.linalg.norm(scope.exc + s) > 0.5 * np.linalg.norm(s)


def test_a_point_guide_star_maps_detection_to_excitation_without_inversion():
    d = aberration() + np.eye(J)[7]  # with an odd mode (Z8)
    assert np.allclose(excitation_from_detection(d, "point"), d)
    m = np.diag(parity_vector(J))
    via_matrix = excitation_from_detection(d, "matrix", m)
    assert via_matrix[7] == pytest.approx(-d[7])  # the calibrated matrix flips odd modes
    assert np.allclose(via_matrix[parity_vector(J) > 0][1:], d[parity_vector(J) > 0][1:])


def test_guide_star_mode_corrects_the_excitation_from_the_detection_prediction():
    s = aberration()
    scope = FakeScope(np.zeros(J), sample_det=s)
    corr = Corrector(scope, scope.predictor, mode="guide_star", mapping="point", n_modes=J,
                     outputs=("det",))
    corr.correct()
    assert np.allclose(scope.exc, -s) and np.allclose(scope.det, 0)


def test_wrong_model_or_matrix_is_refused_before_the_slm_changes():
    scope = FakeScope(aberration())
    with pytest.raises(ValueError, match="detection path only"):
        Corrector(scope, scope.predictor, mode="mirror", outputs=("det",), n_modes=J)
    with pytest.raises(ValueError, match="needs the correspondence matrix"):
        Corrector(scope, scope.predictor, mode="guide_star", mapping="matrix", n_modes=J)
    with pytest.raises(ValueError, match="calibrate with the same number of modes"):
        Corrector(scope, scope.predictor, mode="guide_star", mapping="matrix",
                  matrix=np.eye(J + 2), n_modes=J)
    assert np.allclose(scope.exc, 0)


def test_empty_or_saturated_stacks_are_refused_and_the_slm_is_left_alone():
    scope = FakeScope(aberration())
    corr = Corrector(scope, scope.predictor, n_modes=J)
    dark = np.full((3, 16, 16), 2, np.uint8)
    with pytest.raises(ValueError, match="empty"):
        corr.estimate(dark[None])
    bright = np.full((3, 16, 16), 255, np.uint8)
    assert any("saturated" in p for p in check_stack(bright))
    scope.snap_stack = lambda: dark
    with pytest.raises(ValueError, match="empty"):
        corr.correct()
    assert np.allclose(scope.exc, 0)


def test_a_failing_slm_keeps_the_previous_state():
    scope = FakeScope(aberration())
    corr = Corrector(scope, scope.predictor, n_modes=J)
    scope.fail_display = True
    with pytest.raises(RuntimeError, match="refused"):
        corr.correct()
    assert np.allclose(corr.exc_rad, 0) and not corr._undo


def test_a_mirror_like_guide_star_halves_the_doubled_even_modes_and_drops_odd_ones():
    s = aberration() + 0.3 * np.eye(J)[7]  # with an odd mode
    par = parity_vector(J)
    seen = par * s + s  # the return carries the inverted excitation pass: 2 s_even
    e = excitation_from_detection(seen, "mirror")
    assert np.allclose(e[par > 0], s[par > 0]) and np.allclose(e[par < 0], 0)


def test_the_corrector_state_is_the_microscope_record_so_displays_elsewhere_are_seen():
    scope = FakeScope(aberration())
    corr = Corrector(scope, scope.predictor, n_modes=J)
    elsewhere = np.zeros(J)
    elsewhere[5] = 0.4  # shown by a script or the SLM widget, not by the corrector
    scope.display(elsewhere, None)
    np.testing.assert_array_equal(corr.exc_rad, elsewhere)
    est = corr.estimate(corr.acquire())
    assert np.allclose(est.exc_rad, aberration() + elsewhere)  # the network sees it too
    corr.apply(est)
    assert np.allclose(scope.exc, elsewhere - est.exc_rad)  # on top of what is shown
    assert np.allclose(scope.exc, -aberration())
    corr.revert()
    np.testing.assert_array_equal(scope.exc, elsewhere)  # undo returns to the record before
    with pytest.raises(AttributeError):
        corr.exc_rad = np.zeros(J)  # read-only: there is no second copy to set


class RegisteredScope(FakeScope):
    """The excitation half lands on the pupil through a registration: a pattern ``c`` is the
    pupil phase ``B c``; the 'network' reads the pupil phase (sample + B c)."""

    def __init__(self, sample_exc, b):
        super().__init__(sample_exc)
        self.b = b

    def pupil_residual(self):
        return self.sample_exc + self.b @ self.exc

    def predictor(self, stacks):
        k = len(stacks)
        return {"exc": np.tile(self.pupil_residual(), (k, 1)),
                "det": np.tile(self.sample_det + self.det, (k, 1))}


def test_a_correction_is_drawn_through_the_halfs_registration():
    from napari_reflao.optics.pupil import Registration
    from napari_reflao.optics.zernike import pupil_to_slm_matrix

    reg = Registration(shift_x=0.09, shift_y=0.02, scale=0.96, rotation_deg=1.4)
    k = pupil_to_slm_matrix(reg, J)
    b = np.zeros((J, J))
    b[1:, 1:] = np.linalg.inv(k[1:, 1:])  # the pupil phase of a pattern, within Z2..ZJ
    plain = RegisteredScope(aberration(), b)
    Corrector(plain, plain.predictor, n_modes=J).correct()
    left_plain = np.sqrt(np.sum(plain.pupil_residual()[1:] ** 2))
    drawn = RegisteredScope(aberration(), b)
    corr = Corrector(drawn, drawn.predictor, n_modes=J)
    corr.slm_maps = {"exc": k}
    corr.correct()
    np.testing.assert_allclose(drawn.exc, -k @ aberration(), atol=1e-12)
    left = np.sqrt(np.sum(drawn.pupil_residual()[1:] ** 2))
    assert left < 1e-9 < 0.05 < left_plain  # the plain one misses by the registration
    # modes left alone stay as they are, through the map too
    corr2 = Corrector(drawn, drawn.predictor, n_modes=J, modes=(4, 5, 6))
    corr2.slm_maps = {"exc": k}
    before = drawn.exc.copy()
    corr2.correct()
    np.testing.assert_array_equal(np.delete(drawn.exc, [3, 4, 5]), np.delete(before, [3, 4, 5]))


def test_a_masked_estimate_drawn_through_a_map_leaves_the_other_modes_as_shown():
    """A mirror's shot applies the even modes only; the odd ones a search set stay exactly."""
    from napari_reflao.correction import Estimate, mask_estimate
    from napari_reflao.optics.pupil import Registration
    from napari_reflao.optics.zernike import parity_vector, pupil_to_slm_matrix

    k = pupil_to_slm_matrix(Registration(shift_x=0.09, shift_y=0.02, scale=0.96,
                                         rotation_deg=1.4), J)
    par = parity_vector(J)
    even = tuple(j for j in range(2, J + 1) if par[j - 1] > 0)
    scope = FakeScope(aberration())
    corr = Corrector(scope, scope.predictor, n_modes=J)
    corr.slm_maps = {"exc": k}
    shown = np.where(par < 0, np.linspace(0.8, -0.6, J), 0.0)  # odd modes a search left
    shown[0] = 0.0
    scope.display(shown, None)
    s = aberration()
    est = mask_estimate(Estimate(shown + s, None), even)
    assert est.exc_modes == even
    corr.apply(est)
    odd = par < 0
    np.testing.assert_array_equal(scope.exc[odd], shown[odd])
    s_even = np.where(par > 0, s, 0.0)
    s_even[0] = 0.0
    want = -(k @ s_even)
    np.testing.assert_allclose(scope.exc[par > 0][1:], want[par > 0][1:], atol=1e-12)
    # a mask of a mask keeps what both keep
    assert mask_estimate(est, (4, 5, 7)).exc_modes == (4, 5)


def test_recentred_moves_each_plane_light_back_onto_the_axis():
    """A camera crop offset by (x, y) px holds the light at -(x, y): recentred undoes it."""
    from napari_reflao.correction import recentred
    from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams

    offsets = ((0.0, 0.0), (3.2, -2.0), (-1.6, 4.4))
    params = OpticalParams().with_(camera_shifts_px=offsets)
    model = ForwardModel(params, Imperfections.none(), 15)
    st = np.asarray(model.intensity_stack(np.zeros(15), np.zeros(15)))
    back = recentred(st[None], offsets)[0]
    y, x = np.indices(st.shape[1:])
    c = (st.shape[-1] - 1) / 2
    for k, (ox, oy) in enumerate(offsets):
        img = back[k]
        cx, cy = (img * x).sum() / img.sum() - c, (img * y).sum() / img.sum() - c
        assert abs(cx - (round(ox) - ox)) < 0.05 and abs(cy - (round(oy) - oy)) < 0.05
    np.testing.assert_array_equal(back[0], st[0])  # a centred plane is left alone
    u8 = np.full((2, 3, 8, 8), 7, np.uint8)
    u8[:, 1, 4, 4] = 200
    moved = recentred(u8, ((0, 0), (-2, 1), (0, 0)))
    assert moved.dtype == np.uint8 and moved[0, 1, 5, 2] == 200
    assert (moved[:, 1, :, 6:] == 7).all() and (moved[:, 1, 0, :] == 7).all()  # dark fill
    with pytest.raises(ValueError, match="3 planes"):
        recentred(u8[:, :2], ((0, 0), (1, 1), (0, 0)))
