"""Model files (DESIGN §5): safetensors weights + JSON metadata, written atomically, loaded safely.

A model is a directory with ``model.safetensors`` (the weights; the metadata is also embedded in
its header, so the file alone is self-describing) and ``model.json`` (:class:`ModelSpec` plus
the SHA-256 of the weights file). :func:`load_model` never unpickles: it reads safetensors only,
checks the hash, and validates the architecture, ``J``, kind and input shape against the
metadata and the tensor shapes.

Storage precision: a file may hold its weights in float32 or float16 (:data:`WEIGHTS_DTYPES`).
With ``weights_dtype="float16"`` every tensor of two or more dimensions (convolution kernels,
weight matrices: 99.9 % of a network's values) is stored in float16 and the one-dimensional ones
(biases, normalisation statistics, a variance head's temperatures) stay float32; the shipped
models are stored so, half the size, with predictions unchanged within 0.006 rad
(docs/networks.md). Loading casts every tensor to the module's dtype (float32), so inference and
fine-tuning always run on float32 weights.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import warnings
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from napari_reflao._util import atomic_write_bytes, atomic_write_text, read_json, sha256_file
from napari_reflao.network._architectures import (
    UncertaintyHead,
    _unwrap,
    attach_uncertainty,
    build_from_spec,
)
from napari_reflao.network.spec import LIMITS, SHIPPED_MODELS, ModelSpec

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

__all__ = [
    "METADATA_FILE",
    "SHIPPED_MODELS",
    "UNCERTAINTY_FORMAT",
    "UNCERTAINTY_METADATA_FILE",
    "UNCERTAINTY_WEIGHTS_FILE",
    "WEIGHTS_DTYPES",
    "WEIGHTS_FILE",
    "ModelFileError",
    "load_model",
    "load_uncertainty",
    "resolve_model_path",
    "save_model",
    "save_uncertainty",
]

WEIGHTS_FILE = "model.safetensors"
METADATA_FILE = "model.json"
_HEADER_KEY = "napari_reflao.model"  # safetensors header metadata entry holding the spec JSON
_MAX_METADATA_BYTES = 64 << 20  # a model.json is a few kB (its training history included)
WEIGHTS_DTYPES = ("float32", "float16")
"""How a model file may store its floating-point weights (loaded as float32 either way)."""
_FLOAT16_MAX = 65504.0  # largest finite float16
_MIN_FEATURE_STD = 1e-6  # a head's feature standardisation; training writes >= 1e-3


def _folder_mode() -> int:
    """The permissions ``mkdir`` gives a folder under the process's umask (0o755 for 022)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o777 & ~mask


def write_safetensors(
    path: str | os.PathLike[str], tensors: Mapping[str, torch.Tensor],
    metadata: Mapping[str, str] | None = None,
) -> Path:
    """Write a safetensors file atomically, with the permissions the umask gives.

    The file is serialised in memory and written by :func:`napari_reflao._util.atomic_write_bytes`
    (a temporary file in the same folder, flushed to disk, renamed over ``path``): a full disk or
    a crash leaves the previous file as it was, and the error is an ``OSError`` naming ``path``
    (safetensors' own writer reports neither the path nor, on some errors, anything at all).

    Raises
    ------
    OSError
        The file could not be written (``errno.ENOSPC`` for a full disk); ``path`` unchanged.
    ValueError
        Tensors safetensors cannot store (not contiguous, shared memory).
    """
    from safetensors import SafetensorError
    from safetensors.torch import save

    try:
        data = save(dict(tensors), metadata=None if metadata is None else dict(metadata))
    except SafetensorError as exc:
        raise ValueError(f"cannot store the tensors of {path}: {exc}") from None
    return atomic_write_bytes(Path(path), data)


def _reason(exc: OSError) -> str:
    """The system's words for an ``OSError`` ("No space left on device"), else its message."""
    cause = exc.__cause__ if isinstance(exc.__cause__, OSError) else exc
    return cause.strerror or str(cause)


def _parse_embedded(text: str, where: str) -> Any:
    """JSON metadata embedded in a safetensors header (bounded: no RecursionError escapes)."""
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise ModelFileError(f"the metadata embedded in {where} is corrupted: "
                             f"{type(exc).__name__}") from None


