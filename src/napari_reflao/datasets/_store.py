"""Dataset storage: one zarr v3 store of focus stacks and the coefficients that made them.

Layout (``shared/DESIGN.md`` section 5, details in ``docs/datasets.md``)::

    <path>/                     zarr v3 group; its attributes describe the dataset
      images        (N, P, M, M) uint8      camera planes of each sample, counts
      coefficients  (N, 2, J)    float32    row 0 excitation, row 1 detection, radians

Both arrays are pre-allocated to ``n_target`` samples and chunked along ``N`` in chunks of
``chunk_size`` samples. ``images`` is *sharded*: one shard (one file) holds a whole chunk, written
in one atomic file write, and inside it every sample is its own compressed inner chunk, so a
single sample is read without decompressing its neighbours. ``coefficients`` uses plain chunks of
the same length.

Appends are atomic per chunk: :meth:`DatasetStore.append` writes the chunk's images, then its
coefficients, and only then raises the ``n_completed`` attribute. Every reader stops at
``n_completed``; a chunk torn by a killed process (files half-written, or written but not yet
counted) is invisible, and a resumed generation rewrites it.

Lost data never reads back silently. zarr returns the fill value for a chunk that is not there,
so :func:`open_store` validates the metadata against the attributes and checks that the file of
every counted chunk exists (one ``stat`` per chunk and array), every read re-checks the files it
touches and turns a chunk that does not decode into :class:`CorruptStoreError`, naming the
chunk, its samples and the repair (``docs/datasets.md``, "Verification and repair").
"""

from __future__ import annotations

import json
import os
import shutil
import stat
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeGuard

import numpy as np

from napari_reflao import __version__
from napari_reflao._util import to_plain

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping, Sequence

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "STORE_FORMAT",
    "CorruptStoreError",
    "DatasetStore",
    "NotADatasetStoreError",
    "StoreExistsError",
    "check_target",
    "create_store",
    "iter_batches",
    "open_store",
    "split_indices",
]

STORE_FORMAT = "napari-reflao/focus-stack-dataset"
"""Value of the ``format`` attribute that marks a store as ours."""

FORMAT_VERSION = 1
"""Layout version written into ``format_version``; readers refuse newer versions."""

DEFAULT_CHUNK_SIZE = 128
"""Samples per chunk (one atomic append; 14 MB of 3 x 192 x 192 images before compression)."""

RECIPE = "harmonic 1.5*pi/n over Z2..ZJ, shuffled, random signs (napari_reflao.datasets)"
"""Description of the modulation recipe written into the ``recipe`` attribute."""


class StoreExistsError(FileExistsError, ValueError):
    """A dataset store (or other data) already exists where a new one was asked for."""


class NotADatasetStoreError(FileNotFoundError, ValueError):
    """The path does not exist or does not hold a napari-reflao dataset store."""


