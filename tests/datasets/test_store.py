"""The dataset store: atomic chunked appends, safe creation, reading for training."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from napari_reflao.datasets import (
    DatasetStore,
    FocusStackDataset,
    NotADatasetStoreError,
    StoreExistsError,
    create_store,
    iter_batches,
    open_store,
    split_indices,
)

SHAPE = (3, 8, 8)
J = 5
CHUNK = 4


def _chunk(start: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct, recognisable content for samples start .. start + n - 1."""
    idx = np.arange(start, start + n)
    images = (idx[:, None, None, None] + np.zeros((1, *SHAPE), dtype=int)) % 251
    coefficients = idx[:, None, None] + np.linspace(0, 1, 2 * J).reshape(1, 2, J)
    return images.astype(np.uint8), coefficients.astype(np.float32)


def _store(path, n: int = 10, **kw) -> DatasetStore:
    return create_store(
        path, kind="independent", n_samples=n, n_modes=J, image_shape=SHAPE, seed=3, scale=0.5,
        chunk_size=CHUNK, **kw,
    )


def _filled(path, n: int = 10) -> DatasetStore:
    store = _store(path, n)
    while not store.is_complete:
        start = store.next_chunk_start
        store.append(*_chunk(start, min(CHUNK, n - start)))
    return store


def test_store_round_trips_images_and_coefficients(tmp_path):
    path = tmp_path / "d.zarr"
    _filled(path, 10)
    store = open_store(path)
    assert len(store) == 10 and store.n_target == 10 and store.is_complete
    images, coefficients = store.read()
    ref_i, ref_c = _chunk(0, 10)
    assert images.dtype == np.uint8 and coefficients.dtype == np.float32
    np.testing.assert_array_equal(images, ref_i)
    np.testing.assert_array_equal(coefficients, ref_c)
    np.testing.assert_array_equal(store.read(3, 7)[0], ref_i[3:7])
    np.testing.assert_array_equal(store.read_image(9), ref_i[9])
    a = store.attrs
    assert a["kind"] == "independent" and a["seed"] == 3 and a["scale"] == 0.5
    assert a["n_modes"] == J and a["image_shape"] == list(SHAPE) and a["n_completed"] == 10
    assert a["software_version"] and a["created"]


def test_each_append_counts_only_after_its_chunk_is_written(tmp_path):
    store = _store(tmp_path / "d.zarr", 10)
    assert len(store) == 0
    assert store.append(*_chunk(0, 4)) == 4
    assert len(open_store(store.path)) == 4
    with pytest.raises(ValueError, match=r"shape \(4, 3, 8, 8\)"):
        store.append(*_chunk(4, 3))  # not a whole chunk
    store.append(*_chunk(4, 4))
    with pytest.raises(ValueError, match=r"shape \(2, 3, 8, 8\)"):
        store.append(*_chunk(8, 4))  # the last chunk has 2 samples
    store.append(*_chunk(8, 2))
    with pytest.raises(ValueError, match="complete"):
        store.append(*_chunk(10, 2))
    assert len(open_store(store.path)) == 10


def test_torn_last_chunk_is_not_counted(tmp_path):
    path = tmp_path / "d.zarr"
    store = _store(path, 12)
    store.append(*_chunk(0, 4))
    store.append(*_chunk(4, 4))
    # a process killed inside the third append: images written, coefficients torn, not counted
    images, _ = _chunk(8, 4)
    store._images[8:12] = images
    shard = path / "coefficients" / "c" / "2" / "0" / "0"
    shard.parent.mkdir(parents=True, exist_ok=True)
    shard.write_bytes(b"\x28\xb5\x2f")  # the first bytes of a zstd frame, then nothing

    reopened = open_store(path)
    assert len(reopened) == 8
    with pytest.raises(ValueError, match="outside the 8 completed samples"):
        reopened.read(0, 12)
    np.testing.assert_array_equal(reopened.read()[1], _chunk(0, 8)[1])
    seen = np.concatenate([i for _, _, i in iter_batches(reopened, 3, return_indices=True)])
    assert sorted(seen.tolist()) == list(range(8))
    assert len(FocusStackDataset(path)) == 8

    # the next append rewrites the torn chunk and counts it
    writable = open_store(path, writable=True)
    assert writable.next_chunk_start == 8
    writable.append(*_chunk(8, 4))
    np.testing.assert_array_equal(open_store(path).read()[1], _chunk(0, 12)[1])