class ModelFileError(ValueError):
    """A model file is missing, truncated, tampered with, or does not match what was asked for."""


class _StaleHeadError(ModelFileError):
    """A variance head beside a model was trained on other weights (the model was replaced)."""


def _state_tensors(model: nn.Module, weights_dtype: str = "float32") -> dict[str, torch.Tensor]:
    """The module's tensors as they are written: on the CPU, in ``weights_dtype`` storage.

    ``"float16"`` stores the floating tensors of two or more dimensions in float16 (refusing any
    value beyond float16's range) and keeps the others as they are.
    """
    if weights_dtype not in WEIGHTS_DTYPES:
        raise ValueError(
            f"weights_dtype must be one of {', '.join(map(repr, WEIGHTS_DTYPES))}, "
            f"got {weights_dtype!r}"
        )
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    if weights_dtype == "float32":
        return tensors
    for k, t in tensors.items():
        if not t.is_floating_point() or t.dim() < 2:
            continue
        peak = float(t.abs().max()) if t.numel() else 0.0
        if not peak <= _FLOAT16_MAX:
            raise ValueError(
                f"tensor {k!r} holds {peak:.3g}, beyond float16's range (+/-{_FLOAT16_MAX:g}): "
                "save it with weights_dtype='float32'"
            )
        tensors[k] = t.to(torch.float16)
    return tensors


def save_model(
    model: nn.Module,
    spec: ModelSpec,
    path: str | os.PathLike[str],
    *,
    weights_dtype: str = "float32",
) -> Path:
    """Write a model directory: ``model.safetensors`` + ``model.json``.

    Parameters
    ----------
    model
        The network (a DistributedDataParallel wrapper is unwrapped).
    spec
        Its metadata; checked against the module's tensor shapes before anything is written.
    path
        Target directory; created, or replaced as a whole (the new files are written next to
        it first, so a crash never leaves a half-written model; a variance head in it is
        replaced too: save it again with :func:`save_uncertainty`).
    weights_dtype
        Storage of the weights, one of :data:`WEIGHTS_DTYPES`: ``"float32"`` (default, what
        training writes) or ``"float16"`` (half the file: the shipped models; tensors of two or
        more dimensions in float16, the others float32). :func:`load_model` reads either into
        float32.

    Returns
    -------
    pathlib.Path
        The model directory.

    Raises
    ------
    ValueError
        An unknown ``weights_dtype``, or a weight beyond float16's range (+/-65504).
    OSError
        A file could not be written (a full disk: ``errno.ENOSPC``), naming it; the previous
        model directory is left as it was.

    Every file is written whole (temporary file, ``fsync``, rename) with the permissions the
    umask gives (``0o666 & ~umask``, the folder ``0o777 & ~umask``).
    """
    model = _unwrap(model)
    tensors = _state_tensors(model, weights_dtype)
    _check_tensors(spec, {k: tuple(v.shape) for k, v in tensors.items()}, "the module")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = spec.to_dict()
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        weights = tmp / WEIGHTS_FILE
        try:
            write_safetensors(weights, tensors, {_HEADER_KEY: json.dumps(meta)})
            meta["weights_sha256"] = sha256_file(weights)
            atomic_write_text(tmp / METADATA_FILE,
                              json.dumps(meta, indent=2, allow_nan=False) + "\n")
        except OSError as exc:  # name the model, not the temporary folder it was written in
            raise OSError(exc.errno, f"could not write the model {path}: "
                          f"{_reason(exc)}; the previous model (if any) is kept") from exc
        os.chmod(tmp, _folder_mode())  # mkdtemp's 0700 would lock a shared folder's users out
        if path.exists():
            if not (path / METADATA_FILE).is_file() and any(path.iterdir()):
                raise ValueError(f"{path} exists and is not a model directory; not replacing it")
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def _check_tensors(spec: ModelSpec, shapes: Mapping[str, tuple[int, ...]], where: str) -> None:
    """Refuse tensors that do not fit the network described by ``spec``.

    The network is built on torch's meta device (shapes only, no memory), and refused beyond
    ``LIMITS["parameters"]`` weights before anything is allocated.
    """
    try:
        with torch.device("meta"):
            module = build_from_spec(spec)
    except ValueError as exc:
        raise ModelFileError(f"cannot build the network described by the metadata: {exc}") from None
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    n_weights = sum(math.prod(s) for s in expected.values())
    if n_weights > LIMITS["parameters"]:
        raise ModelFileError(
            f"the metadata describes a network of {n_weights:.3g} weights, beyond the limit of "
            f"{LIMITS['parameters']:.3g} ({4 * LIMITS['parameters'] >> 30} GiB of float32): "
            f"input_shape {list(spec.input_shape)}, arch_options {spec.arch_options}"
        )
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    if missing or unexpected:
        raise ModelFileError(
            f"the tensors of {where} are not those of architecture {spec.architecture!r} "
            f"(missing: {', '.join(missing[:4]) or 'none'}; "
            f"unexpected: {', '.join(unexpected[:4]) or 'none'})"
        )
    bad = [k for k in expected if expected[k] != tuple(shapes[k])]
    if bad:
        k = bad[0]
        hint = ""
        last = list(expected)[-1]
        if last in bad:
            hint = (
                f"; the output layer has {shapes[last][0]} outputs but the metadata says "
                f"{spec.n_outputs} ({len(spec.outputs)} x J={spec.n_modes})"
            )
        raise ModelFileError(
            f"tensor {k!r} of {where} has shape {tuple(shapes[k])} but architecture "
            f"{spec.architecture!r} with input shape {spec.input_shape} needs {expected[k]}"
            f"{hint}"
        )


