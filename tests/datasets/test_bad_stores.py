"""What a dataset store refuses, and how it is repaired (issue 13, classes 1-3).

Read it as a list. Every kind of damage below -- a chunk deleted or truncated, an array's
metadata edited, the attributes edited -- is applied to a tiny store (30 samples in chunks of
8: three whole chunks and a partial last one), and every way of reading the store must refuse
it with one :class:`CorruptStoreError` (a ``ValueError``: one line in the CLI) that names the
store, the damaged file, the samples it holds and what to do. Nothing reads back the fill value.
Then: a repair re-renders exactly what was lost, byte for byte, and a failed ``overwrite``
loses nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from napari_reflao.datasets import (
    CorruptStoreError,
    FocusStackDataset,
    NotADatasetStoreError,
    create_store,
    generate_dataset,
    iter_batches,
    open_store,
    repair_store,
    verify_store,
)
from napari_reflao.datasets import _render as render_module
from napari_reflao.optics import OpticalParams

if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
J = 6
KW: dict[str, Any] = {"kind": "independent", "scale": 0.1, "seed": 7, "n_modes": J,
                      "params": TINY}
N, CHUNK = 30, 8
REPAIR = "reflao simulate --resume --repair --out"


def _data_files(path: Path) -> dict[str, bytes]:
    """Every file of the two arrays (chunks and metadata), by relative path."""
    return {
        str(f.relative_to(path)): f.read_bytes()
        for array in ("images", "coefficients")
        for f in sorted((path / array).rglob("*"))
        if f.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The untouched store: 30 samples in chunks of 8 (camera noise on)."""
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    generate_dataset(path, n_samples=N, chunk_size=CHUNK, **KW)
    return path


@pytest.fixture
def store(tmp_path, reference) -> Path:
    """A copy of the reference store, to damage."""
    path = tmp_path / "d.zarr"
    shutil.copytree(reference, path)
    return path


# ----------------------------------------------------------------------------- ways to damage it
def _delete(rel: str) -> Callable[[Path], None]:
    return lambda p: (p / rel).unlink()


def _truncate(rel: str, size: int) -> Callable[[Path], None]:
    def damage(p: Path) -> None:
        with (p / rel).open("r+b") as f:
            f.truncate(size)

    return damage


def _scribble_tail(rel: str) -> Callable[[Path], None]:
    """Same size, last bytes overwritten (an image shard's index and its checksum)."""

    def damage(p: Path) -> None:
        with (p / rel).open("r+b") as f:
            f.seek(-24, os.SEEK_END)
            f.write(b"\xab" * 24)

    return damage


def _break_inner_chunks(p: Path) -> None:
    """Spoil every other sample's compressed bytes inside shard 1 (its index stays valid).

    zarr then decodes the shard's inner chunks as concurrent tasks, some of which fail.
    """
    file = p / "images/c/1/0/0/0"
    data = bytearray(file.read_bytes())
    index = np.frombuffer(bytes(data[-(16 * CHUNK + 4) : -4]), "<u8").reshape(CHUNK, 2)
    for j in range(1, CHUNK, 2):
        offset = int(index[j, 0])
        data[offset : offset + 16] = b"\xff" * 16  # the blosc header
    file.write_bytes(bytes(data))


def _edit(rel: str, change: Callable[[dict[str, Any]], None]) -> Callable[[Path], None]:
    def damage(p: Path) -> None:
        doc = json.loads((p / rel).read_text())
        change(doc)
        (p / rel).write_text(json.dumps(doc))

    return damage


def _write(rel: str, text: str) -> Callable[[Path], None]:
    return lambda p: (p / rel).write_text(text)


def _set_attr(name: str, value: Any) -> Callable[[Path], None]:
    return _edit("zarr.json", lambda d: d["attributes"].__setitem__(name, value))


def _del_attr(name: str) -> Callable[[Path], None]:
    return _edit("zarr.json", lambda d: d["attributes"].pop(name))


def _set_meta(rel: str, name: str, value: Any) -> Callable[[Path], None]:
    return _edit(rel, lambda d: d.__setitem__(name, value))


