"""Small helpers that several floors share: file digests, number checks, plain JSON data.

Imports nothing of ours (it sits on the lowest floor, beside ``optics``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "check_fields", "check_float", "check_int",
           "from_plain", "noll_ranges", "read_json", "sha256_file", "to_plain"]

_NONFINITE = ("inf", "-inf", "nan")
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)  # a JSON string, escapes and all


def noll_ranges(modes: Any) -> str:
    """Noll indices as text, runs of three or more as ranges.

    ``[2, 3, 4, 7, 8]`` -> ``"Z2-Z4 Z7 Z8"``; ``"none"`` for no modes.
    """
    runs: list[list[int]] = []
    for j in sorted(int(j) for j in modes):
        if runs and j == runs[-1][-1] + 1:
            runs[-1].append(j)
        else:
            runs.append([j])
    return " ".join(f"Z{r[0]}-Z{r[-1]}" if len(r) > 2 else " ".join(f"Z{j}" for j in r)
                    for r in runs) or "none"


def sha256_file(path: str | Path) -> str:
    """The SHA-256 hex digest of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_int(value: object, name: str, minimum: int, *, below: str | None = None) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) ``>= minimum``, else ``ValueError``.

    The message names the parameter: ``"n_samples must be an integer >= 1, got 0"``. ``below``,
    a template with ``{value}``, is the message of an integer under ``minimum`` instead (one that
    says why: ``"n_modes must be >= 4 (piston, tip, tilt and defocus), got {value}"``).
    """
    integer = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if integer and below is not None and value < minimum:  # type: ignore[operator]
        raise ValueError(below.format(value=value))
    if not integer or value < minimum:  # type: ignore[operator]
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(cast("int | np.integer[Any]", value))


def check_float(
    value: Any, name: str, *, gt: float | None = None, ge: float | None = None, unit: str = ""
) -> float:
    """``float(value)`` if it is finite and ``> gt`` (or ``>= ge``), else ``ValueError``.

    The message names the parameter (and the bound's ``unit``) and shows the value as given:
    ``"gain must be a finite number > 0, got -1"``. A value ``float()`` cannot convert raises
    what ``float()`` raises.
    """
    v = float(value)
    if not (math.isfinite(v) and (gt is None or v > gt) and (ge is None or v >= ge)):
        bound = f" > {gt:g}" if gt is not None else f" >= {ge:g}" if ge is not None else ""
        bound += f" {unit}" if unit else ""
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return v


def check_fields(obj: Any, *names: str, gt: float | None = None, ge: float | None = None) -> None:
    """Refuse fields of a dataclass that are not finite numbers ``> gt`` (or ``>= ge``).

    A field must be an ``int`` or ``float`` (not a bool); the message names the class and the
    field: ``"OpticalParams.na must be a finite number > 0, got 0"``.
    """
    bound = f" > {gt:g}" if gt is not None else f" >= {ge:g}" if ge is not None else ""
    for name in names:
        v = getattr(obj, name)
        number = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not (number and (gt is None or v > gt) and (ge is None or v >= ge)):
            what = f"{type(obj).__name__}.{name}"
            raise ValueError(f"{what} must be a finite number{bound}, got {v!r}")


def refuse_unknown_keys(d: Any, names: Any, what: str) -> None:
    """Raise ``ValueError("unknown <what> keys: a, b")`` for keys of ``d`` not in ``names``."""
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"unknown {what} keys: {', '.join(unknown)}")


def to_plain(obj: Any, *, nonfinite: str = "string") -> Any:
    """Plain JSON data (dicts, lists, numbers, strings) from dataclasses and numpy values.

    Tuples and arrays become lists, paths strings. JSON has no non-finite numbers: with
    ``nonfinite="string"`` (default) they become ``"inf"``, ``"-inf"`` and ``"nan"``, so the result
    survives a JSON round trip exactly (:func:`from_plain` undoes it); with ``"null"`` they become
    ``None`` (for reports read by people and other programs).

    Raises ``TypeError`` for anything else (an object JSON cannot hold).
    """
    if nonfinite not in ("string", "null"):
        raise ValueError(f"nonfinite must be 'string' or 'null', got {nonfinite!r}")
    return _plain(obj, nonfinite == "string")


def _plain(obj: Any, strings: bool) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _plain(asdict(obj), strings)
    if isinstance(obj, dict):
        return {str(k): _plain(v, strings) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v, strings) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist(), strings)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isfinite(v):
            return v
        return str(v) if strings else None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} {obj!r} as plain JSON data")


def from_plain(obj: Any) -> Any:
    """Undo :func:`to_plain`'s strings for non-finite floats (lists stay lists)."""
    if isinstance(obj, dict):
        return {k: from_plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_plain(v) for v in obj]
    if isinstance(obj, str) and obj in _NONFINITE:
        return float(obj)
    return obj


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | Path, data: bytes, *, mode: int = 0o666) -> Path:
    """Write ``data`` to ``path``: a reader sees the old file or the new one, never a torn one.

    The bytes go to a temporary file in the same folder, are flushed to disk, get the
    permissions ``mode`` masked by the process's umask (as ``open()`` would give; ``tempfile``
    alone would give 0600), and replace ``path`` by one rename. On any error (a full disk, a
    read-only folder) the temporary file is removed, the previous ``path`` is untouched, and an
    ``OSError`` naming ``path`` is raised. Returns ``path``.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode & ~_umask())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        reason = e.strerror or str(e)
        raise OSError(e.errno, f"could not write {path}: {reason}; the previous file (if any) "
                               "is kept") from e
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str, *, mode: int = 0o666) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"), mode=mode)


def read_json(path: str | Path, *, what: str = "JSON file", max_bytes: int = 64 << 20,
              max_depth: int = 32) -> Any:
    """The JSON data of a file, bounded in size and nesting; ``ValueError`` for any bad content.

    A file over ``max_bytes`` bytes, one that is not UTF-8 JSON, or one nested deeper than
    ``max_depth`` (lists and objects) raises ``ValueError("<what> <path>: <reason>")`` — never a
    ``RecursionError``, ``UnicodeDecodeError`` or ``MemoryError``. A missing or unreadable file
    raises ``OSError`` (``FileNotFoundError`` for a missing one), as ``open()`` does.
    """
    path = Path(path)
    with path.open("rb") as f:
        raw = f.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise ValueError(f"{what} {path}: larger than {max_bytes} bytes; is it the right file?")
    # nesting depth before parsing: json's recursion has no bound of its own
    bare = _JSON_STRING.sub(b'""', raw)
    codes = np.frombuffer(bare, dtype=np.uint8)
    step = np.isin(codes, (0x5B, 0x7B)).astype(np.int32) - np.isin(codes, (0x5D, 0x7D))
    if step.size and int(np.cumsum(step).max()) > max_depth:
        raise ValueError(f"{what} {path}: nested deeper than {max_depth} levels; "
                         "is it the right file?")
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError, OverflowError) as e:
        raise ValueError(f"{what} {path}: not valid JSON ({e})") from None
