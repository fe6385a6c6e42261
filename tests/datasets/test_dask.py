"""Generation on Dask workers (issue 29 item 1): byte-identical to a serial run, resumable.

The workers run in this process (``LocalCluster(processes=False)``) unless a test needs a worker
process to kill; a task that fails or blocks is made with a monkeypatched renderer, which the
in-process workers share with the test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from typing import TYPE_CHECKING, Any

import distributed  # the [dask] extra, which setup.sh --test installs
import numpy as np
import pytest

from napari_reflao.cli import main
from napari_reflao.datasets import (
    StoreLockedError,
    generate_dataset,
    open_store,
    repair_store,
    verify_store,
)
from napari_reflao.datasets import _dask as dask_module
from napari_reflao.datasets import _render as render_module
from napari_reflao.datasets._lock import store_lock
from napari_reflao.optics import OpticalParams

if TYPE_CHECKING:
    from pathlib import Path

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
J = 6
KW: dict[str, Any] = {"kind": "independent", "scale": 0.1, "seed": 7, "n_modes": J,
                      "params": TINY}
N, CHUNK = 30, 4  # 8 chunks, the last one partial
CLI_TINY = ["--kind", "independent", "--modes", "6", "--pupil-size", "32", "--camera-size",
            "32", "--scale", "0.1", "--seed", "7", "--chunk-size", str(CHUNK)]


def _data_files(path: Path) -> dict[str, bytes]:
    """Every file of the two arrays (chunks and array metadata), by relative path."""
    return {
        str(f.relative_to(path)): f.read_bytes()
        for array in ("images", "coefficients")
        for f in sorted((path / array).rglob("*"))
        if f.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The serial run: 30 samples in chunks of 4 (camera noise on)."""
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    generate_dataset(path, n_samples=N, chunk_size=CHUNK, **KW)
    return path


@pytest.fixture(scope="module")
def cluster():
    """Two workers of one thread each, in this process, reachable over tcp."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp", dashboard_address=":0",
                                  silence_logs=50) as c:
        yield c


@pytest.fixture
def client(cluster):
    with distributed.Client(cluster) as c:
        yield c


def test_a_store_rendered_on_two_workers_is_byte_identical_to_a_serial_one(
    tmp_path, reference, client
):
    seen: list[tuple[int, int]] = []
    report = generate_dataset(tmp_path / "d.zarr", n_samples=N, chunk_size=CHUNK,
                              scheduler=client, progress=lambda d, t: seen.append((d, t)), **KW)
    assert _data_files(tmp_path / "d.zarr") == _data_files(reference)
    assert verify_store(tmp_path / "d.zarr").ok and report.n_generated == N
    assert seen == [(0, N), *((min(k, N), N) for k in range(CHUNK, N + CHUNK, CHUNK))]


def test_a_chunk_that_fails_stops_the_run_keeping_the_chunks_before_and_resume_completes(
    tmp_path, reference, client, monkeypatch
):
    real = render_module._render_chunk
    failed: list[int] = []

    def fails_once_at_sample_12(models, coeffs, first_index, *args):
        if first_index == 12 and not failed:
            failed.append(first_index)
            raise ValueError("test: the chunk at sample 12 fails on its first try")
        return real(models, coeffs, first_index, *args)

    monkeypatch.setattr(render_module, "_render_chunk", fails_once_at_sample_12)
    path = tmp_path / "d.zarr"
    with pytest.raises(ValueError, match="fails on its first try"):
        generate_dataset(path, n_samples=N, chunk_size=CHUNK, scheduler=client, **KW)
    kept = len(open_store(path))
    assert failed == [12] and kept == 12  # written in order: everything before it is kept
    report = generate_dataset(path, n_samples=N, scheduler=client, resume=True, **KW)
    assert report.start == 12 and len(open_store(path)) == N
    assert _data_files(path) == _data_files(reference) and verify_store(path).ok


def test_a_worker_process_killed_mid_run_costs_only_its_chunk(tmp_path, reference):
    # real worker processes: the one killed dies with its task, and the scheduler gives the
    # task to the other (or to the restarted one); the store comes out byte-identical
    path = tmp_path / "d.zarr"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", silence_logs=50) as cluster, \
            distributed.Client(cluster) as client:
        pids = client.run(os.getpid)
        killed: list[int] = []

        def kill_one_after_the_first_chunk(done: int, total: int) -> None:
            if done >= CHUNK and not killed:
                pid = next(iter(pids.values()))
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        generate_dataset(path, n_samples=N, chunk_size=CHUNK, scheduler=client,
                         progress=kill_one_after_the_first_chunk, **KW)
    assert killed
    assert _data_files(path) == _data_files(reference) and verify_store(path).ok


_CLIENT = textwrap.dedent("""
    import sys
    from napari_reflao.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_a_client_killed_mid_run_loses_only_unwritten_chunks_and_resume_completes(
    tmp_path, reference, cluster, monkeypatch
):
    # `reflao simulate --scheduler tcp://...` in another process, SIGKILLed while the chunk at
    # sample 16 is held on a worker (here): the store keeps the 16 samples written before it,
    # its lock dies with the process, and --resume finishes it byte for byte
    real = render_module._render_chunk
    hold = threading.Event()

    def blocks_at_sample_16(models, coeffs, first_index, *args):
        if first_index == 16:
            hold.wait(60)
        return real(models, coeffs, first_index, *args)

    monkeypatch.setattr(render_module, "_render_chunk", blocks_at_sample_16)
    path = tmp_path / "d.zarr"
    argv = ["simulate", *CLI_TINY, "-n", str(N), "--out", str(path),
            "--scheduler", cluster.scheduler_address]
    err = tmp_path / "stderr.txt"
    with err.open("wb") as f:
        proc = subprocess.Popen([sys.executable, "-c", _CLIENT, *argv],
                                stdout=subprocess.DEVNULL, stderr=f)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                done = json.loads((path / "zarr.json").read_text())["attributes"]["n_completed"]
            except (OSError, ValueError, KeyError):
                done = 0
            if done >= 16:
                break
            assert proc.poll() is None, err.read_text()
            time.sleep(0.05)
        assert done == 16
        proc.kill()
        proc.wait(30)
    finally:
        hold.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    assert len(open_store(path)) == 16
    assert main(["simulate", *CLI_TINY, "-n", str(N), "--out", str(path), "--resume",
                 "--scheduler", cluster.scheduler_address, "--json"]) == 0
    assert _data_files(path) == _data_files(reference) and verify_store(path).ok