def _set_chunks(value: list[int]) -> Callable[[Path], None]:
    def change(d: dict[str, Any]) -> None:
        d["chunk_grid"]["configuration"]["chunk_shape"] = value

    return _edit("coefficients/zarr.json", change)


# (id, damage, seen when the store is opened (else: when the chunk is read), what the error says)
DAMAGE: list[tuple[str, Callable[[Path], None], bool, str]] = [
    # lost chunks: a file is not there, or too short to be one
    ("image-shard-deleted", _delete("images/c/1/0/0/0"), True,
     r"chunk images/c/1/0/0/0 \(samples 8-15\) is missing"),
    ("last-partial-image-shard-deleted", _delete("images/c/3/0/0/0"), True,
     r"chunk images/c/3/0/0/0 \(samples 24-29\) is missing"),
    ("coefficient-chunk-deleted", _delete("coefficients/c/2/0/0"), True,
     r"chunk coefficients/c/2/0/0 \(samples 16-23\) is missing"),
    ("image-shard-shorter-than-its-index", _truncate("images/c/0/0/0/0", 100), True,
     r"chunk images/c/0/0/0/0 \(samples 0-7\) is truncated \(100 bytes"),
    ("coefficient-chunk-emptied", _truncate("coefficients/c/1/0/0", 0), True,
     r"chunk coefficients/c/1/0/0 \(samples 8-15\) is truncated \(0 bytes"),
    # corrupt chunks: the file is there, but does not decode
    ("image-shard-truncated", _truncate("images/c/2/0/0/0", 1000), False,
     r"chunk images/c/2/0/0/0 \(samples 16-23\) does not decode \(ValueError: Stored and "
     r"computed checksum do not match\)"),
    ("image-shard-index-overwritten", _scribble_tail("images/c/1/0/0/0"), False,
     r"chunk images/c/1/0/0/0 \(samples 8-15\) does not decode"),
    ("image-samples-spoiled-inside-a-shard", _break_inner_chunks, False,
     r"chunk images/c/1/0/0/0 \(samples 8-15\) does not decode \(RuntimeError: error during "
     r"blosc decompression"),
    ("coefficient-chunk-truncated", _truncate("coefficients/c/1/0/0", 10), False,
     r"chunk coefficients/c/1/0/0 \(samples 8-15\) does not decode \(RuntimeError: Zstd "
     r"decompression error"),
    ("coefficient-chunk-junk", _write("coefficients/c/3/0/0", "not zstd at all"), False,
     r"chunk coefficients/c/3/0/0 \(samples 24-29\) does not decode"),
    # an array's metadata edited or lost: rebuilt from the attributes by the repair
    ("images-shape-edited", _set_meta("images/zarr.json", "shape", [10, 3, 32, 32]), True,
     r"images/zarr.json declares shape \[10, 3, 32, 32\], but the attributes \(n_target 30"),
    ("images-plane-size-edited", _set_meta("images/zarr.json", "shape", [30, 3, 32, 16]), True,
     r"images/zarr.json declares shape \[30, 3, 32, 16\]"),
    ("images-dtype-uint16", _set_meta("images/zarr.json", "data_type", "uint16"), True,
     r"images/zarr.json declares data_type 'uint16', but the store's images are uint8"),
    ("coefficients-dtype-float64",
     _set_meta("coefficients/zarr.json", "data_type", "float64"), True,
     r"coefficients/zarr.json declares data_type 'float64'"),
    ("images-dtype-unknown", _set_meta("images/zarr.json", "data_type", "banana"), True,
     r"images/zarr.json cannot be read by zarr \(ValueError: .*banana"),
    ("coefficients-chunk-shape-edited", _set_chunks([4, 2, J]), True,
     r"coefficients/zarr.json declares chunks of 4 samples .* chunk_size is 8"),
    ("images-metadata-not-json", _write("images/zarr.json", "{not json"), True,
     r"images/zarr.json is not valid JSON \(line 1 column 2"),
    ("images-metadata-binary", lambda p: (p / "images/zarr.json").write_bytes(b"\xff\xfe\x00"),
     True, r"images/zarr.json is not valid JSON"),
    ("coefficients-metadata-deleted", _delete("coefficients/zarr.json"), True,
     r"coefficients/zarr.json is missing"),
    ("images-metadata-a-group", _set_meta("images/zarr.json", "node_type", "group"), True,
     r"images/zarr.json does not describe a zarr array"),
    # the attributes edited or lost: nothing to rebuild from (restore, or generate again)
    ("attributes-not-json", _write("zarr.json", "{"), True,
     r"its zarr.json is not valid JSON"),
    ("attributes-deleted", _delete("zarr.json"), True,
     r"its zarr.json \(the dataset's description\) is missing"),
    ("n_completed-beyond-n_target", _set_attr("n_completed", 100), True,
     r"its attribute n_completed is 100, beyond n_target \(30"),
    ("n_completed-a-string", _set_attr("n_completed", "30"), True,
     r"its attribute n_completed is '30', expected an integer >= 0"),
    ("n_completed-negative", _set_attr("n_completed", -1), True,
     r"its attribute n_completed is -1, expected an integer >= 0"),
    ("n_target-deleted", _del_attr("n_target"), True,
     r"its attribute n_target is missing \(expected an integer >= 1\)"),
    ("n_modes-a-float", _set_attr("n_modes", 6.0), True,
     r"its attribute n_modes is 6.0, expected an integer >= 2"),
    ("chunk_size-zero", _set_attr("chunk_size", 0), True,
     r"its attribute chunk_size is 0, expected an integer >= 1"),
    ("image_shape-two-numbers", _set_attr("image_shape", [3, 32]), True,
     r"its attribute image_shape is \[3, 32\], expected \[P, M, M\]"),
    ("kind-unknown", _set_attr("kind", "banana"), True,
     r"its attribute kind is 'banana', expected one of independent, coupled, detection"),
    ("scale-a-string", _set_attr("scale", "0.1"), True,
     r"its attribute scale is '0.1', expected a finite number"),
    ("history-not-a-list", _set_attr("history", "created"), True,
     r"its attribute history is 'created', expected a list of events"),
]


