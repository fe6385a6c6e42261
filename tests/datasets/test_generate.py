"""Dataset generation: reproducible samples, crash-safe and byte-identical resume, backends."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from typing import TYPE_CHECKING

import numpy as np
import pytest

from napari_reflao.datasets import (
    StoreExistsError,
    draw_modulations,
    generate_dataset,
    iter_generate,
    open_store,
)
from napari_reflao.datasets import _store as store_module
from napari_reflao.optics import CameraModel, ForwardModel, Imperfections, OpticalParams

if TYPE_CHECKING:
    from pathlib import Path

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
J = 6
KW = {"kind": "independent", "scale": 0.1, "seed": 7, "n_modes": J, "params": TINY}


def _data_files(path: Path) -> dict[str, bytes]:
    """Every file of the two arrays (chunk and array metadata), by relative path."""
    out = {}
    for array in ("images", "coefficients"):
        for f in sorted((path / array).rglob("*")):
            if f.is_file() and not f.name.endswith(".partial"):
                out[str(f.relative_to(path))] = f.read_bytes()
    return out


def _assert_same_dataset(a: Path, b: Path) -> None:
    ia, ca = open_store(a).read()
    ib, cb = open_store(b).read()
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_array_equal(ca, cb)
    assert _data_files(a) == _data_files(b)  # byte for byte, not just equal values


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """30 samples in chunks of 8, generated in one go (camera noise on)."""
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    generate_dataset(path, n_samples=30, chunk_size=8, **KW)
    return path


def test_defaults_are_typical_imperfections_a_noisy_camera_and_a_mirror(reference):
    a = open_store(reference).attrs
    assert a["backend"] == "direct" and a["kind"] == "independent" and a["n_completed"] == 30
    typical = Imperfections.typical()
    assert a["optics"]["imperfections"]["exc_slm_offset_mm"] == typical.exc_slm_offset_mm
    assert a["optics"]["params"]["pupil_size_px"] == 32 and a["optics"]["precision"] == "single"
    assert a["camera"]["noise"] is True
    assert a["sample"]["reflector"] == "mirror" and a["sample"]["mirror_z_um"] == 0.0
    assert a["config"] is None and a["config_sha256"] is None
    _, coefficients = open_store(reference).read()
    expected = draw_modulations("independent", 7, 0, 30, J, 0.1).astype(np.float32)
    np.testing.assert_array_equal(coefficients, expected)


def test_images_are_the_forward_model_with_each_samples_own_noise(reference):
    images, coefficients = open_store(reference).read()
    model = ForwardModel(TINY, Imperfections.typical(), J, precision="single")
    k = 13
    from napari_reflao.datasets import noise_rng

    exc, det = coefficients[k]
    expected = model.stacks(exc, det, camera=CameraModel(), rng=noise_rng(7, k))
    np.testing.assert_array_equal(images[k], expected)
    assert len({images[i].tobytes() for i in range(len(images))}) == len(images)


def test_a_sample_depends_only_on_seed_and_index(tmp_path, reference):
    other = tmp_path / "other.zarr"
    generate_dataset(other, n_samples=20, chunk_size=5, batch_size=3, **KW)
    a, ca = open_store(reference).read(0, 20)
    b, cb = open_store(other).read()
    np.testing.assert_array_equal(a, b)  # other chunk and batch sizes: the same samples
    np.testing.assert_array_equal(ca, cb)


@pytest.mark.parametrize("background_writes", [True, False])
def test_resume_after_a_crash_gives_the_same_dataset(tmp_path, reference, background_writes):
    path = tmp_path / "d.zarr"

    def interrupt(done: int, total: int) -> None:
        if done >= 16:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(
            path, n_samples=30, chunk_size=8, progress=interrupt,
            background_writes=background_writes, **KW,
        )
    assert len(open_store(path)) == 16  # exactly what was reported before the interrupt
    report = generate_dataset(
        path, n_samples=30, resume=True, background_writes=background_writes, **KW
    )
    assert report.resumed and report.start == 16 and report.n_generated == 14
    _assert_same_dataset(path, reference)
    assert [e["event"] for e in open_store(path).attrs["history"]] == ["created", "resumed"]


def test_a_failure_inside_a_chunk_write_leaves_that_chunk_uncounted(
    tmp_path, reference, monkeypatch
):
    path = tmp_path / "d.zarr"
    original = store_module.DatasetStore.append
    calls = {"n": 0}

    def append_then_die(self, images, coefficients):
        calls["n"] += 1
        if calls["n"] == 3:  # the images reach the disk, then the disk fills up
            start = self.next_chunk_start
            self._images[start : start + len(images)] = images
            raise OSError("No space left on device")
        return original(self, images, coefficients)

    monkeypatch.setattr(store_module.DatasetStore, "append", append_then_die)
    with pytest.raises(OSError, match="No space"):
        generate_dataset(path, n_samples=30, chunk_size=8, **KW)
    monkeypatch.setattr(store_module.DatasetStore, "append", original)
    assert len(open_store(path)) == 16
    generate_dataset(path, n_samples=30, resume=True, **KW)
    _assert_same_dataset(path, reference)


_CHILD = textwrap.dedent(
    """
    import sys, time
    from napari_reflao.datasets import generate_dataset
    from napari_reflao.optics import OpticalParams
    generate_dataset(
        sys.argv[1], kind="independent", scale=0.1, seed=7, n_modes=6,
        params=OpticalParams(pupil_size_px=32, camera_size_px=32), n_samples=30, chunk_size=8,
        progress=lambda done, total: time.sleep(0.4),
    )
    """
)


def _n_completed(path: Path) -> int:
    try:
        return json.loads((path / "zarr.json").read_text())["attributes"]["n_completed"]
    except (OSError, ValueError, KeyError):
        return 0


def test_a_generation_killed_with_sigkill_resumes_to_the_same_dataset(tmp_path, reference):
    path = tmp_path / "d.zarr"
    env = {**os.environ, "PYTHONWARNINGS": "error"}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], env=env)
    try:
        deadline = time.monotonic() + 60
        while _n_completed(path) < 8 and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(30)
    assert child.returncode == -signal.SIGKILL, "the child finished before it could be killed"
    kept = len(open_store(path))
    assert kept in (8, 16, 24)
    generate_dataset(path, n_samples=30, resume=True, **KW)
    _assert_same_dataset(path, reference)


def test_resume_can_grow_a_finished_dataset(tmp_path, reference):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=20, chunk_size=8, **KW)  # last chunk partial: 16..19
    report = generate_dataset(path, n_samples=30, resume=True, **KW)
    assert report.start == 16
    _assert_same_dataset(path, reference)
    again = generate_dataset(path, n_samples=30, resume=True, **KW)
    assert again.n_generated == 0
    with pytest.raises(ValueError, match="can only grow"):
        generate_dataset(path, n_samples=10, resume=True, **KW)


@pytest.mark.parametrize(
    ("change", "attribute"),
    [
        ({"kind": "coupled"}, "kind"),
        ({"scale": 0.2}, "scale"),
        ({"seed": 8}, "seed"),
        ({"n_modes": 7}, "n_modes"),
        ({"params": TINY.with_(na=0.7)}, "optics.params.na"),
        ({"imperfections": Imperfections.none()}, "optics.imperfections"),
        ({"camera": CameraModel(noise=False)}, "camera.noise"),
        ({"chunk_size": 4}, "chunk_size"),
    ],
)
def test_resume_with_different_settings_fails_naming_the_attribute(tmp_path, change, attribute):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=8, chunk_size=8, **KW)
    with pytest.raises(ValueError, match=f"cannot resume .*its {attribute}"):
        generate_dataset(path, n_samples=8, resume=True, **{**KW, **change})


def test_a_store_with_other_noise_draws_is_not_resumed(tmp_path):
    # a store begun by an older version (Generator.standard_normal noise) must not be finished
    # with other draws: the error names the noise, and the store keeps what it had
    import zarr

    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=8, chunk_size=4, **KW)
    old = "per sample: SeedSequence(seed, spawn_key=(index, NOISE_STREAM=0x6E6F6973))"
    zarr.open_group(str(path), mode="r+").attrs["noise"] = old
    before = _data_files(path)
    with pytest.raises(ValueError, match=r"cannot resume .*its noise is"):
        generate_dataset(path, n_samples=12, resume=True, **KW)
    assert _data_files(path) == before


def test_an_existing_dataset_is_never_overwritten_without_overwrite(tmp_path):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=4, chunk_size=4, **KW)
    before = _data_files(path)
    with pytest.raises(StoreExistsError, match="overwrite=True"):
        generate_dataset(path, n_samples=4, chunk_size=4, **{**KW, "seed": 1})
    assert _data_files(path) == before
    generate_dataset(path, n_samples=4, chunk_size=4, overwrite=True, **{**KW, "seed": 1})
    assert open_store(path).attrs["seed"] == 1
    with pytest.raises(ValueError, match=r"resume=True.*or overwrite=True"):
        generate_dataset(path, n_samples=4, resume=True, overwrite=True, **KW)


def test_a_first_chunk_that_cannot_be_rendered_leaves_no_store(tmp_path):
    path = tmp_path / "d.zarr"
    with pytest.raises(ValueError, match="pupil_size_px"):  # phase steps beyond pi
        generate_dataset(path, n_samples=4, **{**KW, "scale": 3.0})
    assert not path.exists()


def test_iter_generate_yields_progress_per_chunk(tmp_path):
    gen = iter_generate(tmp_path / "d.zarr", n_samples=10, chunk_size=4, **KW)
    seen = []
    try:
        while True:
            seen.append(next(gen))
    except StopIteration as stop:
        report = stop.value
    assert seen == [(0, 10), (4, 10), (8, 10), (10, 10)]
    assert report.n_generated == 10 and report.samples_per_s > 0
    assert report.render_s > 0 and report.write_s > 0


# ----------------------------------------------------------------------------- devices backend
class RenderingAcquisition:
    """A stand-in microscope: shows coefficients, snaps a stack rendered by the forward model."""

    def __init__(self, camera: CameraModel) -> None:
        self.model = ForwardModel(TINY, Imperfections.typical(), J, precision="single")
        self.camera = camera
        self.shown: list[tuple[np.ndarray, np.ndarray]] = []

    def display(self, exc_rad: np.ndarray, det_rad: np.ndarray) -> None:
        self.shown.append((np.array(exc_rad), np.array(det_rad)))

    def snap_stack(self) -> np.ndarray:
        exc, det = self.shown[-1]
        return self.model.stacks(exc, det, camera=self.camera)


def test_devices_backend_records_what_the_direct_backend_renders(tmp_path):
    cfg = tmp_path / "sim.cfg"
    cfg.write_text("# a config\n")
    camera = CameraModel(noise=False)
    acq = RenderingAcquisition(camera)
    dev = tmp_path / "dev.zarr"
    kw = {k: v for k, v in KW.items() if k != "params"}
    report = generate_dataset(dev, n_samples=10, chunk_size=4, acquisition=acq, config=cfg, **kw)
    assert report.backend == "devices" and len(acq.shown) == 10  # one display per sample
    direct = tmp_path / "direct.zarr"
    generate_dataset(direct, n_samples=10, chunk_size=4, camera=camera, **KW)
    di, dc = open_store(dev).read()
    ri, rc = open_store(direct).read()
    np.testing.assert_array_equal(dc, rc)
    np.testing.assert_array_equal(di, ri)
    a = open_store(dev).attrs
    assert a["backend"] == "devices" and a["config"] == str(cfg.resolve())
    import hashlib

    assert a["config_sha256"] == hashlib.sha256(cfg.read_bytes()).hexdigest()
    cfg.write_text("# another config\n")
    with pytest.raises(ValueError, match="its config_sha256"):
        generate_dataset(dev, n_samples=12, acquisition=acq, config=cfg, resume=True, **kw)


def test_devices_backend_flushes_per_chunk_and_resumes(tmp_path):
    acq = RenderingAcquisition(CameraModel(noise=False))
    kw = {k: v for k, v in KW.items() if k != "params"}
    path = tmp_path / "dev.zarr"

    def interrupt(done: int, total: int) -> None:
        if done >= 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(
            path, n_samples=10, chunk_size=4, acquisition=acq, progress=interrupt, **kw
        )
    assert len(open_store(path)) == 4
    generate_dataset(path, n_samples=10, acquisition=acq, resume=True, **kw)
    _, coefficients = open_store(path).read()
    expected = draw_modulations("independent", 7, 0, 10, J, 0.1).astype(np.float32)
    np.testing.assert_array_equal(coefficients, expected)


class BatchAcquisition(RenderingAcquisition):
    """Also has ``acquire(pairs)``, as ``Microscope`` does (frames drawn while settling)."""

    def __init__(self, camera: CameraModel, short_by: int = 0) -> None:
        super().__init__(camera)
        self.batches: list[int] = []
        self.short_by = short_by

    def acquire(self, pairs):
        pairs = list(pairs)
        self.batches.append(len(pairs))
        for exc, det in pairs[: len(pairs) - self.short_by]:
            self.display(exc, det)
            yield self.snap_stack()


def test_devices_backend_acquires_a_chunk_at_once_when_it_can(tmp_path):
    kw = {k: v for k, v in KW.items() if k != "params"}
    camera = CameraModel(noise=False)
    one_by_one = RenderingAcquisition(camera)
    batched = BatchAcquisition(camera)
    generate_dataset(tmp_path / "a.zarr", n_samples=10, chunk_size=4, acquisition=one_by_one,
                     **kw)
    generate_dataset(tmp_path / "b.zarr", n_samples=10, chunk_size=4, acquisition=batched, **kw)
    # the first sample is snapped on its own (to learn the stack shape), then one call per chunk
    assert batched.batches == [3, 4, 2]
    ai, ac = open_store(tmp_path / "a.zarr").read()
    bi, bc = open_store(tmp_path / "b.zarr").read()
    np.testing.assert_array_equal(ac, bc)
    np.testing.assert_array_equal(ai, bi)
    # acquire() may return a list as well as a generator
    class ListAcquisition(BatchAcquisition):
        def acquire(self, pairs):
            return list(super().acquire(pairs))

    generate_dataset(tmp_path / "l.zarr", n_samples=10, chunk_size=4,
                     acquisition=ListAcquisition(camera), **kw)
    np.testing.assert_array_equal(open_store(tmp_path / "l.zarr").read()[0], ai)
    # an acquire() that comes up short fails clearly; the chunks before it are kept
    short = BatchAcquisition(camera, short_by=1)
    short.batches = []
    path = tmp_path / "c.zarr"
    generate_dataset(path, n_samples=4, chunk_size=4, acquisition=one_by_one, **kw)
    with pytest.raises(ValueError, match="gave 3 focus stacks for 4 samples"):
        generate_dataset(path, n_samples=8, acquisition=short, resume=True, **kw)
    assert len(open_store(path)) == 4


def test_devices_backend_rejects_a_wrong_stack(tmp_path):
    class Broken(RenderingAcquisition):
        def snap_stack(self) -> np.ndarray:
            return super().snap_stack().astype(np.float32)

    kw = {k: v for k, v in KW.items() if k != "params"}
    with pytest.raises(ValueError, match="uint8 focus stack"):
        generate_dataset(tmp_path / "d.zarr", n_samples=4, acquisition=Broken(CameraModel()), **kw)
    with pytest.raises(ValueError, match="needs acquisition="):
        generate_dataset(tmp_path / "e.zarr", n_samples=4, backend="devices", **kw)
    with pytest.raises(ValueError, match="direct simulation"):
        generate_dataset(tmp_path / "e.zarr", n_samples=4, acquisition=Broken(CameraModel()), **KW)
