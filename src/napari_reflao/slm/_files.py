"""Coefficient files: both SLM halves' Zernike coefficients as ``.json`` or ``.npy``.

The one format the SLM and Correction widgets save and load, and a script can read: Noll modes
``Z1..ZJ``, RMS-normalised over the pupil, in radians of phase, excitation then detection.

**What a file holds, one convention whatever the suffix.** A file is either an SLM *pattern*
(what the SLM shows or is to show: the SLM widget's files, a correction) or a *prediction* (an
estimated aberration, the Correction widget's; its correction is the negated prediction).
A ``.json`` file says which in its ``content`` entry (``"pattern"`` when absent; an older
``"correction"`` is a pattern too); a ``.npy`` file has no room to say it and is always a
pattern: :func:`save_coefficients` refuses to write a prediction there.

**Errors.** Any bad content raises ``ValueError`` naming the file (never a ``RecursionError``,
``OverflowError``, ``EOFError`` or ``MemoryError``: JSON is read bounded in size and nesting,
a ``.npy`` header's shape and dtype are checked before anything is allocated); a missing or
unreadable file raises ``OSError`` (``FileNotFoundError`` for a missing one), for ``.json`` and
``.npy`` alike, as ``open()`` does.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from napari_reflao._util import atomic_write_bytes, atomic_write_text, read_json

__all__ = ["COEFFICIENTS_KIND", "CONTENTS", "MAX_FILE_MODES", "CoefficientFile",
           "load_coefficients", "read_coefficients", "save_coefficients"]

COEFFICIENTS_KIND = "napari-reflao SLM coefficients"
"""The ``kind`` entry of a ``.json`` coefficients file."""

CONTENTS = ("pattern", "prediction")
"""What a coefficients file holds: an SLM pattern (a correction), or a predicted aberration."""

MAX_FILE_MODES = 1000
"""Most modes per half a coefficients file may hold (Noll ``Z1..Z1000``, radial order 44): the
project uses 28 to 66; more is not a coefficients file."""

_MAX_JSON_BYTES = 4 << 20  # 1000 modes x 2 halves x sigmas is well below 1 MiB


@dataclass(frozen=True)
class CoefficientFile:
    """A coefficients file as read by :func:`read_coefficients`.

    Attributes
    ----------
    exc_rad, det_rad
        ``(J,)`` coefficients (Noll ``Z1..``, radians) of the excitation and detection halves
        as stored (``[0.0]`` for a half the file does not hold).
    content
        ``"pattern"`` (what the SLM shows; every ``.npy``) or ``"prediction"``.
    extra
        The other entries of a ``.json`` file (e.g. ``exc_sigma_rad``); empty for ``.npy``.
    """

    exc_rad: np.ndarray
    det_rad: np.ndarray
    content: str = "pattern"
    extra: dict[str, Any] = field(default_factory=dict)


def _vector(v: Any, name: str, where: str) -> np.ndarray:
    """A finite 1-D float vector of 1..MAX_FILE_MODES values, else ``ValueError``."""
    a = np.asarray(v)
    if a.dtype.kind not in "iuf" or a.ndim != 1 or a.size < 1:
        kind = {"b": "booleans", "U": "text", "S": "bytes", "O": "mixed values",
                "c": "complex numbers"}.get(a.dtype.kind, a.dtype.name)
        detail = f"shape {a.shape}" if a.dtype.kind in "iuf" else kind
        raise ValueError(f"{where}: {name} must be a 1-D list of at least one number "
                         f"(radians), got {detail}")
    if a.size > MAX_FILE_MODES:
        raise ValueError(f"{where}: {name} holds {a.size} modes, more than the "
                         f"{MAX_FILE_MODES} a coefficients file may hold")
    try:
        out = a.astype(float)
    except OverflowError:
        out = np.array([math.inf])
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{where}: {name} must be a finite list of numbers (radians)")
    return out


def _json_vector(v: Any, name: str, where: str) -> np.ndarray:
    """``_vector`` of a JSON list of numbers (bools and strings refused, big integers too)."""
    if not isinstance(v, list) or not v:
        raise ValueError(f"{where}: {name} must be a 1-D list of at least one number (radians), "
                         f"got {type(v).__name__ if not isinstance(v, list) else 'an empty list'}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            what = "a nested list" if isinstance(x, list) else f"{type(x).__name__} {x!r:.20}"
            raise ValueError(f"{where}: {name} must be a 1-D list of numbers (radians), got "
                             f"{what}")
        if isinstance(x, int) and abs(x) > 1e308:
            raise ValueError(f"{where}: {name} holds an integer too large for a number of "
                             f"radians ({str(x)[:12]}... , {len(str(x))} digits)")
    return _vector(v, name, where)


def _checked_pair(exc_rad: Any, det_rad: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for name, v in (("exc_rad", exc_rad), ("det_rad", det_rad)):
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError, OverflowError) as e:
            raise ValueError(f"{where}: {name} must be a 1-D list of numbers (radians): {e}") \
                from None
        out.append(_vector(a, name, where))
    return out[0], out[1]


def save_coefficients(path: str | Path, exc_rad: Any, det_rad: Any, *,
                      content: str = "pattern", **extra: Any) -> Path:
    """Write both halves' coefficients (radians, Noll ``Z1..ZJ``) to ``path``; return it.

    ``.npy``: one float array ``(2, J)`` (excitation, detection; a shorter half is zero-padded
    to ``J``), always an SLM pattern. ``.json``: ``{"kind", "convention", "content",
    "exc_rad": [...], "det_rad": [...], **extra}``, where ``extra`` are more entries of plain
    JSON values (e.g. per-mode standard deviations in radians).

    The file is written atomically (a temporary file renamed over ``path``: a reader sees the old
    file or the new one, and on a full disk the old one is kept) with the mode the umask gives.

    Parameters
    ----------
    path
        ``.npy`` or ``.json``.
    exc_rad, det_rad
        1-D finite coefficients (radians), 1 to :data:`MAX_FILE_MODES` values each.
    content
        ``"pattern"`` (default: what the SLM shows) or ``"prediction"`` (``.json`` only).
    **extra
        More entries of a ``.json`` file (plain JSON values; ignored for ``.npy``).

    Raises
    ------
    ValueError
        Another suffix, a ``content`` not in :data:`CONTENTS` (or a prediction to ``.npy``),
        or coefficients :func:`load_coefficients` would refuse (NaN, inf, not 1-D, empty);
        nothing is written then.
    OSError
        The file could not be written (the previous one is kept).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".npy", ".json"):
        raise ValueError(f"{p}: save coefficients as .npy or .json")
    if content not in CONTENTS:
        raise ValueError(f"{p}: content must be one of {CONTENTS}, got {content!r}")
    exc, det = _checked_pair(exc_rad, det_rad, str(p))
    reserved = sorted(set(extra) & {"kind", "convention", "exc_rad", "det_rad"})
    if reserved:
        raise ValueError(f"{p}: {', '.join(reserved)} cannot be extra entries (the file's own)")
    if suffix == ".npy":
        if content != "pattern":
            raise ValueError(
                f"{p}: a .npy file holds an SLM pattern (it has no room to say otherwise); "
                "save a prediction as .json, which records what it holds"
            )
        n = max(exc.size, det.size)
        pair = np.zeros((2, n))
        pair[0, : exc.size], pair[1, : det.size] = exc, det
        buf = io.BytesIO()
        np.save(buf, pair, allow_pickle=False)
        atomic_write_bytes(p, buf.getvalue())
    else:
        text = json.dumps({
            "kind": COEFFICIENTS_KIND,
            "convention": "Zernike Noll j = 1..J, RMS-normalised, radians of phase",
            "content": content, "exc_rad": exc.tolist(), "det_rad": det.tolist(), **extra,
        }, indent=1, allow_nan=False) + "\n"
        atomic_write_text(p, text)
    return p


