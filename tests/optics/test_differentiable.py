"""The differentiable forward model: the same stack as ForwardModel, and true gradients."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from napari_reflao.optics import ForwardModel, Imperfections, OpticalParams, Sample  # noqa: E402
from napari_reflao.optics.differentiable import DifferentiableModel  # noqa: E402

J = 15
PARAMS = OpticalParams(pupil_size_px=64, camera_size_px=64)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _coeffs(rng: np.random.Generator, rms: float) -> np.ndarray:
    c = np.r_[0.0, rng.normal(0.0, 1.0, J - 1)]
    return c * rms / np.sqrt(np.sum(c[1:] ** 2))


SAMPLES = {
    "mirror, pupil sample, offset": lambda r: Sample(
        exc_rad=_coeffs(r, 0.4), det_rad=_coeffs(r, 0.4), mirror_z_um=0.6),
    "mirror under a layer at 500 um": lambda r: Sample(
        layer_rad=_coeffs(r, 0.6), layer_distance_um=500.0),
    "point guide star off axis under a layer": lambda r: Sample(
        reflector="point", layer_rad=_coeffs(r, 0.6), layer_distance_um=500.0,
        guide_star_um=(0.4, -0.3), det_rad=_coeffs(r, 0.2)),
    "two-photon bead under a pupil layer": lambda r: Sample(
        reflector="bead", layer_rad=_coeffs(r, 0.5), emission_order=2, bead_diameter_um=0.6),
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", list(SAMPLES))
def test_the_differentiable_stack_equals_the_forward_model(name: str, device: str) -> None:
    rng = np.random.default_rng(3)
    sample = SAMPLES[name](rng)
    exc, det = _coeffs(rng, 0.3), _coeffs(rng, 0.3)
    ref = ForwardModel(PARAMS, Imperfections.typical(), J).intensity_stack(exc, det, sample)
    dm = DifferentiableModel(PARAMS, Imperfections.typical(), J, device=device)
    # the sample's coefficients as tensors with gradients instead of constants
    tensors = {k: torch.tensor(getattr(sample, k), requires_grad=True)
               for k in ("exc_rad", "det_rad", "layer_rad") if getattr(sample, k) is not None}
    geometry = dataclasses.replace(sample, exc_rad=None, det_rad=None)
    out = dm.intensity(geometry, exc_slm_rad=exc, det_slm_rad=det, **tensors)
    got = out.detach().cpu().numpy()[0]
    assert np.abs(got - ref).max() <= 2e-5 * ref.max()  # float32 against float64


def test_the_stacks_at_several_reflector_offsets_come_in_one_batch() -> None:
    rng = np.random.default_rng(4)
    sample = Sample(reflector="point", det_rad=_coeffs(rng, 0.5))
    fm = ForwardModel(PARAMS, Imperfections.typical(), J)
    dm = DifferentiableModel(PARAMS, Imperfections.typical(), J)
    got = dm.intensity(sample, mirror_z_um=[-2.0, 0.0, 2.0]).detach().numpy()
    for k, z in enumerate((-2.0, 0.0, 2.0)):
        ref = fm.intensity_stack(None, None, dataclasses.replace(sample, mirror_z_um=z))
        assert np.abs(got[k] - ref).max() <= 2e-5 * ref.max()


@pytest.mark.parametrize("name", ["mirror, pupil sample, offset",
                                  "point guide star off axis under a layer"])
def test_gradients_equal_finite_differences(name: str) -> None:
    rng = np.random.default_rng(5)
    sample = SAMPLES[name](rng)
    exc, det = _coeffs(rng, 0.3), _coeffs(rng, 0.3)
    dm = DifferentiableModel(PARAMS, Imperfections.typical(), J, precision="double")
    weight = torch.as_tensor(rng.normal(size=(1, PARAMS.n_planes, 64, 64)))
    names = ["exc_slm_rad", "det_slm_rad"] + [k for k in ("exc_rad", "det_rad", "layer_rad")
                                              if getattr(sample, k) is not None]
    values = {"exc_slm_rad": exc, "det_slm_rad": det}
    values.update({k: getattr(sample, k) for k in names[2:]})
    geometry = dataclasses.replace(sample, exc_rad=None, det_rad=None)

    def loss(v: dict[str, np.ndarray | torch.Tensor]) -> torch.Tensor:
        return (dm.intensity(geometry, **v) * weight).sum()  # type: ignore[arg-type]

    tensors = {k: torch.tensor(values[k], requires_grad=True) for k in names}
    loss(tensors).backward()
    h = 1e-6
    for k in names:
        for j in (1, 3, 6, 11):  # tilt, defocus-ish, coma, spherical
            up, down = dict(values), dict(values)
            up[k] = values[k].copy()
            down[k] = values[k].copy()
            up[k][j] += h
            down[k][j] -= h
            fd = (float(loss(up)) - float(loss(down))) / (2 * h)
            grad = float(tensors[k].grad[j])
            assert grad == pytest.approx(fd, rel=1e-5, abs=1e-7 * max(1.0, abs(fd))), (k, j)


def test_counts_add_the_exposure_and_the_dark_pedestal_per_stack() -> None:
    dm = DifferentiableModel(PARAMS, Imperfections.typical(), J)
    i = dm.intensity(Sample(reflector="point"), mirror_z_um=[-1.0, 1.0])
    c = dm.counts(i, torch.tensor([100.0, 200.0]), torch.tensor([2.0, 3.0]))
    assert torch.allclose(c[0], 100.0 * i[0] + 2.0)
    assert torch.allclose(c[1], 200.0 * i[1] + 3.0)
