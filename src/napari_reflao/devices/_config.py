"""Load a Micro-Manager config into a UniMMCore, reporting bad lines as ``file:line: problem``.

pymmcore-plus 0.18.1 stops at the first failing line with a long message, imports Python
device modules only when it reaches them, and merely *logs* device initialisation errors.
:func:`load_config` checks the whole file first (commands, argument counts, device labels,
``#py pyDevice`` modules and classes, C++ adapters on the search path, and environment checks a
device class offers, such as the Meadowlark SLM's Blink SDK), then loads it, then refuses a
configuration in which a Python device failed to initialise.

Bad files give bounded messages: a :class:`ConfigError` lists every problem in ``problems`` but
its message shows the first :data:`MAX_PROBLEMS_SHOWN` (each at most
:data:`MAX_PROBLEM_CHARS` characters, quoted lines cut short) and counts the rest, so a
megabyte of garbage is a few lines of error, not megabytes. A file over :data:`MAX_CONFIG_BYTES`
is refused unread.

Encodings: MMCore reads a config as bytes and passes them through; pymmcore-plus 0.18.1's
UniMMCore decodes it with ``Path.read_text()``, i.e. this system's locale encoding (UTF-8 on
Linux and macOS, usually Windows-1252 on Windows), and would stop on a Windows-written ``µ``
(byte 0xB5) with a bare ``UnicodeDecodeError``. :func:`validate_config` reads bytes: a line that
does not decode as the core will decode it is a problem ``file:line: not UTF-8 text (byte 0xb5
at column 21: 'µ' in Windows-1252) ...`` that says how to convert the file, and the rest of the
file is still checked (decoded as Windows-1252, Latin-1 for its five undefined bytes). The file
is refused rather than transcoded: UniMMCore loads a config from its path only, and loading a
transcoded copy would record the copy's path as the system configuration of every acquisition.

:func:`find_config` says where a config named relative to the working directory or the package
lies (:data:`DEFAULT_CONFIG`, the simulated rig's, by default).
"""

from __future__ import annotations

import importlib
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pymmcore_plus import CFGCommand, DeviceInitializationState

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = [
    "DEFAULT_CONFIG",
    "DEVICE_ROLES",
    "MAX_CONFIG_BYTES",
    "MAX_PROBLEMS_SHOWN",
    "MAX_PROBLEM_CHARS",
    "ConfigError",
    "ConfigProblem",
    "announce_current_devices",
    "find_config",
    "load_config",
    "shipped_configs",
    "validate_config",
]

DEFAULT_CONFIG = "mm_config/reflao_sim.cfg"
"""The simulated rig's config, relative to the working directory or the package
(:func:`find_config`; ``$NAPARI_REFLAO_CONFIG`` stands in for it)."""
MAX_CONFIG_BYTES = 16 << 20
"""Largest config file read (16 MiB); Micro-Manager configs are a few kB."""
MAX_PROBLEMS_SHOWN = 10
"""Problems a :class:`ConfigError` message shows; the others are counted."""
MAX_PROBLEM_CHARS = 1000
"""Longest problem line of a :class:`ConfigError` message (longer ones are cut, marked ...)."""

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
    """A config file cannot be loaded; ``problems`` lists each ``file:line: problem``.

    The message shows the first :data:`MAX_PROBLEMS_SHOWN` problems, one a line, each cut to
    :data:`MAX_PROBLEM_CHARS` characters, then how many more there are.
    """

    def __init__(self, problems: Sequence[ConfigProblem]) -> None:
        self.problems = tuple(problems)
        shown = [_cut(str(p), MAX_PROBLEM_CHARS) for p in self.problems[:MAX_PROBLEMS_SHOWN]]
        more = len(self.problems) - len(shown)
        if more > 0:
            shown.append(f"... and {more} more problem{'s' if more > 1 else ''} in the file")
        super().__init__("\n".join(shown))


def find_config(name: str | Path = DEFAULT_CONFIG) -> Path | None:
    """Where a config file lies: its resolved path, or ``None`` when it is nowhere.

    An absolute ``name`` is taken as it is. A relative one is looked up under the working
    directory, in the installed package (wheels ship every ``mm_config/*.cfg`` there) and in
    the source checkout of an editable install, in that order. A bare file name (no folder)
    not in the working directory is also looked up among the shipped configs
    (:func:`shipped_configs`), so ``reflao_demo_adapters.cfg`` names the package's copy.
    ``$NAPARI_REFLAO_CONFIG``, when set, replaces :data:`DEFAULT_CONFIG`.
    """
    if str(name) == DEFAULT_CONFIG:
        name = os.environ.get("NAPARI_REFLAO_CONFIG", DEFAULT_CONFIG)
    p = Path(name).expanduser()
    if p.is_absolute():
        return p if p.is_file() else None
    package = Path(__file__).resolve().parents[1]  # .../napari_reflao
    candidates = [Path.cwd() / p, package / p, package.parents[1] / p]  # cwd, wheel, src layout
    if len(p.parts) == 1:
        candidates += [d / p for d in _config_dirs()]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    return None