def _read_metadata(path: Path) -> dict[str, Any]:
    try:
        size = path.stat().st_size
        if size > _MAX_METADATA_BYTES:
            raise ModelFileError(
                f"{path} is {size / 2**20:.0f} MiB, beyond the {_MAX_METADATA_BYTES >> 20} MiB a "
                "model.json can be (napari-reflao writes a few kB): not a model's metadata"
            )
        data = path.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        data.decode("utf-8")  # JSON is UTF-8 (RFC 8259); napari-reflao writes ASCII
    except UnicodeDecodeError as exc:
        raise ModelFileError(
            f"{path} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}): "
            "not the model.json napari-reflao wrote (edited in another encoding?)"
        ) from None
    try:  # bounded in nesting as in size (json's recursion has no bound of its own)
        meta = read_json(path, what="model metadata", max_bytes=_MAX_METADATA_BYTES)
    except OSError as exc:
        raise ModelFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ModelFileError(f"{path} is not valid JSON (truncated or edited?): "
                             f"{str(exc).removeprefix(f'model metadata {path}: ')}") from None
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path} does not hold a JSON object")
    return meta


def load_model(
    path: str | os.PathLike[str],
    *,
    architecture: str | None = None,
    n_modes: int | None = None,
    kind: str | None = None,
    input_shape: Sequence[int] | None = None,
    device: str | torch.device | None = None,
) -> tuple[nn.Module, ModelSpec]:
    """Load a model directory (or a single ``.safetensors`` file written by :func:`save_model`).

    Parameters
    ----------
    path
        Model directory, a single model ``.safetensors`` file, or a shipped model name
        (:data:`SHIPPED_MODELS`, see :func:`resolve_model_path`).
    architecture, n_modes, kind, input_shape
        What the caller expects; a model that differs is refused with a :class:`ModelFileError`.
    device
        Where to put the module (default CPU).

    Returns
    -------
    (module, spec)
        The network in evaluation mode and its metadata.

    Raises
    ------
    ModelFileError
        Missing, truncated or tampered files (the SHA-256 recorded in ``model.json`` does not
        match), metadata that does not match the tensors, or a model other than expected.
        Nothing is ever unpickled.
    """
    from safetensors import SafetensorError, safe_open

    path = resolve_model_path(path)
    if path.is_dir():
        meta_path, weights = path / METADATA_FILE, path / WEIGHTS_FILE
        if not meta_path.is_file() or not weights.is_file():
            raise ModelFileError(
                f"{path} is not a model directory (needs {METADATA_FILE} and {WEIGHTS_FILE})"
            )
        meta = _read_metadata(meta_path)
        recorded = meta.get("weights_sha256")
        if not isinstance(recorded, str):
            raise ModelFileError(f"{meta_path} has no weights_sha256 entry")
        if sha256_file(weights) != recorded:
            raise ModelFileError(
                f"{weights} does not match the SHA-256 recorded in {METADATA_FILE}: the file is "
                "truncated, modified or belongs to another model; refusing to load it"
            )
    elif path.is_file():
        weights, meta = path, {}
    else:
        raise ModelFileError(f"no model at {path}")
    unreadable = (SafetensorError, OSError, ValueError, RuntimeError)
    try:  # the header only: sizes are checked before any tensor is read
        with safe_open(str(weights), framework="pt") as f:
            header = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except unreadable as exc:
        raise ModelFileError(
            f"{weights} is not a readable safetensors file (truncated or corrupted?): {exc}"
        ) from None
    embedded = header.get(_HEADER_KEY)
    if not meta:
        if embedded is None:
            raise ModelFileError(f"{weights} carries no napari-reflao metadata")
        meta = _parse_embedded(embedded, str(weights))
        if not isinstance(meta, dict):
            raise ModelFileError(f"the metadata embedded in {weights} is not a JSON object")
    try:
        spec = ModelSpec.from_dict(meta)
    except ValueError as exc:
        raise ModelFileError(f"invalid model metadata in {path}: {exc}") from None
    if embedded is not None:
        try:
            inner = ModelSpec.from_dict(_parse_embedded(embedded, str(weights)))
        except (ValueError, TypeError, AttributeError):
            inner = None
        if inner != spec:
            raise ModelFileError(
                f"{METADATA_FILE} and the metadata embedded in {WEIGHTS_FILE} disagree in {path}"
            )
    expect = {"architecture": architecture, "n_modes": n_modes, "kind": kind}
    for name, want in expect.items():
        have = getattr(spec, name)
        if want is not None and want != have:
            raise ModelFileError(f"model {path} has {name}={have!r}, expected {want!r}")
    if input_shape is not None and tuple(int(s) for s in input_shape) != spec.input_shape:
        raise ModelFileError(
            f"model {path} takes input shape {spec.input_shape}, expected {tuple(input_shape)}"
        )
    _check_tensors(spec, shapes, str(weights))
    try:
        with safe_open(str(weights), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in shapes}
    except unreadable as exc:
        raise ModelFileError(
            f"{weights} is not a readable safetensors file (truncated or corrupted?): {exc}"
        ) from None
    module = build_from_spec(spec)
    tensors = _as_module_dtypes(tensors, module.state_dict(), weights)
    module.load_state_dict(tensors, strict=True)
    module.eval()
    if path.is_dir() and (path / UNCERTAINTY_METADATA_FILE).is_file():
        try:
            head, _ = load_uncertainty(path, spec, model_weights_sha256=meta["weights_sha256"])
        except _StaleHeadError as exc:  # the model was retrained: it loads, without sigmas
            warnings.warn(str(exc), UserWarning, stacklevel=2)
        else:
            attach_uncertainty(module, head)
    if device is not None:
        module.to(device)
    return module, spec