def _read_all(p: Path) -> None:
    open_store(p).read()


def _read_each_image(p: Path) -> None:
    st = open_store(p)
    for i in range(len(st)):
        st.read_image(i)
    st.read_coefficients()


def _iter_batches(p: Path) -> None:
    for _ in iter_batches(p, 4, seed=1):
        pass


def _iter_batches_subset(p: Path) -> None:  # sparse: one sample per chunk, read one by one
    for _ in iter_batches(p, 2, indices=[1, 9, 17, 25]):
        pass


def _focus_stack_dataset(p: Path) -> None:
    ds = FocusStackDataset(p)
    for i in range(len(ds)):
        ds[i]


def _resume(p: Path) -> None:
    generate_dataset(p, n_samples=N, resume=True, **KW)


READERS: dict[str, Callable[[Path], None]] = {
    "open_store-read": _read_all,
    "read_image": _read_each_image,
    "iter_batches": _iter_batches,
    "iter_batches-subset": _iter_batches_subset,
    "FocusStackDataset": _focus_stack_dataset,
    "resume": _resume,  # reads no old chunk: sees what opening sees (verify_store the rest)
}

CASES = [
    pytest.param(damage, reader, message, id=f"{name}-{rname}")
    for name, damage, at_open, message in DAMAGE
    for rname, reader in READERS.items()
    if at_open or rname != "resume"
]


@pytest.mark.parametrize(("damage", "reader", "message"), CASES)
def test_every_reader_refuses_a_damaged_store_in_one_line(store, damage, reader, message):
    damage(store)
    with pytest.raises(CorruptStoreError, match=message) as info:
        reader(store)
    text = str(info.value)
    assert isinstance(info.value, ValueError)  # the CLI prints a ValueError as one line
    assert "\n" not in text and text.startswith(f"dataset store {store} is damaged: ")
    assert info.value.path == store and info.value.key is not None
    if info.value.key == "zarr.json":  # the attributes: nothing to rebuild them from
        assert "restore" in text and "generate it again" in text
    else:
        assert f"`{REPAIR} {store}`" in text