def test_existing_store_is_never_overwritten_without_overwrite(tmp_path):
    path = tmp_path / "d.zarr"
    _filled(path, 10)
    with pytest.raises(StoreExistsError, match=r"d\.zarr.*overwrite=True") as info:
        _store(path, 10)
    assert isinstance(info.value, ValueError)
    assert len(open_store(path)) == 10  # untouched
    fresh = _store(path, 6, overwrite=True)
    assert len(fresh) == 0 and fresh.n_target == 6

    other = tmp_path / "notes"
    other.mkdir()
    (other / "precious.txt").write_text("do not delete")
    with pytest.raises(StoreExistsError, match="not a napari-reflao dataset store"):
        _store(other, overwrite=True)
    assert (other / "precious.txt").read_text() == "do not delete"

    empty = tmp_path / "empty"
    empty.mkdir()
    assert len(_store(empty)) == 0  # an empty directory is no data to protect


def test_opening_something_else_fails_clearly(tmp_path):
    import zarr

    with pytest.raises(NotADatasetStoreError, match="does not exist"):
        open_store(tmp_path / "missing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(NotADatasetStoreError, match="not a napari-reflao dataset store"):
        open_store(tmp_path / "plain")
    zarr.open_group(tmp_path / "foreign.zarr", mode="w", zarr_format=3).attrs["x"] = 1
    with pytest.raises(NotADatasetStoreError, match="not a napari-reflao dataset store"):
        open_store(tmp_path / "foreign.zarr")
    with pytest.raises(ValueError):  # also a ValueError: one clean line in the CLI
        open_store(tmp_path / "missing.zarr")


def test_read_only_store_refuses_to_append(tmp_path):
    _store(tmp_path / "d.zarr")
    with pytest.raises(ValueError, match="read-only"):
        open_store(tmp_path / "d.zarr").append(*_chunk(0, 4))


def test_metadata_is_stored_as_plain_json(tmp_path):
    from napari_reflao.optics import Sample

    sample = Sample(layer_rad=np.array([0.0, 0.5]), layer_distance_um=float("inf"))
    store = _store(tmp_path / "d.zarr", metadata={"sample": sample, "config_sha256": None})
    doc = json.loads((tmp_path / "d.zarr" / "zarr.json").read_text())["attributes"]
    assert doc["sample"]["layer_rad"] == [0.0, 0.5]
    assert doc["sample"]["layer_distance_um"] == "inf"
    assert store.attrs["sample"]["reflector"] == "mirror"
    with pytest.raises(ValueError, match="n_completed"):
        _store(tmp_path / "e.zarr", metadata={"n_completed": 5})


def test_a_dataset_can_grow_but_not_shrink(tmp_path):
    store = _filled(tmp_path / "d.zarr", 10)
    store._grow(14)
    assert store.n_target == 14 and len(store) == 10
    assert store.next_chunk_start == 8  # the partial last chunk is rewritten whole
    store.append(*_chunk(8, 4))
    store.append(*_chunk(12, 2))
    np.testing.assert_array_equal(open_store(store.path).read()[0], _chunk(0, 14)[0])
    with pytest.raises(ValueError, match="can only grow"):
        store._grow(5)


def test_iter_batches_visits_every_sample_once_per_epoch(tmp_path):
    store = _filled(tmp_path / "d.zarr", 30)
    ref_i, ref_c = _chunk(0, 30)
    batches = list(iter_batches(store, 7, seed=1, return_indices=True))
    sizes = [len(b[2]) for b in batches]
    assert sizes == [7, 7, 7, 7, 2]
    seen = np.concatenate([b[2] for b in batches])
    assert sorted(seen.tolist()) == list(range(30))
    assert seen.tolist() != list(range(30))  # shuffled
    for images, coefficients, idx in batches:  # images stay paired with their coefficients
        assert images.dtype == np.uint8 and images.shape[1:] == SHAPE
        assert coefficients.dtype == np.float32 and coefficients.shape[1:] == (2, J)
        np.testing.assert_array_equal(images, ref_i[idx])
        np.testing.assert_array_equal(coefficients, ref_c[idx])

    again = np.concatenate([b[2] for b in iter_batches(store, 7, seed=1, return_indices=True)])
    other = np.concatenate([b[2] for b in iter_batches(store, 7, seed=2, return_indices=True)])
    assert again.tolist() == seen.tolist() and other.tolist() != seen.tolist()

    assert [len(b[0]) for b in iter_batches(store, 7, drop_last=True)] == [7, 7, 7, 7]
    in_order = iter_batches(store, 4, shuffle=False, return_indices=True)
    ordered = np.concatenate([b[2] for b in in_order])
    assert ordered.tolist() == list(range(30))
    subset = [25, 3, 17, 4]
    from_subset = list(iter_batches(store, 3, indices=subset, return_indices=True))
    got = np.concatenate([b[2] for b in from_subset])
    assert sorted(got.tolist()) == sorted(subset)
    for images, coefficients, idx in from_subset:  # sparse chunks are read sample by sample
        np.testing.assert_array_equal(images, ref_i[idx])
        np.testing.assert_array_equal(coefficients, ref_c[idx])
    with pytest.raises(ValueError, match=r"\[0, 30\)"):
        next(iter_batches(store, 3, indices=[30]))
    assert len(next(iter_batches(tmp_path / "d.zarr", 5))) == 2  # a path works too


def test_split_indices_is_deterministic_and_disjoint():
    train, val = split_indices(100, 0.2, seed=4)
    assert len(val) == 20 and len(train) == 80
    assert sorted([*train.tolist(), *val.tolist()]) == list(range(100))
    again = split_indices(100, 0.2, seed=4)
    np.testing.assert_array_equal(again[1], val)
    assert split_indices(100, 0.2, seed=5)[1].tolist() != val.tolist()
    assert len(split_indices(10, 0.0)[1]) == 0
    with pytest.raises(ValueError, match="val_fraction"):
        split_indices(10, 1.0)


def test_focus_stack_dataset_gives_raw_uint8_stacks_and_float32_coefficients(tmp_path):
    path = tmp_path / "d.zarr"
    _filled(path, 10)
    ref_i, ref_c = _chunk(0, 10)
    ds = FocusStackDataset(path, indices=[7, 2, 9])
    assert len(ds) == 3
    image, coefficients = ds[0]
    assert image.dtype == torch.uint8 and tuple(image.shape) == SHAPE
    assert coefficients.dtype == torch.float32 and tuple(coefficients.shape) == (2, J)
    np.testing.assert_array_equal(image.numpy(), ref_i[7])  # no normalisation
    np.testing.assert_array_equal(coefficients.numpy(), ref_c[7])
    np.testing.assert_array_equal(ds[-1][1].numpy(), ref_c[9])
    with pytest.raises(IndexError):
        ds[3]
    clone = pickle.loads(pickle.dumps(ds))  # what a DataLoader worker receives
    np.testing.assert_array_equal(clone[1][0].numpy(), ref_i[2])
    loader = torch.utils.data.DataLoader(FocusStackDataset(path), batch_size=4)
    images, coefficients = next(iter(loader))
    assert images.shape == (4, *SHAPE) and coefficients.shape == (4, 2, J)