def _config_dirs() -> list[Path]:
    """The folders holding the shipped configs: the package's (a wheel), the source checkout's."""
    package = Path(__file__).resolve().parents[1]
    return [d for d in (package / "mm_config", package.parents[1] / "mm_config") if d.is_dir()]


def shipped_configs() -> dict[str, Path]:
    """The configs that come with napari-reflao, by file name (``reflao_sim.cfg``, ...).

    Returns
    -------
    dict of str to pathlib.Path
        File name -> where it lies: in the installed package (a wheel), else in the source
        checkout of an editable install; sorted by name.
    """
    found: dict[str, Path] = {}
    for d in _config_dirs():
        for f in sorted(d.glob("*.cfg")):
            found.setdefault(f.name, f.resolve())
    return dict(sorted(found.items()))


def _cut(text: str, limit: int) -> str:
    """``text`` cut to ``limit`` characters, the cut marked ``...``."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _quote(text: str, limit: int = 60) -> str:
    """``repr(text)`` for a message, cut to about ``limit`` characters."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + f"... ({len(text)} chars)"


_FALLBACK_ENCODING = "cp1252"  # what Micro-Manager on Windows writes; latin-1 for its gaps


def _core_encoding() -> str:
    """The encoding UniMMCore decodes a config with (``Path.read_text()``: the locale's)."""
    import locale

    return locale.getpreferredencoding(False)


def _read_config(path: Path) -> tuple[str | None, list[ConfigProblem]]:
    """A config's text and the problems of reading it (size, encoding), naming file and line.

    The text is ``None`` when the file cannot be read at all; lines that do not decode as the
    core will decode them are problems, and the text then decodes them as Windows-1252 so the
    rest of the file can still be checked.
    """
    name = str(path)
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            return None, [
                ConfigProblem(
                    name,
                    0,
                    f"the file is {size / 2**20:.1f} MiB, over the {MAX_CONFIG_BYTES >> 20} "
                    "MiB limit: not a Micro-Manager config (those are a few kB)",
                )
            ]
        data = path.read_bytes()
    except OSError as exc:
        return None, [ConfigProblem(name, 0, f"cannot read the file: {exc.strerror or exc}")]
    encoding = _core_encoding()
    try:
        return data.decode(encoding), []
    except UnicodeDecodeError:
        pass
    problems = []
    lines = []
    # latin-1 maps bytes to characters one to one: the lines split as the core splits them
    for n, raw in enumerate(data.decode("latin-1").splitlines(keepends=True), start=1):
        b = raw.encode("latin-1")
        try:
            lines.append(b.decode(encoding))
            continue
        except UnicodeDecodeError as exc:
            byte, col = b[exc.start], exc.start + 1
            char = _windows_text(bytes([byte]))
        problems.append(
            ConfigProblem(
                name,
                n,
                f"not {encoding} text (byte 0x{byte:02x} at column {col}: {char!r} in "
                f"Windows-1252); pymmcore-plus reads configs as {encoding}: re-save it as "
                f"{encoding} (iconv -f cp1252 -t utf-8 old.cfg > new.cfg)",
            )
        )
        lines.append(_windows_text(b))
    return "".join(lines), problems