@pytest.mark.parametrize(
    ("damage", "message"),
    [pytest.param(d, m, id=n) for n, d, at_open, m in DAMAGE if at_open],
)
def test_damage_seen_at_open_is_refused_by_open_store_itself(store, damage, message):
    damage(store)
    with pytest.raises(CorruptStoreError, match=message):
        open_store(store)


def test_damage_that_only_decoding_reveals_leaves_open_cheap(store):
    # opening stats the files; decoding is left to the reads (and verify_store)
    _truncate("coefficients/c/1/0/0", 10)(store)
    st = open_store(store)
    np.testing.assert_array_equal(st.read_coefficients(0, 8), open_store(store).read(0, 8)[1])
    with pytest.raises(CorruptStoreError, match=r"coefficients/c/1/0/0 \(samples 8-15\)"):
        st.read_coefficients(4, 20)  # a read across chunks names the one that fails


def test_a_chunk_deleted_after_opening_is_not_read_as_zeros(store):
    st = open_store(store)
    (store / "images/c/2/0/0/0").unlink()
    with pytest.raises(CorruptStoreError, match=r"images/c/2/0/0/0 \(samples 16-23\) is missing"):
        st.read_image(17)
    with pytest.raises(CorruptStoreError, match="is missing"):
        next(iter_batches(st, 30, shuffle=False))


def test_the_error_lists_further_damaged_chunks(store):
    for k in (1, 2):
        (store / f"images/c/{k}/0/0/0").unlink()
    (store / "coefficients/c/3/0/0").unlink()
    with pytest.raises(CorruptStoreError) as info:
        open_store(store)
    assert info.value.key == "images/c/1/0/0/0" and info.value.samples == (8, 16)
    assert "(also damaged: images/c/2/0/0/0, coefficients/c/3/0/0)" in str(info.value)


_CHILD = textwrap.dedent(
    """
    import sys
    from napari_reflao.datasets import CorruptStoreError, FocusStackDataset, iter_batches
    try:
        if sys.argv[2] == "iter":
            for _ in iter_batches(sys.argv[1], 4):
                pass
        else:
            ds = FocusStackDataset(sys.argv[1])
            for i in range(len(ds)):
                ds[i]
    except CorruptStoreError as exc:
        print(exc)
    """
)


@pytest.mark.parametrize("how", ["iter", "dataset"])
def test_a_failed_read_shuts_down_without_asyncio_noise(store, how):
    # a process that exits right after a failed read (the CLI) used to destroy zarr's tasks
    # still in flight: "Task was destroyed but it is pending!" on stderr, once a flood
    _break_inner_chunks(store)
    env = {**os.environ, "PYTHONWARNINGS": "error"}
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(store), how], capture_output=True, text=True,
        env=env, timeout=120, check=True,
    )
    assert "is damaged: chunk images/c/1/0/0/0 (samples 8-15) does not decode" in out.stdout
    assert out.stderr == ""  # no "Task was destroyed", no "Exception ignored", nothing


def test_a_failed_read_waits_for_the_tasks_it_left_in_flight(store, caplog):
    import asyncio
    import gc

    from zarr.core.sync import sync

    from napari_reflao.datasets._chunks import _settle_zarr

    async def leave_one_behind() -> asyncio.Future[None]:
        return asyncio.ensure_future(asyncio.sleep(0.2))  # as a failed gather leaves its others

    task = sync(leave_one_behind())
    _settle_zarr()
    assert task.done()
    _break_inner_chunks(store)
    for _ in range(3):
        with pytest.raises(CorruptStoreError, match="does not decode"):
            open_store(store).read(8, 16)
    gc.collect()
    assert not [r for r in caplog.records if r.name == "asyncio"]


# ----------------------------------------------------------------------------- good stays good
def test_a_store_killed_while_growing_still_opens_and_resumes(tmp_path, reference):
    # _grow resizes the arrays before it raises n_target: arrays longer than n_target are fine
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=20, chunk_size=CHUNK, **KW)
    st = open_store(path, writable=True)
    st._images.resize((N, 3, 32, 32))
    st._coefficients.resize((N, 2, J))  # killed here, before n_target = 30
    assert len(open_store(path)) == 20 and verify_store(path).ok
    generate_dataset(path, n_samples=N, resume=True, **KW)
    assert _data_files(path) == _data_files(reference)