class CorruptStoreError(ValueError):
    """A dataset store is damaged: data it counts is lost, or its metadata was edited.

    Raised by every read path (:func:`open_store`, :meth:`DatasetStore.read`,
    :func:`iter_batches`, ``FocusStackDataset``, resuming) instead of reading fill values or
    failing deep inside zarr. The message is one line: the store, the damaged file (a chunk such
    as ``images/c/1/0/0/0`` with the samples it holds, or a metadata file) and what to do.

    Attributes
    ----------
    path
        The store.
    key
        The damaged file, relative to the store (``"images/c/1/0/0/0"``,
        ``"coefficients/zarr.json"``, ``"zarr.json"``), or ``None``.
    samples
        Half-open range ``(start, stop)`` of the samples the damaged chunk holds, or ``None``
        for metadata.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | Path,
        key: str | None = None,
        samples: tuple[int, int] | None = None,
    ) -> None:
        super().__init__(message)
        self.path = Path(path)
        self.key = key
        self.samples = samples


def repair_command(path: str | Path) -> str:
    """The command that repairs a damaged store (re-renders lost chunks, rewrites metadata)."""
    return f"reflao simulate --resume --repair --out {path}"


def _samples_text(samples: tuple[int, int]) -> str:
    lo, hi = samples
    return f"sample {lo}" if hi - lo == 1 else f"samples {lo}-{hi - 1}"


def _chunk_error(
    path: Path, key: str, samples: tuple[int, int], problem: str, more: Sequence[str] = ()
) -> CorruptStoreError:
    """The error for a counted chunk that is lost (``more``: further damaged chunks' keys)."""
    also = ""
    if more:
        shown = ", ".join(more[:3]) + (f" and {len(more) - 3} more" if len(more) > 3 else "")
        also = f" (also damaged: {shown})"
    return CorruptStoreError(
        f"dataset store {path} is damaged: chunk {key} ({_samples_text(samples)}) {problem}"
        f"{also}; run `{repair_command(path)}` to re-render the lost samples from (seed, index)",
        path=path, key=key, samples=samples,
    )


def _array_meta_error(path: Path, name: str, problem: str) -> CorruptStoreError:
    """The error for an array's ``zarr.json`` that contradicts the store's attributes."""
    key = f"{name}/zarr.json"
    return CorruptStoreError(
        f"dataset store {path} is damaged: {key} {problem}; run `{repair_command(path)}` to "
        "rewrite it from the store's attributes",
        path=path, key=key,
    )


def _root_error(path: Path, problem: str) -> CorruptStoreError:
    """The error for damaged root attributes (the dataset's description: nothing rebuilds it)."""
    return CorruptStoreError(
        f"dataset store {path} is damaged: {problem}; restore {path / 'zarr.json'} from a "
        "backup, or delete the store and generate it again",
        path=path, key="zarr.json",
    )


def _one_line(exc: BaseException, limit: int = 120) -> str:
    """``Type: message`` of an exception on one line, at most ``limit`` characters."""
    # the first sentence only: zarr's checksum error goes on with raw bytes reprs
    text = " ".join(f"{type(exc).__name__}: {str(exc).split('. ')[0]}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _settle_zarr(timeout_s: float = 10.0) -> None:
    """Let zarr's event loop finish the reads that a failed read left in flight.

    zarr gathers a read's chunk tasks on its own event-loop thread; when one fails, the others
    are still pending, and a process that exits right after the error (a CLI) destroys them:
    a flood of ``Task was destroyed but it is pending!`` on stderr. Waiting for them (a few
    milliseconds) keeps a failed read's shutdown clean. Best effort: never hides the real error.
    """
    import asyncio

    try:
        from zarr.core.sync import sync
    except ImportError:  # pragma: no cover - zarr layout changed; nothing to settle then
        return

    async def others_done() -> None:
        me = asyncio.current_task()
        pending = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
        if pending:
            await asyncio.wait(pending, timeout=timeout_s)

    try:
        sync(others_done())
    except Exception:  # the caller raises the error that matters
        pass



def first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    """Dotted name of the first place where two plain-JSON values differ (``None`` if equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            name = f"{prefix}.{key}" if prefix else key
            if key not in a or key not in b:
                return name
            diff = first_difference(a[key], b[key], name)
            if diff is not None:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = first_difference(x, y, f"{prefix}[{k}]")
            if diff is not None:
                return diff
        return None
    return None if a == b else (prefix or "<value>")


def lookup(tree: Any, dotted: str) -> Any:
    """Value at a dotted name produced by :func:`first_difference` (``None`` if absent)."""
    node = tree
    for part in dotted.replace("[", ".[").split("."):
        if not part:
            continue
        try:
            node = node[int(part[1:-1])] if part.startswith("[") else node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- the store
def _zarr() -> Any:
    import zarr

    return zarr


def _image_codecs() -> list[Any]:
    from zarr.codecs import BloscCodec

    # lz4 + bit shuffle: 3.3x on noisy 8-bit stacks and the fastest of the codecs we measured
    # (docs/datasets.md); bit shuffle separates the mostly-zero high bits of dim pixels.
    return [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle", typesize=1)]


def _coefficient_codecs() -> list[Any]:
    from zarr.codecs import ZstdCodec

    return [ZstdCodec(level=3)]


def _create_arrays(
    group: Any, n: int, shape: tuple[int, ...], chunk_size: int, n_modes: int
) -> None:
    """The two arrays of a store (also how a damaged array ``zarr.json`` is rebuilt)."""
    group.create_array(
        "images",
        shape=(n, *shape),
        chunks=(1, *shape),
        shards=(chunk_size, *shape),
        dtype="uint8",
        fill_value=0,
        compressors=_image_codecs(),
        dimension_names=("sample", "plane", "y", "x"),
    )
    group.create_array(
        "coefficients",
        shape=(n, 2, n_modes),
        chunks=(chunk_size, 2, n_modes),
        dtype="float32",
        fill_value=0.0,
        compressors=_coefficient_codecs(),
        dimension_names=("sample", "path", "mode"),
    )


def _looks_like_our_store(path: Path) -> bool:
    meta = path / "zarr.json"
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    return isinstance(attrs, dict) and attrs.get("format") == STORE_FORMAT


# ----------------------------------------------------------------------------- validation
ARRAYS = ("images", "coefficients")
"""The store's arrays, in the order a chunk is written."""


def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)  # JSON has no other integers


def _json_error(exc: ValueError) -> str:
    if isinstance(exc, json.JSONDecodeError):
        return f"is not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})"
    return f"is not valid JSON ({_one_line(exc, 80)})"


def _read_json(file: Path) -> Any:
    """Parsed JSON of ``file``; ``FileNotFoundError`` or ``ValueError`` (with a message)."""
    text = file.read_bytes()
    try:
        return json.loads(text)
    except ValueError as exc:  # JSONDecodeError, and UnicodeDecodeError for binary junk
        raise ValueError(_json_error(exc)) from exc


def _root_attrs(path: Path) -> dict[str, Any]:
    """The validated attributes of the store at ``path``.

    A directory that holds our arrays but whose ``zarr.json`` is lost or unreadable is a
    damaged store (:class:`CorruptStoreError`); anything else that is not ours is
    :class:`NotADatasetStoreError`, as before.
    """
    if not path.exists():
        hint = _leftover_hint(path)
        raise NotADatasetStoreError(f"dataset store {path} does not exist{hint}")
    ours_inside = any((path / name / "zarr.json").is_file() for name in ARRAYS)
    not_ours = NotADatasetStoreError(
        f"{path} is not a napari-reflao dataset store (no zarr v3 group with "
        f"format={STORE_FORMAT!r})"
    )
    try:
        doc = _read_json(path / "zarr.json")
    except (FileNotFoundError, NotADirectoryError):
        if ours_inside:
            problem = "its zarr.json (the dataset's description) is missing"
            raise _root_error(path, problem) from None
        raise not_ours from None
    except ValueError as exc:
        if ours_inside:
            raise _root_error(path, f"its zarr.json {exc}") from None
        raise not_ours from None
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    if not isinstance(attrs, dict) or attrs.get("format") != STORE_FORMAT:
        raise not_ours
    version = attrs.get("format_version")
    if not _is_int(version) or version > FORMAT_VERSION:
        raise NotADatasetStoreError(
            f"{path} has store format version {version!r}; this napari-reflao "
            f"({__version__}) reads versions up to {FORMAT_VERSION}"
        )
    _check_attrs(path, attrs)
    return attrs


def _check_attrs(path: Path, attrs: dict[str, Any]) -> None:
    """Raise :class:`CorruptStoreError` naming the first attribute of the wrong type or range."""
    from napari_reflao.datasets._recipes import DATASET_KINDS

    def bad(name: str, expected: str) -> CorruptStoreError:
        if name not in attrs:
            return _root_error(path, f"its attribute {name} is missing ({expected})")
        shown = repr(attrs[name])
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        return _root_error(path, f"its attribute {name} is {shown}, {expected}")

    ints = (("n_modes", 2), ("chunk_size", 1), ("n_target", 1), ("n_completed", 0), ("seed", 0))
    for name, low in ints:
        v = attrs.get(name)
        if not _is_int(v) or v < low:
            raise bad(name, f"expected an integer >= {low}")
    if attrs["n_completed"] > attrs["n_target"]:
        raise bad("n_completed", f"beyond n_target ({attrs['n_target']}, the samples it holds)")
    if attrs.get("kind") not in DATASET_KINDS:
        raise bad("kind", f"expected one of {', '.join(DATASET_KINDS)}")
    shape = attrs.get("image_shape")
    if not (isinstance(shape, list) and len(shape) == 3 and all(_is_int(s) and s >= 1
                                                                 for s in shape)):
        raise bad("image_shape", "expected [P, M, M]: three positive integers")
    for name in ("scale", "coupling"):
        v = attrs.get(name)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
            raise bad(name, "expected a finite number")
    if not isinstance(attrs.get("history", []), list):
        raise bad("history", "expected a list of events")


def _array_problems(path: Path, name: str, array: Any, attrs: Mapping[str, Any]) -> str | None:
    """What is wrong with an opened array's metadata, given the attributes (``None``: nothing).

    The leading size may exceed ``n_target``: a process killed while growing a store resizes
    the arrays before it raises ``n_target`` (the extra samples are never counted).
    """
    n, c, j = attrs["n_target"], attrs["chunk_size"], attrs["n_modes"]
    per_sample = tuple(attrs["image_shape"]) if name == "images" else (2, j)
    dtype = "uint8" if name == "images" else "float32"
    shape = tuple(int(s) for s in array.shape)
    if len(shape) != 1 + len(per_sample) or shape[1:] != per_sample or shape[0] < n:
        return (
            f"declares shape {list(shape)}, but the attributes (n_target {n}, "
            f"{'image_shape' if name == 'images' else 'n_modes'} "
            f"{list(per_sample) if name == 'images' else j}) need [{n}, "
            f"{', '.join(map(str, per_sample))}]"
        )
    if str(array.dtype) != dtype:
        return f"declares data_type {str(array.dtype)!r}, but the store's {name} are {dtype}"
    if name == "images":
        grid = array.shards
        inner = tuple(int(s) for s in array.chunks)
        if grid is None or inner != (1, *per_sample):
            return (
                f"declares chunks {list(inner)}, but the store's images are sharded with one "
                f"inner chunk [1, {', '.join(map(str, per_sample))}] per sample"
            )
        from zarr.codecs import ShardingCodec

        codec = array.metadata.codecs[0]
        if not isinstance(codec, ShardingCodec) or codec.index_location.value != "end":
            return "declares another sharding layout (the store's index is at the end of a shard)"
    else:
        grid = array.chunks
    grid = tuple(int(s) for s in grid)
    if grid != (c, *per_sample):
        return (
            f"declares chunks of {grid[0]} samples {list(grid)}, but the attribute chunk_size "
            f"is {c}"
        )
    return None


def _open_array(
    path: Path, group: Any, name: str, attrs: Mapping[str, Any]
) -> tuple[Any, str | None]:
    """``(array, None)``, or ``(None, problem)`` for an array ``zarr.json`` that is damaged."""
    try:
        doc = _read_json(path / name / "zarr.json")
    except (FileNotFoundError, NotADirectoryError):
        return None, "is missing"
    except ValueError as exc:
        return None, str(exc)
    if not isinstance(doc, dict) or doc.get("node_type") != "array":
        return None, "does not describe a zarr array"
    try:
        array = group[name]
    except Exception as exc:  # whatever zarr makes of an edited document: say what it said
        return None, f"cannot be read by zarr ({_one_line(exc, 100)})"
    return array, _array_problems(path, name, array, attrs)


# ----------------------------------------------------------------------------- chunk files
def _chunk_key_template(name: str, array: Any) -> str:
    """``str.format`` template of an array's chunk keys in the store: ``images/c/{}/0/0/0``.

    Made once per array from zarr's own key encoding (checking a 100 000-sample store then
    costs one ``stat`` per chunk, not a call into zarr as well).
    """
    mark = 987654321
    coords = (mark, 0, 0, 0) if name == "images" else (mark, 0, 0)
    key = array.metadata.encode_chunk_key(coords)
    return f"{name}/{key.replace('{', '{{').replace('}', '}}').replace(str(mark), '{}', 1)}"


def _chunk_key(name: str, array: Any, k: int) -> str:
    """Key of chunk ``k`` of an array, relative to the store: ``images/c/1/0/0/0``."""
    return _chunk_key_template(name, array).format(k)


def _min_chunk_bytes(name: str, chunk_size: int) -> int:
    """Smallest possible size of a chunk file: an image shard's index, one coefficient byte."""
    # a shard ends with its index: (offset, length) as two uint64 per inner chunk, then a crc32c
    return 16 * chunk_size + 4 if name == "images" else 1


def _chunk_file_problem(file: str | Path, name: str, chunk_size: int) -> str | None:
    """Cheap check of one chunk file (one ``stat``): ``None`` when present and big enough."""
    try:
        st = os.stat(file)
    except (FileNotFoundError, NotADirectoryError):
        return "is missing"
    if not stat.S_ISREG(st.st_mode):
        return "is not a file"
    least = _min_chunk_bytes(name, chunk_size)
    if st.st_size < least:
        return f"is truncated ({st.st_size} bytes; a complete one has at least {least})"
    return None


def _leftover_hint(path: Path) -> str:
    """Hint at the copies an interrupted overwrite can leave beside ``path`` (see _generate)."""
    try:
        found = sorted(path.parent.glob(f".{path.name}.old-*")) + sorted(
            path.parent.glob(f".{path.name}.new-*")
        )
    except OSError:
        return ""
    if not found:
        return ""
    return (
        f" (an interrupted --overwrite left {', '.join(str(f) for f in found[:2])}: rename the "
        "one you want back to this path)"
    )


class DatasetStore:
    """An open dataset store: read samples, or (opened writable) append chunks.

    Use :func:`open_store` or :func:`create_store`; do not construct directly.

    Attributes
    ----------
    path
        Directory of the store.
    writable
        Whether :meth:`append` is allowed.
    """

    def __init__(
        self, group: Any, path: Path, writable: bool, arrays: Sequence[Any] | None = None
    ) -> None:
        self._group = group
        self.path = path
        self.writable = writable
        images, coefficients = arrays if arrays is not None else (group[n] for n in ARRAYS)
        # write every chunk, even one equal to the fill value (an all-black stack): a counted
        # chunk then always has its file, so a missing file always means lost data
        config = {"write_empty_chunks": True}
        self._images = images.with_config(config)
        self._coefficients = coefficients.with_config(config)
        self._key_templates = {name: _chunk_key_template(name, a)
                               for name, a in zip(ARRAYS, (images, coefficients), strict=True)}
        self._attrs: dict[str, Any] = dict(group.attrs)

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict[str, Any]:
        """A copy of the store's attributes (plain JSON), as of opening or the last append."""
        copy: dict[str, Any] = json.loads(json.dumps(self._attrs))
        return copy

    def __len__(self) -> int:
        """Number of completed samples (``n_completed``): the samples a reader sees."""
        return int(self._attrs["n_completed"])

    @property
    def n_target(self) -> int:
        """Number of samples the store is allocated for."""
        return int(self._attrs["n_target"])

    @property
    def chunk_size(self) -> int:
        """Samples per chunk (one atomic append)."""
        return int(self._attrs["chunk_size"])

    @property
    def n_modes(self) -> int:
        """Zernike modes per path ``J`` (``Z_1 .. Z_J``)."""
        return int(self._attrs["n_modes"])

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """Shape ``(P, M, M)`` of one focus stack (planes, pixels, pixels)."""
        p, m1, m2 = self._attrs["image_shape"]
        return int(p), int(m1), int(m2)

    @property
    def kind(self) -> str:
        """Dataset kind (see :data:`napari_reflao.datasets.DATASET_KINDS`)."""
        return str(self._attrs["kind"])

    @property
    def is_complete(self) -> bool:
        """True when every allocated sample has been written."""
        return len(self) >= self.n_target

    def __repr__(self) -> str:
        return (
            f"DatasetStore({str(self.path)!r}, kind={self.kind!r}, "
            f"n_completed={len(self)}, n_target={self.n_target})"
        )

    # ------------------------------------------------------------------ chunks
    def _array(self, name: str) -> Any:
        return self._images if name == "images" else self._coefficients

    def chunk_key(self, name: str, k: int) -> str:
        """Key of chunk ``k`` of array ``name`` relative to the store (``images/c/1/0/0/0``)."""
        return self._key_templates[name].format(k)

    def chunk_samples(self, k: int) -> tuple[int, int]:
        """Half-open range of the *counted* samples chunk ``k`` holds."""
        lo = k * self.chunk_size
        return lo, min(lo + self.chunk_size, len(self))

    @property
    def n_counted_chunks(self) -> int:
        """Chunks holding counted samples (the last one may be partly counted)."""
        return -(-len(self) // self.chunk_size)

    def _chunk_problems(
        self, chunks: range, names: Sequence[str] = ARRAYS
    ) -> list[tuple[str, int, str]]:
        """``(key, chunk, problem)`` of every missing or truncated chunk file (stats only)."""
        found = []
        root = f"{self.path}{os.sep}"
        for name in names:
            template = self._key_templates[name]
            for k in chunks:
                key = template.format(k)
                problem = _chunk_file_problem(root + key, name, self.chunk_size)
                if problem is not None:
                    found.append((key, k, problem))
        found.sort(key=lambda f: f[1])  # in sample order, images before coefficients
        return found

    def _require_chunks(self, chunks: range, names: Sequence[str] = ARRAYS) -> None:
        """Raise :class:`CorruptStoreError` unless every file of ``chunks`` is there."""
        found = self._chunk_problems(chunks, names)
        if found:
            key, k, problem = found[0]
            more = [f[0] for f in found[1:]]
            raise _chunk_error(self.path, key, self.chunk_samples(k), problem, more)

    def _get(self, name: str, lo: int, hi: int, index: int | None = None) -> np.ndarray:
        """Samples ``lo .. hi - 1`` (or just ``index``) of an array, checked.

        One ``stat`` per chunk touched (a file deleted since opening is not read back as the
        fill value); a chunk that does not decode becomes :class:`CorruptStoreError`.
        """
        c = self.chunk_size
        chunks = range(lo // c, -(-hi // c))
        self._require_chunks(chunks, (name,))
        array = self._array(name)
        try:
            return np.asarray(array[index] if index is not None else array[lo:hi])
        except (MemoryError, OSError):  # not the data's fault (e.g. a permission): as it is
            _settle_zarr()
            raise
        except Exception as exc:  # zstd, blosc, a shard index checksum, a wrong size...
            _settle_zarr()
            error = self._locate(name, chunks, exc)
            if error is None:
                raise
            raise error from exc

    def _locate(self, name: str, chunks: range, exc: Exception) -> CorruptStoreError | None:
        """The error for a failed read of ``chunks``: read each alone to find the bad one.

        ``None`` when, read alone, none fails (then the failure was not one chunk's data).
        """
        if len(chunks) == 1:
            bad, cause = chunks[0], exc
        else:
            array = self._array(name)
            for k in chunks:
                lo, hi = self.chunk_samples(k)
                try:
                    np.asarray(array[lo:hi])
                except (MemoryError, OSError):
                    raise
                except Exception as probe:  # the first chunk that fails on its own
                    _settle_zarr()
                    bad, cause = k, probe
                    break
            else:
                return None
        key = self.chunk_key(name, bad)
        return _chunk_error(
            self.path, key, self.chunk_samples(bad), f"does not decode ({_one_line(cause)})"
        )

    # ------------------------------------------------------------------ reading
    def _range(self, start: int | None, stop: int | None) -> tuple[int, int]:
        n = len(self)
        lo = 0 if start is None else int(start)
        hi = n if stop is None else int(stop)
        if not (0 <= lo <= hi <= n):
            raise ValueError(
                f"sample range [{start}, {stop}) is outside the {n} completed samples of "
                f"{self.path}"
            )
        return lo, hi

    def read(
        self, start: int | None = None, stop: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Samples ``start .. stop - 1`` (default: all completed samples).

        Parameters
        ----------
        start, stop
            Sample range, ``0 <= start <= stop <= len(store)``.

        Returns
        -------
        images : ndarray, (n, P, M, M) uint8
            Camera counts.
        coefficients : ndarray, (n, 2, J) float32
            Excitation (row 0) and detection (row 1) SLM coefficients, radians.

        Raises
        ------
        CorruptStoreError
            A chunk of the range is missing or does not decode (naming it and its samples).
        """
        lo, hi = self._range(start, stop)
        return self._get("images", lo, hi), self._get("coefficients", lo, hi)

    def read_coefficients(self, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """Coefficients ``(n, 2, J)`` float32 (radians) of samples ``start .. stop - 1``.

        Raises :class:`CorruptStoreError` for a chunk that is missing or does not decode.
        """
        lo, hi = self._range(start, stop)
        return self._get("coefficients", lo, hi)

    def read_image(self, index: int) -> np.ndarray:
        """Focus stack ``(P, M, M)`` uint8 of one sample (reads only that sample's bytes).

        Raises :class:`CorruptStoreError` for a chunk that is missing or does not decode.
        """
        i = int(index)
        if not 0 <= i < len(self):
            raise IndexError(f"sample {index} is outside the {len(self)} completed samples")
        return self._get("images", i, i + 1, index=i)

    # ------------------------------------------------------------------ writing
    @property
    def next_chunk_start(self) -> int:
        """First sample of the chunk the next :meth:`append` writes.

        The chunk holding sample ``n_completed``: when a finished store has grown, its former
        last (partial) chunk is rewritten whole.
        """
        return (len(self) // self.chunk_size) * self.chunk_size

    def append(self, images: np.ndarray, coefficients: np.ndarray) -> int:
        """Write the next chunk, then count it; returns the new ``n_completed``.

        Parameters
        ----------
        images
            ``(n, P, M, M)`` uint8 camera counts.
        coefficients
            ``(n, 2, J)`` coefficients in radians (stored as float32).

        Notes
        -----
        ``n`` must fill the chunk starting at :attr:`next_chunk_start` (``chunk_size``
        samples, fewer only for the last chunk of the store). Images are written first, then
        coefficients, then ``n_completed``: a process killed on the way leaves the chunk
        uncounted, never half-counted.
        """
        if not self.writable:
            raise ValueError(f"{self.path} was opened read-only")
        start = self.next_chunk_start
        expected = min(self.chunk_size, self.n_target - start)
        if self.is_complete:
            raise ValueError(
                f"{self.path} is complete ({self.n_target} samples); nothing to append"
            )
        images = np.asarray(images)
        coefficients = np.asarray(coefficients)
        if images.dtype != np.uint8 or images.shape != (expected, *self.image_shape):
            raise ValueError(
                f"append expects images of shape {(expected, *self.image_shape)} uint8 "
                f"(chunk at sample {start}), got {images.shape} {images.dtype}"
            )
        if coefficients.shape != (expected, 2, self.n_modes):
            raise ValueError(
                f"append expects coefficients of shape {(expected, 2, self.n_modes)}, "
                f"got {coefficients.shape}"
            )
        if not np.all(np.isfinite(coefficients)):
            raise ValueError("coefficients contain NaN or inf")
        stop = start + expected
        if start >= len(self):
            # files of an uncounted chunk are leftovers of a killed run: never merge with them
            # (zarr reads an existing shard to update part of it, and a torn one fails)
            self._delete_chunk_files(start // self.chunk_size)
        self._write(start, stop, images, coefficients.astype(np.float32))
        self._set_attrs(n_completed=stop)
        return stop

    def _write(
        self, start: int, stop: int, images: np.ndarray | None, coefficients: np.ndarray | None
    ) -> None:
        import zarr

        # encode a shard's per-sample inner chunks in one batch, not one task each: a third
        # less CPU per append (docs/datasets.md)
        with zarr.config.set({"codec_pipeline.batch_size": max(self.chunk_size, 1)}):
            if images is not None:
                self._images[start:stop] = images
            if coefficients is not None:
                self._coefficients[start:stop] = coefficients

    def _delete_chunk_files(self, k: int, names: Sequence[str] = ARRAYS) -> None:
        for name in names:
            try:
                (self.path / self.chunk_key(name, k)).unlink()
            except FileNotFoundError:
                pass

    def _rewrite_chunk(
        self, k: int, images: np.ndarray | None, coefficients: np.ndarray | None
    ) -> None:
        """Replace chunk ``k`` of the arrays given (repair); ``n_completed`` is unchanged.

        The chunk is written whole (samples ``k * chunk_size`` up to the chunk's or the array's
        end, counted or not). The damaged files are deleted first: zarr would otherwise read an
        edge shard to merge into it. Killed in between, the chunk is missing: still detected.
        """
        if not self.writable:
            raise ValueError(f"{self.path} was opened read-only")
        lo = k * self.chunk_size
        hi = min(lo + self.chunk_size, self.n_target)
        shape = (hi - lo, *self.image_shape)
        if images is not None and (images.dtype != np.uint8 or images.shape != shape):
            raise ValueError(f"chunk {k} needs images of shape {shape} uint8")
        if coefficients is not None:
            want = (hi - lo, 2, self.n_modes)
            if coefficients.shape != want:
                raise ValueError(f"chunk {k} needs coefficients of shape {want}")
            coefficients = coefficients.astype(np.float32)
        names = [name for name, a in zip(ARRAYS, (images, coefficients), strict=True)
                 if a is not None]
        self._delete_chunk_files(k, names)
        self._write(lo, hi, images, coefficients)

    def _set_attrs(self, **changes: Any) -> None:
        changes = to_plain(changes)
        self._group.attrs.update(changes)
        self._attrs.update(changes)

    def _grow(self, n_target: int) -> None:
        """Allocate more samples (arrays first, then the attribute)."""
        if n_target < self.n_target:
            raise ValueError(
                f"{self.path} holds a dataset of {self.n_target} samples; a dataset can only "
                f"grow (asked for {n_target})"
            )
        if n_target > self.n_target:
            p, m1, m2 = self.image_shape
            self._images.resize((n_target, p, m1, m2))
            self._coefficients.resize((n_target, 2, self.n_modes))
            self._set_attrs(n_target=n_target)


def check_target(path: str | Path, *, overwrite: bool) -> bool:
    """Check that a new store may be created at ``path``.

    Returns
    -------
    bool
        True when an existing store is there and must be deleted first (``overwrite``).

    Raises
    ------
    StoreExistsError
        Something other than an empty directory is at ``path`` and ``overwrite`` is false, or
        it is not a napari-reflao dataset store (never deleted).
    """
    path = Path(path)
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return False
    if not overwrite:
        raise StoreExistsError(
            f"{path} already exists; pass overwrite=True (reflao simulate --overwrite) "
            "to replace it, or resume=True (--resume) to continue it"
        )
    if not _looks_like_our_store(path):
        raise StoreExistsError(
            f"{path} exists and is not a napari-reflao dataset store; refusing to "
            "delete it even with overwrite=True"
        )
    return True


def create_store(
    path: str | Path,
    *,
    kind: str,
    n_samples: int,
    n_modes: int,
    image_shape: Sequence[int],
    seed: int,
    scale: float,
    coupling: float = 0.3,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> DatasetStore:
    """Create an empty dataset store, allocated for ``n_samples`` samples.

    Parameters
    ----------
    path
        Directory of the new store (a zarr v3 group).
    kind
        Dataset kind (one of :data:`napari_reflao.datasets.DATASET_KINDS`).
    n_samples
        Samples to allocate (``n_target``), ``>= 1``.
    n_modes
        Zernike modes per path ``J``.
    image_shape
        ``(P, M, M)``: camera planes and pixels of one focus stack.
    seed, scale, coupling
        The modulation recipe's seed, scale factor (dimensionless) and excitation/detection
        coupling (relative, for ``"coupled"``), as given to
        :func:`napari_reflao.datasets.draw_modulations`.
    chunk_size
        Samples per chunk (one atomic append); 64-256 suits 3 x 192 x 192 stacks.
    metadata
        Further plain-data attributes (optics, camera, sample, backend, config and its hash...);
        dataclasses and numpy values are converted to JSON (see :func:`to_plain`).
    overwrite
        Replace an existing store at ``path``. Only a napari-reflao dataset store (or an empty
        directory) is ever deleted.

    Returns
    -------
    DatasetStore
        Opened writable, ``len(store) == 0``.

    Raises
    ------
    StoreExistsError
        ``path`` exists and ``overwrite`` is false, or it exists and is not our store.
    """
    from napari_reflao.datasets._recipes import DATASET_KINDS

    zarr = _zarr()
    path = Path(path)
    if kind not in DATASET_KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; allowed kinds are {DATASET_KINDS}")
    sizes = (("n_samples", n_samples, 1), ("n_modes", n_modes, 2), ("chunk_size", chunk_size, 1))
    for name, v, low in sizes:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
    shape = tuple(int(s) for s in image_shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"image_shape must be (P, M, M) with positive sizes, got {image_shape!r}")
    if check_target(path, overwrite=overwrite):
        shutil.rmtree(path)
    n, c = int(n_samples), int(chunk_size)
    attrs: dict[str, Any] = {
        "format": STORE_FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "recipe": RECIPE,
        "scale": float(scale),
        "coupling": float(coupling),
        "seed": int(seed),
        "n_modes": int(n_modes),
        "image_shape": list(shape),
        "chunk_size": c,
        "n_target": n,
        "n_completed": 0,
        "software_version": __version__,
        "created": _now(),
    }
    extra = to_plain(dict(metadata or {}))
    clash = set(extra) & set(attrs)
    if clash:
        raise ValueError(f"metadata may not set the store's own attributes {sorted(clash)}")
    attrs.update(extra)
    attrs["history"] = [{"event": "created", "time": attrs["created"], "version": __version__}]
    group = zarr.open_group(path, mode="w", zarr_format=3)
    _create_arrays(group, n, shape, c, int(n_modes))
    group.attrs.update(attrs)  # last: a store without its attributes is not yet "ours"
    return DatasetStore(group, path, writable=True)


def open_store(path: str | Path, *, writable: bool = False) -> DatasetStore:
    """Open an existing dataset store, checking that nothing it counts is lost.

    Parameters
    ----------
    path
        Directory of the store.
    writable
        Open for :meth:`DatasetStore.append` (generation and resume); default read-only.

    Returns
    -------
    DatasetStore
        ``len(store)`` is the number of completed samples.

    Raises
    ------
    NotADatasetStoreError
        ``path`` does not exist, or is not a napari-reflao dataset store.
    CorruptStoreError
        The store is damaged: an attribute of the wrong type or range, an array ``zarr.json``
        that is missing, unreadable or contradicts the attributes (shape, data type, chunks),
        or a counted chunk whose file is missing or truncated. One line naming the file, the
        samples and the repair.

    Notes
    -----
    Cost: reading three small JSON files and one ``stat`` per counted chunk and array (no
    chunk is read). :func:`~napari_reflao.datasets.verify_store` decodes everything.
    """
    store = _open(Path(path), writable=writable)
    store._require_chunks(range(store.n_counted_chunks))
    return store


def _open(path: Path, *, writable: bool) -> DatasetStore:
    """Open with the metadata validated, without checking chunk files (verify, repair)."""
    zarr = _zarr()
    attrs = _root_attrs(path)
    group = zarr.open_group(path, mode="r+" if writable else "r", zarr_format=3)
    arrays = []
    for name in ARRAYS:
        array, problem = _open_array(path, group, name, attrs)
        if problem is not None:
            raise _array_meta_error(path, name, problem)
        arrays.append(array)
    return DatasetStore(group, path, writable, arrays)


# ----------------------------------------------------------------------------- reading for training
def split_indices(n: int, val_fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic random train/validation split of samples ``0 .. n - 1``.

    Parameters
    ----------
    n
        Number of samples (``len(store)``).
    val_fraction
        Fraction of samples for validation, in ``[0, 1)``; ``round(n * val_fraction)`` samples.
    seed
        Seed of the split (integer >= 0): the same ``(n, val_fraction, seed)`` always gives the
        same split.

    Returns
    -------
    train, val : ndarray of int64
        Disjoint, sorted sample indices covering ``0 .. n - 1``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    f = float(val_fraction)
    if not 0.0 <= f < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    n_val = round(int(n) * f)
    perm = np.random.default_rng(np.random.SeedSequence(int(seed))).permutation(int(n))
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def _as_store(store: DatasetStore | str | Path) -> DatasetStore:
    return store if isinstance(store, DatasetStore) else open_store(store)


def _check_indices(indices: Any, n: int) -> np.ndarray:
    idx = np.arange(n, dtype=np.int64) if indices is None else np.asarray(indices)
    if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
        raise ValueError("indices must be a 1-D sequence of integer sample indices")
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"indices must lie in [0, {n}) (the completed samples)")
    return idx


def iter_batches(
    store: DatasetStore | str | Path,
    batch_size: int,
    *,
    indices: Sequence[int] | np.ndarray | None = None,
    shuffle: bool = True,
    seed: int = 0,
    drop_last: bool = False,
    buffer_chunks: int = 4,
    return_indices: bool = False,
) -> Iterator[tuple[np.ndarray, ...]]:
    """Batches of samples for training, read a whole chunk at a time.

    Parameters
    ----------
    store
        An open store or its path.
    batch_size
        Samples per batch, ``>= 1``.
    indices
        Samples to draw from (e.g. one side of :func:`split_indices`); default all completed.
    shuffle
        Shuffle the order of chunks, then samples within a buffer of ``buffer_chunks`` chunks
        (a shuffle buffer: random enough for SGD, and each chunk is read in one go; a chunk of
        which ``indices`` selects at most a quarter is read sample by sample instead). Without
        shuffling, samples come in increasing index order.
    seed
        Seed of the shuffle; pass e.g. ``seed + epoch`` for a new order every epoch.
    drop_last
        Drop a final batch smaller than ``batch_size``.
    buffer_chunks
        Chunks held in memory at once (about 14 MB each at 3 x 192 x 192).
    return_indices
        Also yield the sample indices of each batch.

    Yields
    ------
    images : ndarray, (B, P, M, M) uint8
        Camera counts (not normalised).
    coefficients : ndarray, (B, 2, J) float32
        Excitation and detection coefficients, radians.
    indices : ndarray, (B,) int64
        Only with ``return_indices``.

    Raises
    ------
    CorruptStoreError
        A chunk it reads is missing or does not decode (checked as each chunk is read; a path
        is opened with :func:`open_store`, which checks every chunk file first).
    """
    st = _as_store(store)
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)):
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    if buffer_chunks < 1:
        raise ValueError(f"buffer_chunks must be >= 1, got {buffer_chunks!r}")
    idx = np.sort(_check_indices(indices, len(st)))
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    c = st.chunk_size
    chunk_of = idx // c
    chunks, first = np.unique(chunk_of, return_index=True)
    bounds = [*first.tolist(), idx.size]
    members = {int(k): idx[bounds[i] : bounds[i + 1]] for i, k in enumerate(chunks)}
    order = rng.permutation(chunks) if shuffle else chunks
    empty_i = np.empty((0, *st.image_shape), dtype=np.uint8)
    empty_c = np.empty((0, 2, st.n_modes), dtype=np.float32)
    left: tuple[np.ndarray, ...] = (empty_i, empty_c, np.empty(0, dtype=np.int64))
    for g in range(0, len(order), buffer_chunks):
        parts_i, parts_c, parts_x = [left[0]], [left[1]], [left[2]]
        for k in order[g : g + buffer_chunks]:
            rows = members[int(k)]
            lo = int(k) * c
            hi = min(lo + c, len(st))
            if 4 * len(rows) <= hi - lo:  # a sparse subset: read just its samples
                parts_i.append(np.stack([st.read_image(int(r)) for r in rows]))
                parts_c.append(st.read_coefficients(lo, hi)[rows - lo])
            else:  # one read of the whole shard beats many small ones
                images, coefficients = st.read(lo, hi)
                parts_i.append(images[rows - lo])
                parts_c.append(coefficients[rows - lo])
            parts_x.append(rows)
        pool_i, pool_c, pool_x = (np.concatenate(p) for p in (parts_i, parts_c, parts_x))
        if shuffle:
            perm = rng.permutation(len(pool_x))
            pool_i, pool_c, pool_x = pool_i[perm], pool_c[perm], pool_x[perm]
        n_full = len(pool_x) // batch_size
        for b in range(n_full):
            s = slice(b * batch_size, (b + 1) * batch_size)
            out = (pool_i[s], pool_c[s], pool_x[s])
            yield out if return_indices else out[:2]
        r = slice(n_full * batch_size, None)
        left = (pool_i[r], pool_c[r], pool_x[r])
    if len(left[2]) and not drop_last:
        yield left if return_indices else left[:2]
