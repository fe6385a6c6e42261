"""One writer at a time per store (issue 30, class E): a second run is refused, naming the first.

The race is run for real: two processes, each looping over the same rounds, start each round's
``generate_dataset(..., resume=True)`` on one store together (released by one file, each after
its own random delay of 0-4 ms), one growing it to 8 samples, the other to 12. Whatever the
interleaving, every round ends with a sound store byte-identical to a serial run of the
samples it counts; a run is refused only by the lock or by "can only grow".
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from typing import TYPE_CHECKING, Any

import pytest

from napari_reflao.cli import main
from napari_reflao.datasets import (
    StoreLockedError,
    generate_dataset,
    open_store,
    verify_store,
)
from napari_reflao.datasets._lock import lock_path, store_lock
from napari_reflao.optics import OpticalParams

if TYPE_CHECKING:
    from pathlib import Path

TINY = OpticalParams(pupil_size_px=32, camera_size_px=32)
KW: dict[str, Any] = {"kind": "independent", "scale": 0.1, "seed": 7, "n_modes": 6,
                      "params": TINY, "chunk_size": 4}


def _data_files(path: Path) -> dict[str, bytes]:
    return {
        str(f.relative_to(path)): f.read_bytes()
        for array in ("images", "coefficients")
        for f in sorted((path / array).rglob("*"))
        if f.is_file()
    }


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid  # reaped: no such process now (pids are not reused this fast)


def test_a_second_writer_is_refused_naming_the_first(tmp_path):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=4, **KW)
    before = _data_files(path)
    with store_lock(path, what="reflao simulate --resume (test)"):
        with pytest.raises(StoreLockedError) as err:
            generate_dataset(path, n_samples=8, resume=True, **KW)
    text = str(err.value)
    assert f"process {os.getpid()} on host {socket.gethostname()}, started 20" in text
    assert "(reflao simulate --resume (test))" in text and str(lock_path(path)) in text
    assert "\n" not in text
    assert _data_files(path) == before and len(open_store(path)) == 4
    generate_dataset(path, n_samples=8, resume=True, **KW)  # released: the run goes on
    assert len(open_store(path)) == 8


def test_the_cli_refuses_in_one_line_exit_2(tmp_path, capsys):
    path = tmp_path / "d.zarr"
    argv = ["simulate", "--kind", "independent", "-n", "4", "--modes", "6", "--pupil-size", "32",
            "--camera-size", "32", "--scale", "0.1", "--out", str(path)]
    with store_lock(path):
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is being written by process" in err
    assert not path.exists()  # not even created


def test_a_lock_left_by_a_dead_process_is_no_lock(tmp_path):
    # flock dies with its holder: the file (with the dead holder's details) stays, and is free
    path = tmp_path / "d.zarr"
    info = {"pid": _dead_pid(), "host": socket.gethostname(), "started": "2026-01-01T00:00:00"}
    lock_path(path).write_text(json.dumps(info))
    generate_dataset(path, n_samples=4, **KW)
    assert verify_store(path).ok


def test_a_lock_held_for_a_dead_holder_says_so(tmp_path):
    # the recorded holder is dead but the lock is held (a process it started inherited the
    # file): the message says so and how to find the one holding it
    path = tmp_path / "d.zarr"
    file = lock_path(path)
    fd = os.open(file, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        dead = _dead_pid()
        os.write(fd, json.dumps({"pid": dead, "host": socket.gethostname(),
                                 "started": "2026-01-01T00:00:00"}).encode())
        with pytest.raises(StoreLockedError, match=rf"process {dead} is no longer running, so a "
                           rf"process it started still holds the lock: find it with `fuser "):
            generate_dataset(path, n_samples=4, **KW)
    finally:
        os.close(fd)
    assert not path.exists()


def test_overwrite_and_repair_take_the_lock_too(tmp_path):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=4, **KW)
    with store_lock(path):
        for extra in ({"overwrite": True}, {"resume": True, "repair": True}):
            with pytest.raises(StoreLockedError):
                generate_dataset(path, n_samples=8, **KW, **extra)
    assert len(open_store(path)) == 4


def test_another_spelling_of_the_path_shares_the_lock(tmp_path):
    path = tmp_path / "d.zarr"
    generate_dataset(path, n_samples=4, **KW)
    (tmp_path / "link.zarr").symlink_to(path)
    with store_lock(tmp_path / "sub" / ".." / "d.zarr"):
        with pytest.raises(StoreLockedError):
            generate_dataset(tmp_path / "link.zarr", n_samples=8, resume=True, **KW)


_RACER = textwrap.dedent("""
    import json, os, random, sys, time
    from pathlib import Path
    from napari_reflao.datasets import StoreLockedError, generate_dataset
    from napari_reflao.optics import OpticalParams

    root, n, rounds, me = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    kw = dict(kind="independent", scale=0.1, seed=7, n_modes=6, chunk_size=4,
              params=OpticalParams(pupil_size_px=32, camera_size_px=32))
    rng = random.Random(n)
    for r in range(rounds):
        (root / f"ready-{r}-{me}").touch()
        while not (root / f"go-{r}").exists():
            time.sleep(0.0005)
        time.sleep(rng.uniform(0, 0.004))
        try:
            generate_dataset(root / f"s{r}.zarr", n_samples=n, resume=True, **kw)
            out = "ok"
        except StoreLockedError as e:
            out = "locked: " + str(e)
        except ValueError as e:
            out = "refused: " + str(e)
        tmp = root / f".result-{r}-{me}"
        tmp.write_text(out)
        tmp.rename(root / f"result-{r}-{me}")  # whole when it appears
""")


def test_two_runs_racing_on_one_store_never_damage_it(tmp_path):
    rounds = 12
    serial = {}
    for n in (8, 12):
        serial[n] = tmp_path / f"serial-{n}.zarr"
        generate_dataset(serial[n], n_samples=n, **KW)
    racers = [subprocess.Popen([sys.executable, "-c", _RACER, str(tmp_path), str(n),
                                str(rounds), name])
              for n, name in ((8, "a"), (12, "b"))]
    try:
        for r in range(rounds):
            deadline = time.monotonic() + 120
            while not all((tmp_path / f"ready-{r}-{m}").exists() for m in "ab"):
                assert time.monotonic() < deadline and all(p.poll() is None for p in racers)
                time.sleep(0.002)
            (tmp_path / f"go-{r}").touch()
            while not all((tmp_path / f"result-{r}-{m}").exists() for m in "ab"):
                assert time.monotonic() < deadline
                assert all(p.poll() in (None, 0) for p in racers)
                time.sleep(0.002)
            a, b = ((tmp_path / f"result-{r}-{m}").read_text() for m in "ab")
            for text in (a, b):
                assert text == "ok" or text.startswith("locked: ") \
                    or "a dataset can only grow" in text, text
            assert "ok" in (a, b)
            store = tmp_path / f"s{r}.zarr"
            report = verify_store(store)
            assert report.ok, report.summary()
            n = len(open_store(store))
            assert n in (8, 12) and open_store(store).n_target == n
            assert _data_files(store) == _data_files(serial[n])
    except BaseException:
        for p in racers:  # they would wait for the next round forever
            p.kill()
            p.wait(30)
        raise
    for p in racers:
        p.wait(120)
    assert [p.returncode for p in racers] == [0, 0]