def test_an_all_black_chunk_is_written_and_verifies(tmp_path):
    # zarr does not write a chunk equal to the fill value; a store writes it anyway, so a
    # counted chunk always has its file (a missing one always means lost data)
    path = tmp_path / "d.zarr"
    st = create_store(path, kind="independent", n_samples=8, n_modes=J, image_shape=(3, 4, 4),
                      seed=0, scale=0.1, chunk_size=4)
    st.append(np.zeros((4, 3, 4, 4), np.uint8), np.zeros((4, 2, J), np.float32))
    st.append(np.full((4, 3, 4, 4), 7, np.uint8), np.ones((4, 2, J), np.float32))
    assert (path / "images/c/0/0/0/0").is_file() and (path / "coefficients/c/0/0/0").is_file()
    images, coefficients = open_store(path).read()
    assert not images[:4].any() and not coefficients[:4].any()
    assert verify_store(path, labels=False).ok  # (hand-made labels: not what (seed, i) gives)


# ----------------------------------------------------------------------------- verify_store
def test_verify_store_reports_every_damaged_file(store, reference):
    good = verify_store(reference)
    assert good.ok and good.problems == [] and good.n_chunks == 4 and good.n_completed == N
    assert "30 samples in 4 chunks, all present and decoding" in good.summary()

    _delete("images/c/1/0/0/0")(store)
    _truncate("coefficients/c/1/0/0", 10)(store)
    _truncate("images/c/3/0/0/0", 1000)(store)
    progress: list[tuple[int, int]] = []
    report = verify_store(store, progress=lambda done, total: progress.append((done, total)))
    assert not report.ok and progress[-1] == (4, 4)
    assert [(p.key, p.chunk, p.samples) for p in report.problems] == [
        ("images/c/1/0/0/0", 1, (8, 16)),
        ("coefficients/c/1/0/0", 1, (8, 16)),
        ("images/c/3/0/0/0", 3, (24, 30)),
    ]
    assert report.problems[0].problem == "is missing"
    assert report.problems[1].problem.startswith("does not decode (RuntimeError: Zstd")
    assert report.bad_chunks() == [1, 3] and report.bad_chunks("coefficients") == [1]
    assert report.damaged_samples == 8 + 6
    d = json.loads(json.dumps(report.to_dict()))  # plain JSON for `reflao check --json`
    assert d["ok"] is False and d["bad_chunks"] == [1, 3] and d["damaged_samples"] == 14
    assert d["problems"][2] == {"key": "images/c/3/0/0/0", "array": "images", "chunk": 3,
                                "samples": [24, 30], "problem": d["problems"][2]["problem"]}
    assert d["repair"] == f"{REPAIR} {store}"
    line = report.summary()
    assert "\n" not in line and "damaged, 3 files (14 of 30 samples" in line
    with pytest.raises(CorruptStoreError, match=r"images/c/1/0/0/0 .*also damaged: "):
        report.raise_if_damaged()


def test_verify_store_reports_array_metadata_and_refuses_damaged_attributes(store):
    _set_meta("images/zarr.json", "data_type", "uint16")(store)
    report = verify_store(store)
    assert [p.key for p in report.problems] == ["images/zarr.json"]  # its chunks: not judged
    assert report.problems[0].chunk is None and "uint16" in report.problems[0].problem
    _set_attr("n_completed", 100)(store)
    with pytest.raises(CorruptStoreError, match="n_completed is 100"):
        verify_store(store)
    with pytest.raises(NotADatasetStoreError, match="does not exist"):
        verify_store(store.parent / "missing.zarr")


