"""Load a Micro-Manager config into a UniMMCore, reporting bad lines as ``file:line: problem``.

pymmcore-plus 0.18.1 stops at the first failing line with a long message, imports Python
device modules only when it reaches them, and merely *logs* device initialisation errors.
:func:`load_config` checks the whole file first (commands, argument counts, device labels,
``#py pyDevice`` modules and classes, C++ adapters on the search path, and environment checks a
device class offers, such as the Meadowlark SLM's Blink SDK), then loads it, then refuses a
configuration in which a Python device failed to initialise.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pymmcore_plus import CFGCommand, DeviceInitializationState

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["ConfigError", "ConfigProblem", "load_config", "validate_config"]

_PY_PREFIX = "#py "
_ARITY: dict[str, tuple[int, ...]] = {
    "Device": (3,),
    "pyDevice": (3,),
    "Property": (2, 3),
    "Label": (3,),
    "ConfigGroup": (1, 4, 5),
    "Delay": (2,),
    "Parent": (2,),
    "FocusDirection": (2,),
    "ConfigPixelSize": (4,),
    "PixelSize_um": (2,),
    "PixelSizeAffine": (7,),
    "PixelSizeAngle_dxdz": (2,),
    "PixelSizeAngle_dydz": (2,),
    "PixelSizeOptimalZ_Um": (2,),
    "Equipment": (),
    "ImageSynchro": (),
    "Config": (),
}
_REMOVED = {"Equipment", "ImageSynchro"}


@dataclass(frozen=True)
class ConfigProblem:
    """One problem in a config file: where (file, 1-based line) and what."""

    path: str
    line: int
    message: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.message}"


class ConfigError(ValueError):
    """A config file cannot be loaded; ``problems`` lists each ``file:line: problem``."""

    def __init__(self, problems: Sequence[ConfigProblem]) -> None:
        self.problems = tuple(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


def _lines(text: str) -> list[tuple[int, str]]:
    out = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip("\r").strip()
        if not line:
            continue
        if line.startswith(_PY_PREFIX):
            line = line[len(_PY_PREFIX) :].lstrip()
        if line.startswith("#"):
            continue
        out.append((n, line))
    return out


def _check_py_device(module: str, cls_name: str) -> tuple[str | None, Any]:
    from pymmcore_plus.experimental.unicore import Device

    try:
        mod = importlib.import_module(module)
    except Exception as e:  # ImportError, or an error while importing
        return f"Python device module {module!r} cannot be imported: {e}", None
    cls = getattr(mod, cls_name, None)
    if cls is None:
        public = sorted(
            n for n, v in vars(mod).items() if isinstance(v, type) and issubclass(v, Device)
        )
        return (
            f"Python device class {cls_name!r} not found in module {module!r}"
            + (f" (device classes there: {', '.join(public)})" if public else ""),
            None,
        )
    if not (isinstance(cls, type) and issubclass(cls, Device)):
        return f"{module}.{cls_name} is not a UniMMCore Device class", None
    return None, cls


def validate_config(path: str | Path, core: Any = None) -> list[ConfigProblem]:
    """Check a config file without loading it; the problems found (empty when it looks fine).

    Parameters
    ----------
    path
        The ``.cfg`` file.
    core
        A core whose device adapter search path is used to check C++ ``Device`` lines;
        ``None`` skips those checks.

    Returns
    -------
    list of ConfigProblem
        In file order; ``str(problem)`` reads ``file:line: what is wrong``.
    """
    p = Path(path)
    name = str(p)
    if not p.is_file():
        return [ConfigProblem(name, 0, "config file does not exist")]
    lines = _lines(p.read_text())
    problems: list[ConfigProblem] = []
    labels: dict[str, int] = {"Core": 0}
    py_classes: dict[str, tuple[int, Any]] = {}
    pre_init: dict[str, dict[str, str]] = {}
    adapters: tuple[str, ...] | None = None
    if core is not None:
        try:
            adapters = tuple(core.getDeviceAdapterNames())
        except Exception:  # pragma: no cover - core without adapter support
            adapters = None
    commands = {c.value for c in CFGCommand if c.value != ","} | {"pyDevice"}

    def bad(n: int, msg: str) -> None:
        problems.append(ConfigProblem(name, n, msg))

    for n, line in lines:
        cmd, *args = line.split(",")
        if cmd not in commands:
            bad(n, f"unknown command {cmd!r} (expected one of {', '.join(sorted(commands))})")
            continue
        if cmd in _REMOVED:
            bad(n, f"the {cmd!r} command has been removed from the config format")
            continue
        arity = _ARITY.get(cmd)
        if arity and len(args) not in arity:
            want = " or ".join(str(a) for a in arity)
            bad(n, f"{cmd} takes {want} comma-separated arguments, got {len(args)}: {line!r}")
            continue
        if cmd in ("Device", "pyDevice"):
            label, lib, dev = (a.strip() for a in args)
            if not label:
                bad(n, f"{cmd} line with an empty device label")
                continue
            if label in labels:
                bad(n, f"device label {label!r} already used on line {labels[label]}")
                continue
            labels[label] = n
            if cmd == "pyDevice":
                msg, cls = _check_py_device(lib, dev)
                if msg:
                    bad(n, msg)
                else:
                    py_classes[label] = (n, cls)
            elif adapters is not None:
                if lib not in adapters:
                    paths = ", ".join(core.getDeviceAdapterSearchPaths()) or "none"
                    bad(
                        n,
                        f"device adapter {lib!r} (for {label!r}) is not on the adapter search "
                        f"path ({paths}); install Micro-Manager with that adapter and call "
                        "core.setDeviceAdapterSearchPaths([...]) (or pymmcore-plus's "
                        "'mmcore install')",
                    )
                else:
                    try:
                        available = tuple(core.getAvailableDevices(lib))
                    except Exception as e:
                        bad(n, f"device adapter {lib!r} cannot be loaded: {e}")
                    else:
                        if dev not in available:
                            bad(
                                n,
                                f"adapter {lib!r} has no device {dev!r} "
                                f"(it has: {', '.join(available)})",
                            )
        elif cmd in ("Property", "Label", "Delay", "FocusDirection"):
            dev_label = args[0].strip()
            if dev_label not in labels:
                bad(n, f"{cmd} refers to device {dev_label!r}, which no earlier line defines")
            elif cmd == "Property" and len(args) == 3:
                pre_init.setdefault(dev_label, {})[args[1].strip()] = args[2].strip()
            if cmd == "Label" and not args[1].strip().lstrip("-").isdigit():
                bad(n, f"Label state must be an integer, got {args[1]!r}")
            if cmd == "Delay" and not _is_number(args[1]):
                bad(n, f"Delay must be a number of milliseconds, got {args[1]!r}")
        elif cmd == "Parent":
            for lbl in args:
                if lbl.strip() not in labels:
                    bad(
                        n, f"Parent refers to device {lbl.strip()!r}, which no earlier line defines"
                    )
        elif cmd == "ConfigGroup" and len(args) in (4, 5) and args[2].strip() not in labels:
            bad(n, f"ConfigGroup refers to device {args[2].strip()!r}, which no line defines")
        elif cmd in ("PixelSize_um",) and not _is_number(args[1]):
            bad(n, f"PixelSize_um must be a number, got {args[1]!r}")

    for label, (n, cls) in py_classes.items():
        check = getattr(cls, "check_environment", None)
        if callable(check):
            msg = check(pre_init.get(label, {}))
            if msg:
                bad(n, f"device {label!r}: {msg}")
    problems.sort(key=lambda q: q.line)
    return problems


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


_LINE_RE = re.compile(r"at line (\d+)")


def load_config(core: Any, path: str | Path, *, adapter_paths: Sequence[str] | None = None) -> None:
    """Validate, then load a config into ``core``; raise :class:`ConfigError` with ``file:line``.

    Parameters
    ----------
    core
        A ``UniMMCore`` (Python ``#py pyDevice`` lines need it).
    path
        The ``.cfg`` file.
    adapter_paths
        Device adapter folders to search for C++ ``Device`` lines (e.g.
        ``[mm_test_adapters.device_adapter_path()]``); default: the core's current paths.

    Raises
    ------
    ConfigError
        Listing every problem found before loading, the line that failed while loading, or the
        Python device that failed to initialise (UniMMCore only logs those).
    """
    p = Path(path).expanduser().resolve()
    if adapter_paths is not None:
        core.setDeviceAdapterSearchPaths([str(a) for a in adapter_paths])
    problems = validate_config(p, core)
    if problems:
        raise ConfigError(problems)
    try:
        core.loadSystemConfiguration(str(p))
    except Exception as e:
        m = _LINE_RE.search(str(e))
        line = int(m.group(1)) if m else 0
        msg = str(e.__cause__) if e.__cause__ is not None else str(e)
        raise ConfigError([ConfigProblem(str(p), line, msg.strip())]) from e
    failed = []
    for label in core.getLoadedDevices():
        if label == "Core" or not core.isPyDevice(label):
            continue
        state = core.getDeviceInitializationState(label)
        if state == DeviceInitializationState.InitializationFailed:
            failed.append(label)
    if failed:
        lines = {
            ln.split(",")[1].strip(): n
            for n, ln in _lines(p.read_text())
            if ln.startswith("pyDevice,")
        }
        problems = []
        for label in failed:
            reason = _init_error(core, label)
            problems.append(
                ConfigProblem(
                    str(p), lines.get(label, 0), f"device {label!r} failed to initialise: {reason}"
                )
            )
        raise ConfigError(problems)


def _init_error(core: Any, label: str) -> str:
    # UniMMCore keeps the exception on the device object; there is no public accessor.
    devices = getattr(core, "_pydevices", None)
    try:
        err = devices[label]._initialized_ if devices is not None else None
    except Exception:  # pragma: no cover - private API changed
        err = None
    return str(err) if isinstance(err, BaseException) else "see the pymmcore-plus log"
