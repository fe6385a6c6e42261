"""What napari-reflao refuses (issue 13): read this file as the list.

Each section is one class of bad input, and each test is parametrised over its examples, so a
new example is one more line in a list.

- SLM frames: anything but uint8 grey levels (or integers 0..255, converted exactly) of the
  SLM's shape is refused, on every path to the SLM -- ``core.setSLMImage`` (which casts before
  the device sees the frame), the device itself, the Meadowlark device, the simulated bench,
  ``Microscope.display_frame`` -- and so is a uniform grey level outside 0..255. Any number of
  Zernike modes draws the reference frame to within one grey level.
- Resource limits: a model file that declares an impossible network, a pupil grid that cannot
  fit in memory, a huge or garbage config, text in the wrong encoding -- refused before anything
  is allocated, with a bounded message naming the file, the field or line, and the limit.
- Command-line errors: every error a user can cause is one line ``reflao <cmd>: error: ...`` and
  exit code 2 (no traceback); a bug says it is one (exit 1); ``--debug`` / ``REFLAO_DEBUG=1``
  print the traceback; Ctrl-C is 130.

(Dataset stores -- missing or corrupt chunks, edited metadata -- are in
``tests/datasets/test_bad_stores.py``.)
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import re
import tracemalloc
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from pymmcore_plus.experimental.unicore import UniMMCore

from napari_reflao.cli import main
from napari_reflao.devices import ConfigError, SimulatedSLM, validate_config
from napari_reflao.devices import _config as config_module
from napari_reflao.optics import ForwardModel, InsufficientMemoryError, OpticalParams, Sample
from napari_reflao.slm import (
    FastPatternRenderer,
    PatternRenderer,
    SLMGeometry,
    SLMLayout,
    check_frame,
    frame_from_coefficients,
)
from napari_reflao.slm import _fast as fast_module

if TYPE_CHECKING:
    from collections.abc import Callable

SIM_CFG = Path(__file__).parents[1] / "mm_config" / "reflao_sim.cfg"
SHAPE = (1152, 1920)
TINY_OPTICS = ["--modes", "6", "--pupil-size", "32", "--camera-size", "32", "--scale", "0.1"]


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# =============================================================================================
# SLM frames (class 4)
# =============================================================================================
BAD_FRAMES: list[tuple[str, Callable[[], np.ndarray], str]] = [
    ("float 300.7 (was shown as 44)", lambda: np.full(SHAPE, 300.7),
     "uint8 grey levels, got dtype float64"),
    ("a phase map in radians", lambda: np.full(SHAPE, 3.14, np.float32),
     "uint8 grey levels, got dtype float32"),
    ("uint16 1000 (was shown as 232)", lambda: np.full(SHAPE, 1000, np.uint16),
     "0..255, got uint16 values 1000..1000"),
    ("negative integers", lambda: np.full(SHAPE, -1, np.int64),
     "0..255, got int64 values -1..-1"),
    ("bool", lambda: np.ones(SHAPE, bool), "got dtype bool"),
    ("complex", lambda: np.ones(SHAPE, complex), "got dtype complex128"),
    ("wrong shape", lambda: np.zeros((1080, 1920), np.uint8),
     r"shape \(1080, 1920\), expected \(1152, 1920\)"),
]

GOOD_FRAMES: list[tuple[str, Callable[[], np.ndarray], int]] = [
    ("uint8", lambda: np.full(SHAPE, 9, np.uint8), 9),
    ("int64 0..255, converted exactly", lambda: np.full(SHAPE, 255, np.int64), 255),
    ("uint16 0..255, converted exactly", lambda: np.full(SHAPE, 17, np.uint16), 17),
]


class _FakeBlink:
    """Stands in for the Meadowlark Blink SDK's C wrapper: a board that accepts every write."""

    def __init__(self) -> None:
        self.written: list[int] = []
        self.Get_last_error_message = lambda: b"ok"

    def Create_SDK(self, bits, n_boards, ok, *rest):
        n_boards._obj.value, ok._obj.value = 1, 0

    def Get_image_width(self, board):
        return 1920

    def Get_image_height(self, board):
        return 1152

    def Load_LUT_file(self, board, path):
        pass

    def Write_image(self, board, ptr, size, *rest):
        self.written.append(int(np.ctypeslib.as_array(ptr, shape=(size.value,))[0]))
        return 0

    def ImageWriteComplete(self, board, timeout):
        pass

    def Delete_SDK(self):
        pass


