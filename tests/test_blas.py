"""napari_reflao._blas: one BLAS thread inside the block, the original count restored after."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from napari_reflao._blas import _blas, _take_control, one_blas_thread


def _threads() -> list[int]:
    return [lib["num_threads"] for lib in _blas().info()]


@pytest.fixture
def two_threads():
    if not _blas().info():
        pytest.fail("threadpoolctl finds no BLAS library behind numpy")
    _take_control()
    limiter = _blas().limit(limits=2)
    yield
    _take_control()
    limiter.restore_original_limits()


def test_one_thread_inside_and_restored_after(two_threads):
    assert set(_threads()) == {2}
    with one_blas_thread():
        assert set(_threads()) == {1}
        with one_blas_thread():  # nested
            assert set(_threads()) == {1}
        assert set(_threads()) == {1}
        a = np.ones((64, 64))
        assert np.allclose(a @ a, 64.0)
    assert set(_threads()) == {2}


def test_overlapping_entries_from_threads_restore_the_original(two_threads):
    inside = threading.Barrier(4)
    leave = threading.Event()
    seen: list[set[int]] = []

    def worker() -> None:
        with one_blas_thread():
            inside.wait()
            leave.wait(5)
            seen.append(set(_threads()))

    workers = [threading.Thread(target=worker) for _ in range(3)]
    for w in workers:
        w.start()
    inside.wait()  # all three are inside
    leave.set()
    for w in workers:
        w.join()
    assert seen == [{1}, {1}, {1}]
    assert set(_threads()) == {2}


def test_a_worker_thread_limits_after_the_main_thread_did(two_threads):
    # threadpoolctl lets only one thread set OpenBLAS limits unless it is taken over
    seen: list[set[int]] = []

    def worker() -> None:
        with one_blas_thread():
            seen.append(set(_threads()))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == [{1}]
    assert set(_threads()) == {2}


def test_an_exception_inside_still_restores(two_threads):
    with pytest.raises(RuntimeError), one_blas_thread():
        raise RuntimeError("boom")
    assert set(_threads()) == {2}