def test_verify_store_finds_samples_never_written_inside_a_shard(tmp_path):
    # a shard whose index marks a sample empty reads back zeros: what a store written without
    # write_empty_chunks (or a hand-made one) holds for an all-black sample
    import zarr

    path = tmp_path / "d.zarr"
    st = create_store(path, kind="independent", n_samples=4, n_modes=J, image_shape=(3, 4, 4),
                      seed=0, scale=0.1, chunk_size=4)
    images = np.full((4, 3, 4, 4), 9, np.uint8)
    images[2] = 0
    zarr.open_group(path, mode="r+")["images"][0:4] = images  # zarr's default: zeros unwritten
    st._coefficients[0:4] = np.ones((4, 2, J), np.float32)
    st._set_attrs(n_completed=4)
    report = verify_store(path, labels=False)  # hand-made labels: not what (seed, i) gives
    assert [p.key for p in report.problems] == ["images/c/0/0/0/0"]
    assert "lacks 1 of its samples (sample 2 first" in report.problems[0].problem


def test_verify_store_finds_coefficients_that_are_not_finite(tmp_path):
    path = tmp_path / "d.zarr"
    st = create_store(path, kind="independent", n_samples=4, n_modes=J, image_shape=(3, 4, 4),
                      seed=0, scale=0.1, chunk_size=4)
    st.append(np.ones((4, 3, 4, 4), np.uint8), np.ones((4, 2, J), np.float32))
    bad = np.ones((4, 2, J), np.float32)
    bad[3, 1, 2] = np.nan
    st._coefficients[0:4] = bad  # behind append's back (append refuses NaN)
    report = verify_store(path)
    assert report.problems[0].key == "coefficients/c/0/0/0"
    assert "NaN or inf coefficients (sample 3 first)" in report.problems[0].problem


# ----------------------------------------------------------------------------- repair
def _repair_by_resume(p: Path) -> Any:
    return generate_dataset(p, n_samples=N, resume=True, repair=True, **KW)


@pytest.mark.parametrize("repair", [_repair_by_resume, repair_store],
                         ids=["generate_dataset-resume-repair", "repair_store"])
def test_repair_rerenders_exactly_the_lost_chunks_byte_for_byte(store, reference, repair):
    _delete("images/c/1/0/0/0")(store)  # a whole chunk's stacks
    _delete("coefficients/c/3/0/0")(store)  # the partial last chunk's labels
    untouched = {rel: (store / rel).stat().st_mtime_ns
                 for rel in ("images/c/0/0/0/0", "images/c/3/0/0/0", "coefficients/c/1/0/0")}
    report = repair(store)
    assert report.repaired_chunks == [1, 3] and report.n_repaired == 8 + 6
    assert report.repaired_metadata == [] and report.n_generated == 0
    assert _data_files(store) == _data_files(reference)  # byte for byte
    for rel, mtime in untouched.items():  # good chunks and a chunk's good array: not rewritten
        assert (store / rel).stat().st_mtime_ns == mtime, rel
    assert verify_store(store).ok
    assert open_store(store).attrs["history"][-1]["event"] == "repaired"
    again = repair(store)
    assert again.repaired_chunks == []  # nothing left to do


def test_repair_rebuilds_damaged_array_metadata_and_decoding_chunks(store, reference):
    _set_meta("images/zarr.json", "data_type", "uint16")(store)
    _delete("coefficients/zarr.json")(store)
    _truncate("coefficients/c/0/0/0", 10)(store)
    _truncate("images/c/2/0/0/0", 1000)(store)
    report = repair_store(store)
    assert report.repaired_metadata == ["images", "coefficients"]
    assert report.repaired_chunks == [0, 2]
    assert _data_files(store) == _data_files(reference)


def test_repair_never_rerenders_a_store_made_another_way(store):
    _delete("images/c/1/0/0/0")(store)
    before = _data_files(store)
    with pytest.raises(ValueError, match=r"cannot resume .*its seed is 7 but 8 was asked"):
        generate_dataset(store, n_samples=N, resume=True, repair=True, **{**KW, "seed": 8})
    assert _data_files(store) == before
    with pytest.raises(ValueError, match="use it with resume=True"):
        generate_dataset(store, n_samples=N, repair=True, **KW)