def _as_module_dtypes(
    tensors: dict[str, torch.Tensor], expected: Mapping[str, torch.Tensor], weights: Path
) -> dict[str, torch.Tensor]:
    """The file's tensors cast to the module's dtypes; refuses other dtypes, NaN and inf.

    A floating tensor may be stored in any of :data:`WEIGHTS_DTYPES` (float16 is widened to the
    module's float32 exactly); an integer tensor (a batch-norm counter) must match exactly.
    """
    stored = {getattr(torch, d) for d in WEIGHTS_DTYPES}
    out = {}
    for k, t in tensors.items():
        want = expected[k].dtype
        if t.dtype != want and not (want.is_floating_point and t.dtype in stored):
            allowed = " or ".join(WEIGHTS_DTYPES) if want.is_floating_point else str(want)
            raise ModelFileError(
                f"tensor {k!r} in {weights} has dtype {t.dtype}, expected {allowed}"
            )
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ModelFileError(f"tensor {k!r} in {weights} contains NaN or inf")
        out[k] = t.to(want)
    return out


def resolve_model_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A model path, or the directory of a shipped model (:data:`SHIPPED_MODELS`).

    Parameters
    ----------
    name_or_path
        An existing file or directory, or a name of :data:`SHIPPED_MODELS` (``"network2"``,
        ``"network3"``, trained on the paper's recipe; ``"network2-range"``,
        ``"network3-range"``, fine-tuned over a range of strengths and spectra), resolved to
        ``napari_reflao/models/<name>/`` inside the installed package.

    Raises
    ------
    ModelFileError
        A shipped name whose model is not installed.
    """
    p = Path(name_or_path)
    if p.exists() or str(name_or_path) not in SHIPPED_MODELS:
        return p
    name = str(name_or_path)
    shipped = Path(str(resources.files("napari_reflao"))) / "models" / name
    if not (shipped / METADATA_FILE).is_file():
        raise ModelFileError(
            f"the shipped model {name!r} is not installed (expected {shipped}); train one with "
            f"`reflao train --preset {name}` and pass its model directory instead"
        )
    return shipped


# ---------------------------------------------------------------- variance heads (uncertainty)
UNCERTAINTY_WEIGHTS_FILE = "uncertainty.safetensors"
UNCERTAINTY_METADATA_FILE = "uncertainty.json"
UNCERTAINTY_FORMAT = "napari-reflao-uncertainty"
_UNCERTAINTY_VERSION = 1
_UNCERTAINTY_HEADER_KEY = "napari_reflao.uncertainty"


def save_uncertainty(
    head: UncertaintyHead,
    meta: Mapping[str, Any],
    path: str | os.PathLike[str],
    *,
    weights_dtype: str = "float32",
) -> Path:
    """Write a variance head beside a model: ``uncertainty.safetensors`` + ``uncertainty.json``.

    Parameters
    ----------
    head
        The trained head (its calibration scale included).
    meta
        Plain JSON: at least ``model_weights_sha256`` (the SHA-256 of the ``model.safetensors``
        whose residuals it was trained on: a head belongs to one mean network), ``outputs`` and
        ``n_modes``; calibration and training records are kept as they are.
    path
        Directory (a model directory, or any folder); created if missing. The weights are
        written first and the JSON last, each atomically: a crash leaves no ``uncertainty.json``
        pointing at other weights (the loader checks the hash).
    weights_dtype
        Storage of the weights, as :func:`save_model`'s: ``"float16"`` keeps the feature
        statistics and the temperatures (one-dimensional) in float32.

    Returns
    -------
    pathlib.Path
        The directory.
    """
    if not isinstance(meta.get("model_weights_sha256"), str):
        raise ValueError("meta must name the model_weights_sha256 of the network the head is for")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    record = {
        "format": UNCERTAINTY_FORMAT, "format_version": _UNCERTAINTY_VERSION,
        **dict(meta),
        "n_features": head.n_features, "n_outputs": head.n_outputs, "hidden": head.hidden,
        "sigma_scale": [float(v) for v in head.sigma_scale],
    }
    record.pop("weights_sha256", None)
    tensors = _state_tensors(head, weights_dtype)
    weights, meta_path = path / UNCERTAINTY_WEIGHTS_FILE, path / UNCERTAINTY_METADATA_FILE
    # both new files complete under temporary names before either replaces its predecessor:
    # a full disk leaves the previous head as it was
    new_weights = weights.with_name(f".{weights.name}.new")
    new_meta = meta_path.with_name(f".{meta_path.name}.new")
    try:
        write_safetensors(new_weights, tensors,
                          {_UNCERTAINTY_HEADER_KEY: json.dumps(record, allow_nan=False)})
        record["weights_sha256"] = sha256_file(new_weights)
        atomic_write_text(new_meta, json.dumps(record, indent=2, allow_nan=False) + "\n")
        os.replace(new_weights, weights)
        os.replace(new_meta, meta_path)
    finally:
        new_weights.unlink(missing_ok=True)
        new_meta.unlink(missing_ok=True)
    return path


def _head_shapes(n_features: int, n_outputs: int, hidden: int) -> dict[str, tuple[int, ...]]:
    """The tensor shapes of an :class:`UncertaintyHead` (built on the meta device: no memory)."""
    with torch.device("meta"):
        head = UncertaintyHead(n_features, n_outputs, hidden=hidden)
    return {k: tuple(v.shape) for k, v in head.state_dict().items()}


def _feature_width(spec: ModelSpec) -> int | None:
    """Width of the features entering the network's output layer (``None``: not known)."""
    try:
        with torch.device("meta"):
            module = build_from_spec(spec)
    except ValueError:
        return None
    last = getattr(getattr(module, "head", None), "__getitem__", lambda _: None)(-1)
    return int(last.in_features) if isinstance(last, nn.Linear) else None


