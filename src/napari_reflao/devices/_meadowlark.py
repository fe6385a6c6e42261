"""Meadowlark Optics SLM (HSP1920, 1920 x 1152) through the Blink SDK, as a UniMMCore device.

Same interface as :class:`~napari_reflao.devices.SimulatedSLM` (geometry properties, settle
time, ``busy()``); only the vendor hook differs: :meth:`MeadowlarkSLM._write_frame` sends the
uint8 frame to the board with the SDK's C wrapper, loaded with :mod:`ctypes`.

Blink SDK calls used (``Blink_C_wrapper.dll`` on Windows, ``libBlink_C_wrapper.so`` on Linux;
the 2020+ "Blink OverDrive Plus / HSP" C interface; check ``Blink_C_wrapper.h`` of your SDK)::

    Create_SDK(unsigned bit_depth, unsigned* n_boards_found, int* constructed_okay,
               int is_nematic_type, int RAM_write_enable, int use_GPU,
               int max_transients, const char* regional_lut_file)   // 0 in constructed_okay = ok
    Get_image_width(int board), Get_image_height(int board)           // pixels
    Load_LUT_file(int board, const char* lut_file)                    // the phase calibration
    Write_image(int board, unsigned char* image, unsigned image_size,
                int wait_for_trigger, int flip_immediate, int output_pulse_image_flip,
                int output_pulse_image_refresh, unsigned trigger_timeout_ms)
    ImageWriteComplete(int board, unsigned trigger_timeout_ms)        // transfer finished
    Get_last_error_message() -> const char*
    Delete_SDK()

Sequences (``Load_sequence`` / ``Select_image``) are not used: frames are written one at a time.

The LUT: Meadowlark calibrates each SLM at its wavelength and ships a ``.LUT`` file (two
columns, input grey level -> drive value; e.g. ``slm5758_at920.lut``). The *board* applies it,
so the frames this device receives are plain linear grey levels ``g = 256 phi / 2 pi``; if the
LUT maps 2 pi to fewer than 256 levels, set ``ExcGrey2Pi`` / ``DetGrey2Pi`` accordingly.
Set the pre-init properties ``SDKPath`` (folder or file of the C wrapper) and ``LUTFile``.
Without the SDK, :meth:`MeadowlarkSLM.initialize` raises an error that says what to install;
UniMMCore only *logs* initialisation errors, so :func:`napari_reflao.devices.load_config`
checks for the SDK before loading and reports the config line.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from napari_reflao.devices._slm_base import ReflaoSLM, attr_getter

__all__ = ["MeadowlarkSLM", "find_blink_sdk"]

_LIB_NAME = "Blink_C_wrapper"
_DEFAULT_DIRS = (
    r"C:\Program Files\Meadowlark Optics\Blink OverDrive Plus\SDK",
    r"C:\Program Files\Meadowlark Optics\Blink 1920 HDMI\SDK",
    "/opt/meadowlark/sdk",
    "/usr/local/lib",
)


def _candidates(sdk_path: str) -> list[Path]:
    names = (f"{_LIB_NAME}.dll",) if sys.platform == "win32" else (f"lib{_LIB_NAME}.so",)
    paths: list[Path] = []
    if sdk_path:
        p = Path(sdk_path).expanduser()
        paths += [p] if p.suffix in (".dll", ".so") else [p / n for n in names]
    env = os.environ.get("BLINK_SDK_PATH")
    if env:
        paths += [Path(env) / n for n in names]
    paths += [Path(d) / n for d in _DEFAULT_DIRS for n in names]
    return list(dict.fromkeys(paths))


def find_blink_sdk(sdk_path: str = "") -> Path | str | None:
    """Where the Blink SDK C wrapper is, or ``None`` when it is not installed.

    Parameters
    ----------
    sdk_path
        A folder holding ``Blink_C_wrapper.dll`` / ``libBlink_C_wrapper.so``, or the file
        itself; then ``$BLINK_SDK_PATH``, Meadowlark's default install folders and the system
        library path are searched.

    Returns
    -------
    Path, str or None
        A file path, a library name the system loader resolves, or ``None``.
    """
    for p in _candidates(sdk_path):
        if p.is_file():
            return p
    found = ctypes.util.find_library(_LIB_NAME)
    return found if found else None


def _missing_sdk_message(label: str | None, sdk_path: str) -> str:
    searched = ", ".join(str(p) for p in _candidates(sdk_path))
    who = "MeadowlarkSLM" if label is None else f"MeadowlarkSLM {label!r}"
    return (
        f"{who}: the Meadowlark Blink SDK ({_LIB_NAME}.dll / "
        f"lib{_LIB_NAME}.so) was not found (searched: {searched}, and the system library path). "
        "Install the Blink SDK that came with the SLM (Meadowlark Optics 'Blink OverDrive Plus' "
        "for the HSP1920), then set the pre-init property SDKPath to its SDK folder (or the "
        "BLINK_SDK_PATH environment variable); to work without the SLM use "
        "mm_config/reflao_sim.cfg"
    )


def _setting_setter(name: str, attr: str, typ: type) -> Any:
    def set_(dev: Any, value: Any) -> None:
        dev._set_setting(name, attr, typ, value)

    return set_


class MeadowlarkSLM(ReflaoSLM):
    """Meadowlark HSP1920 phase SLM driven through the Blink SDK (ctypes).

    Pre-init properties: ``SDKPath`` (folder or file of ``Blink_C_wrapper``), ``LUTFile``
    (the SLM's calibration LUT, applied by the board), ``Board`` (1-based board number),
    ``TriggerTimeout_ms``. The geometry and settle properties are those of every napari-reflao
    SLM (:class:`~napari_reflao.devices.ReflaoSLM`).
    """

    def __init__(self) -> None:
        super().__init__()
        self._sdk_path = ""
        self._lut_file = ""
        self._board = 1
        self._timeout_ms = 5000
        self._lib: Any = None
        for name, attr, typ in (
            ("SDKPath", "_sdk_path", str),
            ("LUTFile", "_lut_file", str),
            ("Board", "_board", int),
            ("TriggerTimeout_ms", "_timeout_ms", int),
        ):
            self.register_property(
                name,
                default_value=getattr(self, attr),
                getter=attr_getter(attr),
                setter=_setting_setter(name, attr, typ),
                is_pre_init=True,
                property_type=typ,
            )

    def _set_setting(self, name: str, attr: str, typ: type, value: Any) -> None:
        if self._lib is not None:
            raise RuntimeError(f"{name} is a pre-init property; set it before initialisation")
        setattr(self, attr, typ(float(value)) if typ is int else typ(value))
        self._emit(name, getattr(self, attr))

    @classmethod
    def check_environment(cls, properties: dict[str, str] | None = None) -> str | None:
        """What is missing to use this device here (``None`` when the SDK is found).

        ``properties`` are the pre-init values a config sets (``SDKPath``); used by
        :func:`napari_reflao.devices.load_config` to report the config line.
        """
        sdk = (properties or {}).get("SDKPath", "")
        if find_blink_sdk(sdk) is None:
            return _missing_sdk_message(None, sdk)
        return None

    def initialize(self) -> None:
        """Load the SDK, find the board, check its size, load the LUT."""
        path = find_blink_sdk(self._sdk_path)
        if path is None:
            raise RuntimeError(_missing_sdk_message(self.get_label(), self._sdk_path))
        lib = ctypes.CDLL(str(path))
        lib.Get_last_error_message.restype = ctypes.c_char_p
        n_boards = ctypes.c_uint(0)
        ok = ctypes.c_int(-1)
        lib.Create_SDK(
            ctypes.c_uint(8), ctypes.byref(n_boards), ctypes.byref(ok),
            1, 1, 0, 10, None,
        )  # fmt: skip
        if ok.value != 0 or n_boards.value < self._board:
            msg = lib.Get_last_error_message()
            lib.Delete_SDK()
            raise RuntimeError(
                f"MeadowlarkSLM {self.get_label()!r}: Blink SDK found no usable board "
                f"(boards found: {n_boards.value}, board wanted: {self._board}): "
                f"{msg.decode(errors='replace') if msg else 'no message'}"
            )
        w, h = lib.Get_image_width(self._board), lib.Get_image_height(self._board)
        if (h, w) != self.shape():
            lib.Delete_SDK()
            raise RuntimeError(
                f"MeadowlarkSLM {self.get_label()!r}: board {self._board} drives a {w} x {h} "
                f"SLM; this device expects {self.WIDTH_PX} x {self.HEIGHT_PX}"
            )
        if self._lut_file:
            if not Path(self._lut_file).is_file():
                lib.Delete_SDK()
                raise RuntimeError(
                    f"MeadowlarkSLM {self.get_label()!r}: LUT file {self._lut_file!r} not found"
                )
            lib.Load_LUT_file(self._board, self._lut_file.encode())
        self._lib = lib

    def shutdown(self) -> None:
        """Release the SDK (``Delete_SDK``)."""
        if self._lib is not None:
            self._lib.Delete_SDK()
            self._lib = None

    def _write_frame(self, frame: np.ndarray, now_s: float) -> float | None:
        if self._lib is None:
            raise RuntimeError(f"MeadowlarkSLM {self.get_label()!r} is not initialised")
        data = np.ascontiguousarray(frame, dtype=np.uint8)
        ptr = data.ctypes.data_as(ctypes.POINTER(ctypes.c_ubyte))
        err = self._lib.Write_image(
            self._board, ptr, ctypes.c_uint(data.size), 0, 0, 0, 0, ctypes.c_uint(self._timeout_ms)
        )
        if err == -1:
            raise RuntimeError(
                f"MeadowlarkSLM {self.get_label()!r}: Write_image failed: "
                f"{self._lib.Get_last_error_message().decode(errors='replace')}"
            )
        self._lib.ImageWriteComplete(self._board, ctypes.c_uint(self._timeout_ms))
        return time.perf_counter()  # the liquid crystal responds once the transfer is done