def _read_npy(p: Path) -> np.ndarray:
    """The array of a ``.npy`` file, its header checked before the data are read."""
    fmt = np.lib.format
    with p.open("rb") as f:
        size = p.stat().st_size
        try:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = fmt.read_array_header_2_0(f)
            else:
                raise ValueError(f"unknown .npy version {version}")
        except (ValueError, EOFError, SyntaxError, TypeError, OverflowError) as e:
            raise ValueError(f"{p}: not a .npy array ({e or 'empty file'})") from None
        if dtype.kind not in "iuf" or dtype.hasobject:
            raise ValueError(f"{p}: a coefficients array holds real numbers, got dtype {dtype}")
        if len(shape) not in (1, 2) or (len(shape) == 2 and shape[0] != 2):
            raise ValueError(f"{p}: expected a (J,) or (2, J) array, got {tuple(shape)}")
        if not 1 <= shape[-1] <= MAX_FILE_MODES:
            raise ValueError(f"{p}: expected 1 to {MAX_FILE_MODES} modes per half, got "
                             f"{shape[-1]}")
        count = int(np.prod(shape))
        need = count * dtype.itemsize
        if size - f.tell() < need:
            raise ValueError(f"{p}: truncated: its header declares {tuple(shape)} {dtype} "
                             f"({need} bytes) but {size - f.tell()} bytes follow")
        data = np.frombuffer(f.read(need), dtype=dtype, count=count)
    return data.reshape(shape, order="F" if fortran else "C")