@pytest.fixture(scope="module")
def sim_core():
    core = UniMMCore()
    core.loadSystemConfiguration(str(SIM_CFG))
    core.setProperty("Bench", "StackSize_px", 64)
    core.setProperty("Bench", "PupilSize_px", 64)
    core.setProperty("SLM", "SettleTime_ms", 0.0)
    yield core
    core.unloadAllDevices()


@pytest.fixture(scope="module")
def meadowlark_core():
    from napari_reflao.devices import _meadowlark

    mp = pytest.MonkeyPatch()
    mp.setattr(_meadowlark, "find_blink_sdk", lambda path="": "Blink_C_wrapper")
    mp.setattr(ctypes, "CDLL", lambda path: _FakeBlink())
    core = UniMMCore()
    core.loadDevice("SLM", "napari_reflao.devices", "MeadowlarkSLM")
    core.initializeDevice("SLM")
    core.setSLMDevice("SLM")
    mp.undo()
    yield core
    core.unloadAllDevices()


@pytest.fixture(scope="module")
def scope():
    from napari_reflao.acquisition import from_config

    scope = from_config(SIM_CFG)
    scope.core.setProperty("Bench", "StackSize_px", 64)
    scope.core.setProperty("Bench", "PupilSize_px", 64)
    scope.core.setProperty("Bench", "Noise", "Off")
    scope.core.setProperty("SLM", "SettleTime_ms", 0.0)
    yield scope
    scope.close()


def _show_through(path: str, request: pytest.FixtureRequest) -> Callable[[np.ndarray], Any]:
    """A function showing a frame by one path to an SLM, and the frame that path then shows."""
    if path in ("core.setSLMImage (simulated)", "core.setSLMImage (Meadowlark)"):
        fixture = "sim_core" if "simulated" in path else "meadowlark_core"
        core = request.getfixturevalue(fixture)

        def show(frame: np.ndarray) -> np.ndarray:
            core.setSLMImage("SLM", frame)
            core.displaySLMImage("SLM")
            return core.getSLMImage("SLM")

        return show
    if path == "SLM device set_image":
        slm = SimulatedSLM()

        def load(frame: np.ndarray) -> np.ndarray:
            slm.set_image(frame)
            return slm.get_image()

        return load
    if path == "Microscope.display_frame":
        scope = request.getfixturevalue("scope")

        def display(frame: np.ndarray) -> np.ndarray:
            scope.display_frame(frame)
            return scope.core.getSLMImage(scope.slm)

        return display
    assert path == "check_frame"
    return lambda frame: check_frame(frame, SHAPE)


SLM_PATHS = [
    "core.setSLMImage (simulated)",
    "core.setSLMImage (Meadowlark)",
    "SLM device set_image",
    "Microscope.display_frame",
    "check_frame",
]


@pytest.mark.parametrize("path", SLM_PATHS)
@pytest.mark.parametrize(("frame", "message"), [(f, m) for _, f, m in BAD_FRAMES],
                         ids=[name for name, _, _ in BAD_FRAMES])
def test_every_path_to_the_slm_refuses_a_frame_it_cannot_show_as_is(
    path: str, frame: Callable[[], np.ndarray], message: str, request: pytest.FixtureRequest
) -> None:
    show = _show_through(path, request)
    with pytest.raises(ValueError, match=message):
        show(frame())


@pytest.mark.parametrize("path", SLM_PATHS)
@pytest.mark.parametrize(("frame", "level"), [(f, v) for _, f, v in GOOD_FRAMES],
                         ids=[name for name, _, _ in GOOD_FRAMES])
def test_every_path_to_the_slm_shows_grey_levels_exactly(
    path: str, frame: Callable[[], np.ndarray], level: int, request: pytest.FixtureRequest
) -> None:
    shown = _show_through(path, request)(frame())
    assert shown.dtype == np.uint8 and shown.shape == SHAPE
    assert np.all(shown == level)