def test_the_cli_runs_a_local_cluster_of_n_worker_processes(tmp_path, reference, capsys):
    path = tmp_path / "d.zarr"
    assert main(["simulate", *CLI_TINY, "-n", str(N), "--out", str(path),
                 "--scheduler", "local:2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_completed"] == N and out["n_generated"] == N
    assert _data_files(path) == _data_files(reference)
    assert main(["check", str(path)]) == 0
    assert "all present and decoding" in capsys.readouterr().out


def test_a_repair_renders_the_lost_chunks_on_the_workers(tmp_path, reference, client):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=N, chunk_size=CHUNK, **KW)
    (path / "images" / "c" / "2" / "0" / "0" / "0").unlink()
    report = repair_store(path, scheduler=client)
    assert report.repaired_chunks == [2]
    assert _data_files(path) == _data_files(reference) and verify_store(path).ok


def test_the_dask_path_holds_the_same_lock(tmp_path, client):
    path = tmp_path / "d.zarr"
    with store_lock(path):
        with pytest.raises(StoreLockedError, match=rf"being written by process {os.getpid()}"):
            generate_dataset(path, n_samples=N, chunk_size=CHUNK, scheduler=client, **KW)
    assert not path.exists()


@pytest.mark.parametrize(
    ("scheduler", "message"),
    [
        ("local:0", "local:N needs N >= 1"),
        ("lokal:2", "scheduler must be 'local', 'local:N'"),
        ("tcp://127.0.0.1:1", "cannot reach the Dask scheduler at tcp://127.0.0.1:1"),
    ],
)
def test_a_bad_scheduler_is_one_line_and_exit_2_with_nothing_written(
    tmp_path, capsys, scheduler, message
):
    path = tmp_path / "d.zarr"
    assert main(["simulate", *CLI_TINY, "-n", "8", "--out", str(path),
                 "--scheduler", scheduler]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not path.exists()


def test_devices_cannot_go_to_dask(tmp_path):
    with pytest.raises(ValueError, match=r"a microscope .* is one machine"):
        generate_dataset(tmp_path / "d.zarr", kind="independent", n_samples=4,
                         acquisition=object(), scheduler="local:2")


def test_without_distributed_the_error_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    path = tmp_path / "d.zarr"
    assert main(["simulate", *CLI_TINY, "-n", "8", "--out", str(path),
                 "--scheduler", "local:2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install "napari-reflao[dask]"' in err
    assert not path.exists()


def test_a_worker_with_other_versions_is_refused():
    # every task compares the worker's napari-reflao and numpy with the client's (a different
    # numpy may round differently: the store would not be byte-identical)
    with pytest.raises(ValueError, match=r"runs napari-reflao .* the client napari-reflao "
                       r"0\.0-other .* install the same versions"):
        dask_module._render_task("x", None, 0, np.zeros((1, 2, J), np.float32), (3, 32, 32),
                                 ("0.0-other", np.__version__))


@pytest.mark.parametrize(
    ("given", "form"),
    [("local", ("local", None)), ("local:3", ("local", 3)), (" local:1 ", ("local", 1)),
     ("tcp://10.0.0.5:8786", ("address", "tcp://10.0.0.5:8786")),
     ("tls://head:8786", ("address", "tls://head:8786"))],
)
def test_the_scheduler_forms(given, form):
    assert dask_module.parse_scheduler(given) == form