def test_repair_of_an_interrupted_store_then_finishes_it(tmp_path, reference):
    path = tmp_path / "d.zarr"

    def interrupt(done: int, total: int) -> None:
        if done >= 16:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(path, n_samples=N, chunk_size=CHUNK, progress=interrupt, **KW)
    _delete("images/c/0/0/0/0")(path)
    report = repair_store(path)  # repairs, does not finish
    assert report.repaired_chunks == [0] and len(open_store(path)) == 16
    _delete("coefficients/c/1/0/0")(path)
    report = generate_dataset(path, n_samples=N, resume=True, repair=True, **KW)
    assert report.repaired_chunks == [1] and report.n_generated == 14
    assert _data_files(path) == _data_files(reference)


def test_repair_store_needs_the_microscope_for_a_devices_store(store):
    _set_attr("backend", "devices")(store)
    with pytest.raises(ValueError, match=r"acquired on a microscope .*pass acquisition="):
        repair_store(store)


# ----------------------------------------------------------------------------- overwrite
def _siblings(path: Path) -> list[str]:
    """What lies beside the store, but the store and its lock file (which stays, by design)."""
    own = (path.name, f".{path.name}.lock")
    return sorted(p.name for p in path.parent.iterdir() if p.name not in own)


def _render_fails(*args: Any, **kwargs: Any) -> Any:
    raise KeyboardInterrupt  # Ctrl-C while the first chunk renders


@pytest.mark.parametrize(
    "failure",
    ["phases-the-pupil-cannot-sample", "interrupted-in-the-first-chunk", "bad-n_modes"],
)
def test_a_failed_overwrite_leaves_the_old_store_intact(store, reference, monkeypatch, failure):
    before = _data_files(store)
    others = _siblings(store)
    if failure == "phases-the-pupil-cannot-sample":  # the issue's --scale 5 --pupil-size 32
        with pytest.raises(ValueError, match=r"phase changes by .* \(limit pi\)"):
            generate_dataset(store, n_samples=N, overwrite=True, **{**KW, "scale": 5.0})
    elif failure == "interrupted-in-the-first-chunk":
        monkeypatch.setattr(render_module, "_render_chunk", _render_fails)
        with pytest.raises(KeyboardInterrupt):
            generate_dataset(store, n_samples=N, overwrite=True, **{**KW, "seed": 1})
    else:
        with pytest.raises(ValueError, match="n_modes"):
            generate_dataset(store, n_samples=N, overwrite=True, **{**KW, "n_modes": 1})
    assert _data_files(store) == before and verify_store(store).ok
    assert open_store(store).attrs["seed"] == 7
    assert _siblings(store) == others  # nothing left beside it


def test_an_overwrite_takes_the_old_stores_place_after_its_first_chunk(store, reference):
    def interrupt(done: int, total: int) -> None:
        if done >= CHUNK:
            raise KeyboardInterrupt

    others = _siblings(store)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(store, n_samples=N, chunk_size=CHUNK, overwrite=True, progress=interrupt,
                         **{**KW, "seed": 1})
    st = open_store(store)  # the new store, with what was reported, resumable as any other
    assert st.attrs["seed"] == 1 and len(st) == CHUNK and _siblings(store) == others
    generate_dataset(store, n_samples=N, resume=True, **{**KW, "seed": 1})
    assert len(open_store(store)) == N and verify_store(store).ok
    generate_dataset(store, n_samples=N, chunk_size=CHUNK, overwrite=True, **KW)
    assert _data_files(store) == _data_files(reference) and _siblings(store) == others


def test_an_overwrite_removes_what_a_killed_overwrite_left_beside_the_store(store):
    stale = store.parent / f".{store.name}.new-999999999"  # no such process
    shutil.copytree(store, stale)
    generate_dataset(store, n_samples=CHUNK, chunk_size=CHUNK, overwrite=True, **KW)
    assert not stale.exists() and len(open_store(store)) == CHUNK


def test_a_store_lost_between_the_swaps_renames_is_pointed_at(tmp_path, store):
    # killed between the two renames of a swap (microseconds): both stores are whole, beside
    aside = store.parent / f".{store.name}.old-123"
    store.rename(aside)
    with pytest.raises(NotADatasetStoreError, match=r"does not exist \(an interrupted "
                       r"--overwrite left .*\.d\.zarr\.old-123"):
        open_store(store)
