"""Small helpers that several floors share: file digests, number checks, plain JSON data.

Imports nothing of ours (it sits on the lowest floor, beside ``optics``).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

__all__ = ["check_fields", "check_float", "check_int", "from_plain", "noll_ranges", "sha256_file",
           "to_plain"]

_NONFINITE = ("inf", "-inf", "nan")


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