def read_coefficients(path: str | Path) -> CoefficientFile:
    """Read a coefficients file written by :func:`save_coefficients`, with what it holds.

    Also reads a ``.npy`` array ``(J,)`` (the excitation; the detection is then ``[0.0]``, a
    flat half) or ``(2, J)``; a ``.json`` object holding only one of ``exc_rad`` / ``det_rad``
    gives ``[0.0]`` for the other. The two may differ in length
    (:func:`~napari_reflao.slm.coefficient_vector` pads them). Coefficients are radians.

    Raises
    ------
    ValueError
        Naming the file: another suffix; not a coefficients file (not a JSON object, a
        ``kind`` of another file such as a correspondence matrix, neither half, ``{}``); a
        wrong shape or dtype; a value that is not a finite number (an integer too large for
        a float included); too deep, too large or truncated; an unknown ``content``.
    OSError
        A missing (``FileNotFoundError``) or unreadable file, whatever the suffix.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".json":
        try:
            d = read_json(p, what="coefficients file", max_bytes=_MAX_JSON_BYTES)
        except ValueError as e:  # "coefficients file <path>: <reason>"
            reason = str(e).split(f"{p}: ", 1)[-1]
            raise ValueError(f"{p} is not a coefficients file: {reason}") from None
        if not isinstance(d, dict):
            raise ValueError(f"{p} is not a coefficients file: a JSON object with exc_rad / "
                             f"det_rad lists is expected, got a {type(d).__name__}")
        kind = d.get("kind", COEFFICIENTS_KIND)
        if kind != COEFFICIENTS_KIND:
            raise ValueError(f"{p} is not a coefficients file: it is a {kind!r} file"
                             + (" (load it as a matrix: the Calibration widget, --matrix)"
                                if "matrix" in str(kind) else ""))
        if "exc_rad" not in d and "det_rad" not in d:
            what = "a correspondence matrix" if "matrix" in d else "neither exc_rad nor det_rad"
            raise ValueError(f"{p} is not a coefficients file: it holds {what}")
        exc = _json_vector(d["exc_rad"], "exc_rad", str(p)) if "exc_rad" in d else np.zeros(1)
        det = _json_vector(d["det_rad"], "det_rad", str(p)) if "det_rad" in d else np.zeros(1)
        content = d.get("content", "pattern")
        content = "pattern" if content == "correction" else content
        if content not in CONTENTS:
            raise ValueError(f"{p}: content must be one of {CONTENTS}, got {content!r:.40}")
        extra = {k: v for k, v in d.items()
                 if k not in ("kind", "convention", "content", "exc_rad", "det_rad")}
        return CoefficientFile(exc, det, content, extra)
    if suffix == ".npy":
        a = _read_npy(p)
        if a.ndim == 1:
            exc, det = _vector(a, "the array", str(p)), np.zeros(1)
        else:
            exc, det = _vector(a[0], "exc_rad", str(p)), _vector(a[1], "det_rad", str(p))
        return CoefficientFile(exc, det, "pattern")
    raise ValueError(f"{p}: load coefficients from .npy or .json")


def load_coefficients(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(exc_rad, det_rad)`` (radians, Noll ``Z1..``) of a coefficients file, as stored.

    :func:`read_coefficients` without what the file holds (a pattern or a prediction, which
    the Correction widget's *Load* reads); the same errors: ``ValueError`` for any bad
    content, ``OSError`` (``FileNotFoundError``) for a missing or unreadable file.
    """
    f = read_coefficients(path)
    return f.exc_rad, f.det_rad