@pytest.mark.parametrize("slm", ["sim_core", "meadowlark_core"])
@pytest.mark.parametrize("args", [(300,), (300.7,), (-1,), (12.5,), (True,), (1, 2, 300)],
                         ids=["300", "300.7", "-1", "12.5", "True", "rgb 300"])
def test_a_uniform_grey_level_outside_0_255_is_refused(
    slm: str, args: tuple[Any, ...], request: pytest.FixtureRequest
) -> None:
    core = request.getfixturevalue(slm)
    core.setSLMImage("SLM", np.full(SHAPE, 5, np.uint8))
    with pytest.raises(ValueError, match=r"grey level must be an integer in 0\.\.255"):
        core.setSLMPixelsTo("SLM", *args)
    assert np.all(core.getSLMImage("SLM") == 5)  # what was loaded is kept
    core.setSLMPixelsTo("SLM", 7)
    assert np.all(core.getSLMImage("SLM") == 7)


SMALL_LAYOUT = SLMLayout(
    width_px=256, height_px=160, exc=SLMGeometry(64, 80, 60),
    det=SLMGeometry(60, 82, 58, rotation_deg=20, flip_x=True),
)


@pytest.mark.parametrize(
    ("n_modes", "layout", "drawn"),
    [
        (28, SLMLayout(), "float32"),  # the fast path, as before
        (28, SMALL_LAYOUT, "float32"),
        (66, SMALL_LAYOUT, "float64"),  # a small pupil: float32 would cancel
        (100, SMALL_LAYOUT, "float64"),  # was: RuntimeError: polynomial pattern fit failed
        (100, SMALL_LAYOUT, "reference"),  # where no exact fit exists: the reference basis
    ],
    ids=["28 modes", "28 modes, small SLM", "66 modes", "100 modes", "100 modes, reference"],
)
def test_any_number_of_modes_draws_the_reference_frame_within_one_grey_level(
    n_modes: int, layout: SLMLayout, drawn: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    if drawn == "reference":  # a fit the polynomial form cannot make exactly: the fallback
        monkeypatch.setattr(fast_module, "_FIT_MAX_ERROR_GREY", 0.0)
        fast_module._half_plan.cache_clear()
    try:
        rng = np.random.default_rng(n_modes)
        exc, det = rng.standard_normal(n_modes), 0.3 * rng.standard_normal(n_modes)
        renderer = FastPatternRenderer(layout, n_modes)
        frame = renderer.frame(exc, det)
        plan = renderer._plan("exc")
        assert ("reference" if plan is None else str(plan[1].dtype)) == drawn
        ref = PatternRenderer(layout, n_modes).frame(exc, det)
    finally:
        fast_module._half_plan.cache_clear()
    d = (frame.astype(int) - ref.astype(int)) % 256
    d = np.minimum(d, 256 - d)  # grey levels wrap
    assert d.max() <= 1
    assert (d > 0).mean() < 0.02


def test_the_microscope_displays_100_modes(scope) -> None:
    exc, det = np.zeros(100), np.zeros(100)
    exc[[3, 56, 99]] = (0.5, 0.3, -0.2)  # Z4, Z57, Z100
    det[[5, 90]] = (0.4, 0.2)
    scope.display(exc, det)  # was: RuntimeError: polynomial pattern fit failed
    shown = scope.core.getSLMImage(scope.slm)
    ref = frame_from_coefficients(exc, det, scope.layout)
    d = (shown.astype(int) - ref.astype(int)) % 256
    assert np.minimum(d, 256 - d).max() <= 1
    np.testing.assert_array_equal(scope.exc_rad, exc)


# =============================================================================================
# Resource limits (class 5)
# =============================================================================================
def _model_file(tmp_path: Path, **changes: Any) -> Path:
    """A tiny, valid network3 safetensors file whose embedded metadata declares ``changes``."""
    from safetensors.torch import save_file

    from napari_reflao.network import build_from_spec
    from napari_reflao.network.spec import spec_for_preset

    spec = spec_for_preset("network3", n_modes=6, input_shape=(3, 32, 32),
                           arch_options={"padding": "same", "dense": 16})
    tensors = {k: v.contiguous() for k, v in build_from_spec(spec).state_dict().items()}
    meta = {**spec.to_dict(), **changes}
    path = tmp_path / "model.safetensors"
    save_file(tensors, str(path), metadata={"napari_reflao.model": json.dumps(meta)})
    return path


def _tensor_header(tmp_path: Path) -> Path:
    """A safetensors file whose header claims a 10^12 x 3072 float tensor in 16 bytes."""
    import struct

    header = json.dumps({"w": {"dtype": "F32", "shape": [10**12, 3072],
                               "data_offsets": [0, 16]}}).encode()
    path = tmp_path / "huge.safetensors"
    path.write_bytes(struct.pack("<Q", len(header)) + header + bytes(16))
    return path


def _model_dir_with_latin1_json(tmp_path: Path) -> Path:
    """A model directory whose model.json was re-saved as Latin-1 (a \u00b5 in a note)."""
    from napari_reflao.network import build_from_spec, save_model
    from napari_reflao.network.spec import spec_for_preset

    spec = spec_for_preset("network3", n_modes=6, input_shape=(3, 32, 32),
                           arch_options={"padding": "same", "dense": 16},
                           training={"note": "20x \u00b5-objective"})
    path = save_model(build_from_spec(spec), spec, tmp_path / "m")
    meta = path / "model.json"
    meta.write_bytes(json.dumps(json.loads(meta.read_text()), ensure_ascii=False)
                     .encode("latin-1"))
    return path


def _big_cfg(tmp_path: Path, content: bytes) -> Path:
    path = tmp_path / "garbage.cfg"
    path.write_bytes(content)
    return path


def _windows_cfg(tmp_path: Path) -> Path:
    text = SIM_CFG.read_bytes().replace(b"# ", "# 20x \u00b5 objective: ".encode("cp1252"), 1)
    return _big_cfg(tmp_path, text)


def _load(path: Path) -> None:
    from napari_reflao.network import load_model

    load_model(path)


def _validate(path: Path) -> None:
    problems = validate_config(path)
    if problems:
        raise ConfigError(problems)


RESOURCE_CASES: list[tuple[str, Callable[[Path], Any], str]] = [
    ("model input_shape [3, 40000, 40000]",
     lambda t: _load(_model_file(t, input_shape=[3, 40000, 40000])),
     r"input_shape \[3, 40000, 40000\] exceeds the limits of 16 planes and 4096 pixels"),
    ("model with 10^12 modes", lambda t: _load(_model_file(t, n_modes=10**12)),
     "n_modes = 1000000000000 exceeds the limit of 1000 modes"),
    ("model with a 10^12-wide dense layer",
     lambda t: _load(_model_file(t, arch_options={"padding": "same", "dense": 10**12})),
     "arch_options.dense = 1000000000000 exceeds the limit of 65536"),
    ("resnet 10^9 channels wide",
     lambda t: _load(_model_file(t, architecture="resnet", arch_options={"width": 10**9})),
     "arch_options.width = 1000000000 exceeds the limit of 4096"),
    ("resnet 10^6 blocks deep",
     lambda t: _load(_model_file(t, architecture="resnet", arch_options={"blocks": [10**6]})),
     "arch_options.blocks holds 1000000 blocks in a stage, the limit is 64"),
    ("each size within its limit, too many weights in all",
     lambda t: _load(_model_file(t, input_shape=[3, 4096, 4096],
                                 arch_options={"padding": "same", "dense": 65536})),
     r"network of 2.\d+e\+11 weights, beyond the limit of 1.07e\+09"),
    ("a tensor header claiming 10^12 x 3072 floats", lambda t: _load(_tensor_header(t)),
     "is not a readable safetensors file .*invalid shape, data type, or offset"),
    ("non-UTF-8 model.json", lambda t: _load(_model_dir_with_latin1_json(t)),
     r"model\.json is not UTF-8 text \(byte 0xb5 at offset \d+\)"),
    ("pupil grid 100000 px", lambda t: ForwardModel(OpticalParams(pupil_size_px=100000)),
     r"pupil grid 100000 px needs ~1\d\.\d TiB \(28 modes\), this machine has .* free: "
     r"use pupil_size_px \(--pupil-size\) <= \d+"),
    ("10 MB config, one garbage line",
     lambda t: _validate(_big_cfg(t, b"x" * 10_000_000)),
     r"garbage\.cfg:1: unknown command 'x{60}'\.\.\. \(10000000 chars\)"),
    ("config of 100000 garbage lines",
     lambda t: _validate(_big_cfg(t, b"Bogus,1\n" * 100_000)),
     r"garbage\.cfg:10: unknown command 'Bogus'.*\n\.\.\. and 99990 more problems in the file$"),
    ("config over 16 MiB", lambda t: _validate(_big_cfg(t, b"#" * (17 << 20))),
     r"garbage\.cfg:0: the file is 17\.0 MiB, over the 16 MiB limit"),
    ("config written on Windows (cp1252 \u00b5)", lambda t: _validate(_windows_cfg(t)),
     r"garbage\.cfg:1: not UTF-8 text \(byte 0xb5 at column \d+: '\u00b5' in Windows-1252\); "
     r"pymmcore-plus reads configs as UTF-8: re-save it as UTF-8 \(iconv"),
]


@pytest.mark.parametrize(("make", "message"), [(f, m) for _, f, m in RESOURCE_CASES],
                         ids=[name for name, _, _ in RESOURCE_CASES])
def test_declared_sizes_and_unreadable_files_are_refused_before_allocating(
    make: Callable[[Path], Any], message: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(config_module, "_core_encoding", lambda: "UTF-8")  # as on Linux
    with pytest.raises(ValueError, match=message) as info:
        make(tmp_path)
    assert len(str(info.value)) < 12_000  # a bounded message, whatever the file
    assert "\n" not in str(info.value) or isinstance(info.value, ConfigError)


def test_the_memory_refusal_is_a_memory_error_too() -> None:
    with pytest.raises(MemoryError):
        ForwardModel(OpticalParams(pupil_size_px=100000))
    assert issubclass(InsufficientMemoryError, ValueError)


@pytest.mark.parametrize("pupil_size_px", [128, 256])
def test_the_memory_estimate_is_close_to_what_a_model_and_a_stack_allocate(
    pupil_size_px: int,
) -> None:
    params = OpticalParams(pupil_size_px=pupil_size_px, camera_size_px=64)
    flat = np.zeros((1, 28))
    ForwardModel(OpticalParams(pupil_size_px=32, camera_size_px=32)).stacks(flat, flat, rng=0)
    tracemalloc.start()  # after a first model: lazy imports and caches are not counted
    try:
        model = ForwardModel(params)
        model.stacks(flat, flat, Sample(), rng=0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= model.memory_bytes(1) <= 3 * peak
    assert ForwardModel.estimate_memory_bytes(params) == model.memory_bytes(1)


# =============================================================================================
# Command-line errors (class 6)
# =============================================================================================
def _existing_file(t: Path) -> str:
    (t / "afile").write_text("x")
    return str(t / "afile")


def _read_only_store(t: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    store = t / "store"
    assert main(["simulate", "--kind", "independent", "-n", "2", "--out", str(store),
                 *TINY_OPTICS, "--noiseless", "--json"]) == 0
    for p in (store, *store.rglob("*")):
        p.chmod(p.stat().st_mode & ~0o222)
    if os.geteuid() == 0:  # root writes anyway: let access() answer as for a user
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: (
            not (mode & os.W_OK and Path(p) == store) and real(p, mode, **kw)))
    return str(store)


def _no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Output paths and devices are checked before any work: starting it is a failure."""
    import napari_reflao.datasets as datasets
    import napari_reflao.evaluation as evaluation
    import napari_reflao.training as training

    started = AssertionError("the command started its work before checking its arguments")
    monkeypatch.setattr(datasets, "generate_dataset", _raising(started))
    monkeypatch.setattr(training, "train", _raising(started))
    monkeypatch.setattr(evaluation, "evaluate_model", _raising(started))


def _raising(exc: BaseException) -> Callable[..., Any]:
    def raise_(*args: Any, **kwargs: Any) -> Any:
        raise exc

    return raise_


def _fails_while_simulating(exc: BaseException) -> Callable[[Path, Any], list[str]]:
    def setup(t: Path, monkeypatch: pytest.MonkeyPatch) -> list[str]:
        import napari_reflao.datasets as datasets

        monkeypatch.setattr(datasets, "generate_dataset", _raising(exc))
        return ["simulate", "--kind", "independent", "-n", "2", "--out", str(t / "s"),
                *TINY_OPTICS]

    return setup


CLI_CASES: list[tuple[str, Callable[[Path, Any], list[str]], str]] = [
    ("train --out <existing file>", lambda t, m: _no_work(m) or [
        "train", "--preset", "network1", "--on-the-fly", "--out", _existing_file(t)],
     "reflao train: error: argument --out: .*afile is a file, not a directory: choose another "
     "--out or remove the file"),
    ("simulate --out a_file/sub", lambda t, m: _no_work(m) or [
        "simulate", "--kind", "independent", "-n", "2", "--out", _existing_file(t) + "/sub"],
     "reflao simulate: error: argument --out: .*afile/sub: .*afile is a file, not a directory"),
    ("simulate --resume on a read-only store", lambda t, m: [
        "simulate", "--kind", "independent", "-n", "4", "--out", _read_only_store(t, m),
        "--resume", *TINY_OPTICS, "--noiseless"],
     "reflao simulate: error: argument --out: .*store: the directory is not writable "
     r"\(permission denied\)"),
    ("evaluate --figure <missing dir>/h.png", lambda t, m: _no_work(m) or [
        "evaluate", "--model", "network3", "--simulate", "2", "--figure",
        str(t / "missing" / "h.png")],
     "reflao evaluate: error: argument --figure: .*h.png: the folder .*missing does not exist: "
     "create it first"),
    ("train --device banana", lambda t, m: _no_work(m) or [
        "train", "--preset", "network1", "--on-the-fly", "--device", "banana"],
     "reflao train: error: --device 'banana' is not a torch device: use cpu, cuda"),
    ("evaluate --device banana", lambda t, m: _no_work(m) or [
        "evaluate", "--model", "network3", "--simulate", "2", "--device", "banana"],
     "reflao evaluate: error: --device 'banana' is not a torch device"),
    ("train --device cuda on a CPU-only torch", lambda t, m: _no_work(m) or [
        "train", "--preset", "network1", "--on-the-fly", "--device", "cuda"],
     r"reflao train: error: --device cuda: this torch \(.*\) cannot use CUDA: use --device cpu"),
    ("train --device cuda:7", lambda t, m: _no_work(m) or [
        "train", "--preset", "network1", "--on-the-fly", "--device", "cuda:7"],
     "reflao train: error: --device cuda:7: (this torch .* cannot use CUDA|this machine has)"),
    ("correct --closed-loop -3", lambda t, m: ["correct", "--closed-loop", "-3"],
     "reflao correct: error: argument --closed-loop: must be >= 0, got -3"),
    ("simulate --pupil-size 100000", lambda t, m: [
        "simulate", "--kind", "independent", "-n", "2", "--out", str(t / "s"),
        "--pupil-size", "100000"],
     r"reflao simulate: error: pupil grid 100000 px needs ~.*TiB .* free: use pupil_size_px "
     r"\(--pupil-size\) <= \d+"),
    ("evaluate --model <40000 px header>", lambda t, m: [
        "evaluate", "--model", str(_model_file(t, input_shape=[3, 40000, 40000])),
        "--simulate", "2"],
     "reflao evaluate: error: invalid model metadata in .*: input_shape .* exceeds the limits"),
    ("evaluate --model <non-UTF-8 model.json>", lambda t, m: [
        "evaluate", "--model", str(_model_dir_with_latin1_json(t)), "--simulate", "2"],
     "reflao evaluate: error: .*model.json is not UTF-8 text"),
    ("simulate --config <10 MB garbage>", lambda t, m: [
        "simulate", "--kind", "independent", "-n", "2", "--out", str(t / "s"), "--backend",
        "devices", "--config", str(_big_cfg(t, b"x" * 10_000_000))],
     r"reflao simulate: error: .*garbage.cfg:1: unknown command 'x+'\.\.\. \(10000000 chars\)"),
    ("simulate --config <Windows-1252 file>", lambda t, m: [
        "simulate", "--kind", "independent", "-n", "2", "--out", str(t / "s"), "--backend",
        "devices", "--config", str(_windows_cfg(t))],
     r"reflao simulate: error: .*garbage.cfg:1: not UTF-8 text \(byte 0xb5"),
    ("a permission error while writing", _fails_while_simulating(
        PermissionError(errno.EACCES, "Permission denied", "s/images/c/0/0/0/0")),
     "reflao simulate: error: Permission denied: s/images/c/0/0/0/0: check the permissions"),
    ("a full disk", _fails_while_simulating(
        OSError(errno.ENOSPC, "No space left on device", "s/images/c/0/0/0/0")),
     "reflao simulate: error: No space left on device: .*: free disk space or write elsewhere"),
    ("a folder vanished", _fails_while_simulating(
        FileNotFoundError(errno.ENOENT, "No such file or directory", "s/zarr.json")),
     "reflao simulate: error: No such file or directory: s/zarr.json: check the path"),
    ("numpy out of memory", _fails_while_simulating(
        MemoryError("Unable to allocate 74.5 GiB for an array with shape (100000, 100000)")),
     r"reflao simulate: error: out of memory \(Unable to allocate 74.5 GiB .*\): use smaller "
     r"sizes \(--pupil-size"),
    ("torch out of memory", _fails_while_simulating(RuntimeError(
        "[enforce fail at alloc_cpu.cpp:118] data. DefaultCPUAllocator: can't allocate memory: "
        "you tried to allocate 1280000000000 bytes.")),
     r"reflao simulate: error: out of memory \(.*DefaultCPUAllocator"),
]


@pytest.mark.parametrize(("setup", "message"), [(f, m) for _, f, m in CLI_CASES],
                         ids=[name for name, _, _ in CLI_CASES])
def test_every_cli_error_is_one_line_and_exit_code_2(
    setup: Callable[[Path, Any], list[str]], message: str, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    import torch

    monkeypatch.setattr(config_module, "_core_encoding", lambda: "UTF-8")  # as on Linux
    monkeypatch.delenv("REFLAO_DEBUG", raising=False)
    argv = setup(tmp_path, monkeypatch)
    if "cuda:7" in argv and torch.cuda.device_count() > 7:  # pragma: no cover
        pytest.skip("this machine has a cuda:7")
    if "cuda" in argv and torch.cuda.is_available():  # pragma: no cover
        pytest.skip("this torch can use CUDA")
    capsys.readouterr()
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert re.match(message, line), line


def test_an_unexpected_exception_is_reported_as_a_bug_with_how_to_get_the_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("REFLAO_DEBUG", raising=False)
    argv = _fails_while_simulating(KeyError("n_completed"))(tmp_path, monkeypatch)
    assert main(argv) == 1
    line = _one_error_line(capsys)
    assert line == (
        "reflao simulate: internal error (a bug in napari-reflao): KeyError: 'n_completed': "
        "rerun with --debug (or REFLAO_DEBUG=1) and report the traceback"
    )


@pytest.mark.parametrize("how", ["--debug first", "--debug last", "REFLAO_DEBUG=1"])
def test_debug_prints_the_traceback_before_the_one_line(
    how: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.delenv("REFLAO_DEBUG", raising=False)
    argv = _fails_while_simulating(PermissionError(13, "Permission denied", "x"))(
        tmp_path, monkeypatch)
    if how == "--debug first":
        argv = ["--debug", *argv]
    elif how == "--debug last":
        argv = [*argv, "--debug"]
    else:
        monkeypatch.setenv("REFLAO_DEBUG", "1")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):")
    assert err.strip().splitlines()[-1] == (
        "reflao simulate: error: Permission denied: x: check the permissions, or choose a path "
        "you can write to"
    )


def test_ctrl_c_exits_130(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                          capsys: pytest.CaptureFixture[str]) -> None:
    argv = _fails_while_simulating(KeyboardInterrupt())(tmp_path, monkeypatch)
    assert main(argv) == 130
    assert "interrupted" in capsys.readouterr().err