def load_uncertainty(
    path: str | os.PathLike[str],
    spec: ModelSpec | None = None,
    *,
    model_weights_sha256: str | None = None,
) -> tuple[UncertaintyHead, dict[str, Any]]:
    """Read a variance head written by :func:`save_uncertainty` (never unpickles).

    Parameters
    ----------
    path
        The directory holding ``uncertainty.json`` and ``uncertainty.safetensors``.
    spec
        The mean network's metadata: the head must predict its outputs and modes.
    model_weights_sha256
        SHA-256 of the mean network's weights: a head trained on another network's residuals
        is refused.

    Returns
    -------
    (head, meta)
        The head in evaluation mode (CPU) and its metadata (calibration and coverage records).

    Raises
    ------
    ModelFileError
        Missing, truncated or tampered files; an ``uncertainty.json`` that differs from the copy
        in the (hashed) weights header; tensor shapes other than the declared sizes (checked on
        the header, before anything is allocated); a head whose feature width is not the
        network's (``spec``); a ``feature_std`` below 1e-6 or a ``sigma_scale`` <= 0 (its sigmas
        would be NaN, inf or meaningless). ``_StaleHeadError`` (a ``ModelFileError``): a head
        of another network's weights.
    """
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    meta_path, weights = path / UNCERTAINTY_METADATA_FILE, path / UNCERTAINTY_WEIGHTS_FILE
    if not meta_path.is_file() or not weights.is_file():
        raise ModelFileError(
            f"{path} holds no variance head (needs {UNCERTAINTY_METADATA_FILE} and "
            f"{UNCERTAINTY_WEIGHTS_FILE})"
        )
    meta = _read_metadata(meta_path)
    if meta.get("format") != UNCERTAINTY_FORMAT:
        raise ModelFileError(f"{meta_path} is not a napari-reflao variance head")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > _UNCERTAINTY_VERSION:
        raise ModelFileError(
            f"{meta_path} has format version {version!r}, newer than this napari-reflao reads "
            f"({_UNCERTAINTY_VERSION}); update napari-reflao"
        )
    if sha256_file(weights) != meta.get("weights_sha256"):
        raise ModelFileError(
            f"{weights} does not match the SHA-256 recorded in {UNCERTAINTY_METADATA_FILE}: "
            "truncated, modified or another head's; refusing to load it"
        )
    # every piece of metadata is covered by the hash: the weights file's header holds the same
    # record (all but the hash itself), and only its header is read before the sizes are known
    unreadable = (SafetensorError, OSError, ValueError, RuntimeError)
    try:
        with safe_open(str(weights), framework="pt") as f:
            header = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except unreadable as exc:
        raise ModelFileError(f"{weights} is not a readable safetensors file: {exc}") from None
    embedded = header.get(_UNCERTAINTY_HEADER_KEY)
    if embedded is None:
        raise ModelFileError(f"{weights} carries no napari-reflao variance-head metadata")
    inner = _parse_embedded(embedded, str(weights))
    if inner != {k: v for k, v in meta.items() if k != "weights_sha256"}:
        raise ModelFileError(
            f"{meta_path} and the metadata embedded in {UNCERTAINTY_WEIGHTS_FILE} disagree "
            "(edited by hand?): refusing to load the head"
        )
    if model_weights_sha256 is not None and meta.get("model_weights_sha256") != (
        model_weights_sha256
    ):
        raise _StaleHeadError(
            f"the variance head in {path} was trained on another network's residuals (its "
            "model_weights_sha256 is not this model's): the model loads without sigmas; train "
            "one for it with `reflao train-uncertainty --attach`, or delete uncertainty.json "
            "and uncertainty.safetensors"
        )
    sizes = {k: meta.get(k) for k in ("n_features", "n_outputs", "hidden")}
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in sizes.values()):
        raise ModelFileError(f"{meta_path} lacks n_features / n_outputs / hidden (integers >= 1)")
    n_features, n_outputs, hidden = (int(v) for v in sizes.values())  # type: ignore[arg-type]
    if max(n_features, hidden) > LIMITS["dense"] or n_outputs > 2 * LIMITS["n_modes"]:
        raise ModelFileError(f"{meta_path} describes a head beyond the size limits")
    if spec is not None and (n_outputs != spec.n_outputs or list(meta.get("outputs", [])) != list(
        spec.outputs
    )):
        raise ModelFileError(
            f"the variance head in {path} has {n_outputs} outputs {meta.get('outputs')} but the "
            f"model predicts {spec.n_outputs} ({list(spec.outputs)}, J={spec.n_modes})"
        )
    width = None if spec is None else _feature_width(spec)
    if spec is not None and width is not None and n_features != width:
        raise ModelFileError(
            f"the variance head {weights} takes {n_features} features but the network's output "
            f"layer sees {width} ({spec.architecture!r}, input {list(spec.input_shape)}): "
            "a head of another network; refusing to load it"
        )
    expected = _head_shapes(n_features, n_outputs, hidden)
    if set(shapes) != set(expected):
        raise ModelFileError(f"{weights} does not hold the tensors of a variance head")
    for k, shape in shapes.items():
        if shape != expected[k]:
            raise ModelFileError(
                f"tensor {k!r} in {weights} has shape {shape}, but {UNCERTAINTY_METADATA_FILE} "
                f"declares a head that needs {expected[k]}"
            )
    n_weights = sum(math.prod(s) for s in expected.values())
    if n_weights > LIMITS["parameters"]:
        raise ModelFileError(f"{meta_path} describes a head of {n_weights:.3g} weights, beyond "
                             f"the limit of {LIMITS['parameters']:.3g}")
    try:
        with safe_open(str(weights), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in shapes}
    except unreadable as exc:
        raise ModelFileError(f"{weights} is not a readable safetensors file: {exc}") from None
    head = UncertaintyHead(n_features, n_outputs, hidden=hidden)
    head.load_state_dict(_as_module_dtypes(tensors, head.state_dict(), weights), strict=True)
    _check_head_values(head, weights)
    head.eval()
    return head, meta


def _check_head_values(head: UncertaintyHead, weights: Path) -> None:
    """Refuse a head whose sigmas cannot be finite and positive (finiteness checked before).

    ``feature_std`` divides the features: a zero (or denormal) one gives inf or NaN sigmas for
    every stack; ``sigma_scale`` multiplies the sigmas: one <= 0 gives sigmas that say nothing.
    """
    std = head.feature_std
    low = torch.nonzero(~(std >= _MIN_FEATURE_STD)).flatten()
    if low.numel():
        i = int(low[0])
        raise ModelFileError(
            f"the variance head {weights} has feature_std {float(std[i]):.3g} for feature {i} "
            f"({low.numel()} of {std.numel()} below {_MIN_FEATURE_STD:g}; napari-reflao writes "
            ">= 1e-3): its sigmas would be NaN or inf; retrain it with `reflao "
            "train-uncertainty`"
        )
    scale = head.sigma_scale
    bad = torch.nonzero(~(scale > 0)).flatten()
    if bad.numel():
        i = int(bad[0])
        raise ModelFileError(
            f"the variance head {weights} has sigma_scale {float(scale[i]):.3g} for output {i}: "
            "a temperature must be > 0; retrain it with `reflao train-uncertainty`"
        )