def _windows_text(b: bytes) -> str:
    """``b`` decoded as Windows-1252, or Latin-1 where it uses one of cp1252's undefined bytes."""
    try:
        return b.decode(_FALLBACK_ENCODING)
    except UnicodeDecodeError:
        return b.decode("latin-1")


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
        names = ", ".join(shipped_configs()) or "none installed"
        return [ConfigProblem(name, 0, "config file does not exist; the shipped configs load by "
                                       f"name ({names}; `reflao config` lists them)")]
    text, problems = _read_config(p)
    if text is None:
        return problems
    lines = _lines(text)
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
            bad(n, f"unknown command {_quote(cmd)} (expected one of {', '.join(sorted(commands))})")
            continue
        if cmd in _REMOVED:
            bad(n, f"the {_quote(cmd)} command has been removed from the config format")
            continue
        arity = _ARITY.get(cmd)
        if arity and len(args) not in arity:
            want = " or ".join(str(a) for a in arity)
            bad(n, f"{cmd} takes {want} comma-separated arguments, got {len(args)}: {_quote(line)}")
            continue
        if cmd in ("Device", "pyDevice"):
            label, lib, dev = (a.strip() for a in args)
            if not label:
                bad(n, f"{cmd} line with an empty device label")
                continue
            if label in labels:
                bad(n, f"device label {_quote(label)} already used on line {labels[label]}")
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
                        f"device adapter {_quote(lib)} (for {_quote(label)}) is not on the adapter "
                        f"search path ({paths}); install Micro-Manager with that adapter and call "
                        "core.setDeviceAdapterSearchPaths([...]) (or pymmcore-plus's "
                        "'mmcore install')",
                    )
                else:
                    try:
                        available = tuple(core.getAvailableDevices(lib))
                    except Exception as e:
                        bad(n, f"device adapter {_quote(lib)} cannot be loaded: {e}")
                    else:
                        if dev not in available:
                            bad(
                                n,
                                f"adapter {_quote(lib)} has no device {_quote(dev)} "
                                f"(it has: {', '.join(available)})",
                            )
        elif cmd in ("Property", "Label", "Delay", "FocusDirection"):
            dev_label = args[0].strip()
            if dev_label not in labels:
                bad(n, f"{cmd} refers to device {_quote(dev_label)}, which no earlier line defines")
            elif cmd == "Property" and len(args) == 3:
                pre_init.setdefault(dev_label, {})[args[1].strip()] = args[2].strip()
            if cmd == "Label" and not args[1].strip().lstrip("-").isdigit():
                bad(n, f"Label state must be an integer, got {_quote(args[1])}")
            if cmd == "Delay" and not _is_number(args[1]):
                bad(n, f"Delay must be a number of milliseconds, got {_quote(args[1])}")
        elif cmd == "Parent":
            for lbl in args:
                if lbl.strip() not in labels:
                    bad(
                        n,
                        f"Parent refers to device {_quote(lbl.strip())}, which no earlier line "
                        "defines",
                    )
        elif cmd == "ConfigGroup" and len(args) in (4, 5) and args[2].strip() not in labels:
            bad(n, f"ConfigGroup refers to device {_quote(args[2].strip())}, which no line defines")
        elif cmd in ("PixelSize_um",) and not _is_number(args[1]):
            bad(n, f"PixelSize_um must be a number, got {_quote(args[1])}")

    for label, (n, cls) in py_classes.items():
        check = getattr(cls, "check_environment", None)
        if callable(check):
            msg = check(pre_init.get(label, {}))
            if msg:
                bad(n, f"device {_quote(label)}: {msg}")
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
        The ``.cfg`` file, or the name of a shipped config (``reflao_demo_adapters.cfg``:
        :func:`find_config`) when no such file is here.
    adapter_paths
        Device adapter folders to search for C++ ``Device`` lines (e.g.
        ``[mm_test_adapters.device_adapter_path()]``); default: the core's current paths.

    Raises
    ------
    ConfigError
        Listing every problem found before loading, the line that failed while loading, or the
        Python device that failed to initialise (UniMMCore only logs those).
    """
    p = Path(path).expanduser()
    p = (p if p.is_file() else find_config(p) or p).resolve()  # a shipped config by name
    if adapter_paths is not None:
        core.setDeviceAdapterSearchPaths([str(a) for a in adapter_paths])
    problems = validate_config(p, core)
    if problems:
        raise ConfigError(problems)
    text, _ = _read_config(p)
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
            for n, ln in _lines(text or "")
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
    announce_current_devices(core)


DEVICE_ROLES = ("Camera", "SLM", "Shutter", "Focus", "XYStage")
"""The core's device roles a config may give a Python device (``Property,Core,Camera,...``)."""


def announce_current_devices(core: Any, roles: Sequence[str] = DEVICE_ROLES) -> list[str]:
    """Announce the Python devices the core uses as its camera, SLM, ... (``propertyChanged``).

    When a config makes a Python device current (``#py Property,Core,Camera,CamFocus``),
    UniMMCore keeps it on its Python side and the C++ core announces
    ``propertyChanged("Core", "Camera", "")``. Widgets that follow that event, such as
    pymmcore-widgets' ``DefaultCameraExposureWidget`` (napari-micromanager's exposure box), then
    track no camera and grey out. This emits the real label for each of ``roles`` (default:
    camera, SLM, shutter, focus, XY stage) a Python device holds, as a C++ device's load does.
    :func:`load_config` calls it after every load. (A core with Qt signals delivers the C++
    core's announcements later, through the event loop: the napari-reflao widgets answer each
    of those in turn.)

    Returns
    -------
    list of str
        The roles announced (e.g. ``["Camera", "SLM"]``).
    """
    is_py = getattr(core, "isPyDevice", None)
    if is_py is None:  # a plain CMMCorePlus: the C++ core announced its own devices
        return []
    announced = []
    for role in roles:
        try:
            label = getattr(core, f"get{role}Device")()
        except Exception:  # a role this core cannot tell
            continue
        if label and is_py(label):
            core.events.propertyChanged.emit("Core", role, label)
            announced.append(role)
    return announced


def _init_error(core: Any, label: str) -> str:
    # UniMMCore keeps the exception on the device object; there is no public accessor.
    devices = getattr(core, "_pydevices", None)
    try:
        err = devices[label]._initialized_ if devices is not None else None
    except Exception:  # pragma: no cover - private API changed
        err = None
    return str(err) if isinstance(err, BaseException) else "see the pymmcore-plus log"
