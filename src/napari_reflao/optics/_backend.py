"""The few array operations the forward model needs, for numpy and for torch.

One implementation of the physics (``forward.py``) runs on either library: numpy (float64
reference, or complex64 for fast CPU generation) and torch (float32, batched, CPU or GPU).
"""

from __future__ import annotations

import functools
import threading
from typing import Any, cast

import numpy as np

Array = Any


class NumpyBackend:
    """numpy arrays; ``precision`` 'double' (reference) or 'single' (fast)."""

    name = "numpy"

    def __init__(self, precision: str = "double") -> None:
        if precision not in ("double", "single"):
            raise ValueError(f"precision must be 'double' or 'single', got {precision!r}")
        self.precision = precision
        self.rdtype = np.float64 if precision == "double" else np.float32
        self.cdtype = np.complex128 if precision == "double" else np.complex64

    def real(self, a: np.ndarray) -> Array:
        return np.ascontiguousarray(np.asarray(a, dtype=self.rdtype))

    def complex(self, a: np.ndarray) -> Array:
        return np.ascontiguousarray(np.asarray(a, dtype=self.cdtype))

    def from_user(self, a: Any) -> Array:
        """User coefficients (numpy, list or torch) as a real array."""
        if hasattr(a, "detach"):
            a = a.detach().cpu().numpy()
        return np.asarray(a, dtype=self.rdtype)

    def exp_i(self, phi: Array) -> Array:
        out = np.empty(phi.shape, dtype=self.cdtype)
        np.cos(phi, out=out.real)
        np.sin(phi, out=out.imag)
        return out

    def flip2(self, a: Array) -> Array:
        return a[..., ::-1, ::-1]

    def abs2(self, a: Array) -> Array:
        return a.real**2 + a.imag**2

    def isfinite_all(self, a: Array) -> bool:
        return bool(np.all(np.isfinite(a)))

    def amax(self, a: Array, axis: tuple[int, ...]) -> Array:
        return np.max(a, axis=axis)

    def to_numpy(self, a: Array) -> np.ndarray:
        return np.asarray(a)

    def concat(self, arrays: list[Array], axis: int) -> Array:
        return np.concatenate(arrays, axis=axis)

    def stack(self, arrays: list[Array], axis: int) -> Array:
        return np.stack(arrays, axis=axis)

    def fftconv_same(self, a: Array, k: Array) -> Array:
        """Linear 2-D convolution over the last two axes, output the size of ``a`` (centred)."""
        m = a.shape[-1]
        s = (2 * m, 2 * m)
        fa = np.fft.rfft2(a, s=s)
        fk = np.fft.rfft2(k, s=s)
        full = np.fft.irfft2(fa * fk, s=s)
        o = m // 2
        return full[..., o : o + m, o : o + m]

    def rng(self, seed: Any) -> np.random.Generator:
        if isinstance(seed, np.random.Generator):
            return seed
        return np.random.default_rng(seed)

    def quantise(
        self, intensity: Array, scale: Array, camera: Any, rng: np.random.Generator
    ) -> np.ndarray:
        counts = intensity.astype(np.float32) * np.asarray(scale, dtype=np.float32)
        if camera.noise:
            add_noise(counts, camera, _parallel_normal(rng, counts.shape), np)
        counts += np.float32(camera.background_counts)
        np.clip(counts, 0, 255, out=counts)
        return cast("np.ndarray", np.rint(counts, out=counts).astype(np.uint8))

    def swap_last(self, a: Array) -> Array:
        """Contiguous copy with the last two axes swapped."""
        return np.ascontiguousarray(a.swapaxes(-1, -2))


_TABLE_BITS = 16


@functools.lru_cache(maxsize=1)
def normal_table() -> np.ndarray:
    """The ``2**16`` equiprobable standard-normal values :func:`_parallel_normal` draws from.

    ``z_k = Phi^-1((k + 1/2) / 2**16)`` (the centres of equal-probability bins), scaled to unit
    variance: a drawn value is exact in distribution to 1/65536 in its CDF and lies within
    +/- 4.33 (a Gaussian goes beyond that once in 66 000 draws). Read-only float32.
    """
    from scipy.special import ndtri

    k = np.arange(1 << _TABLE_BITS)
    z = ndtri((k + 0.5) / (1 << _TABLE_BITS))
    z /= np.sqrt(np.mean(z**2))
    out: np.ndarray = z.astype(np.float32)
    out.setflags(write=False)
    return out


def _table_normal(rng: np.random.Generator, out: np.ndarray) -> None:
    idx = rng.integers(0, 1 << _TABLE_BITS, size=out.shape, dtype=np.uint16)
    np.take(normal_table(), idx, out=out)


def _parallel_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard-normal float32 draws (``normal_table``: 16 random bits per value).

    Three times faster than ``Generator.standard_normal`` (camera noise is a third of a
    simulated stack's cost). Large arrays are filled by two threads (independent child streams).
    """
    out = np.empty(shape, dtype=np.float32)
    flat = out.reshape(-1)
    if flat.size < 1 << 20:
        _table_normal(rng, out)
        return out
    half = flat.size // 2
    children = rng.spawn(2)
    t = threading.Thread(target=_table_normal, args=(children[0], flat[:half]))
    t.start()
    _table_normal(children[1], flat[half:])
    t.join()
    return out


def add_noise(counts: Array, camera: Any, normal: Array, lib: Any) -> None:
    """Add shot and read noise in place (counts, standard-normal draws of the same shape).

    Shot noise is a Gaussian of variance equal to the mean photoelectron number (accurate above
    ~10 photoelectrons, one count by default); below that the read noise dominates. Both are
    drawn as one Gaussian of variance ``counts / photons_per_count + read_noise^2`` (counts^2).
    """
    var = counts * (1.0 / camera.photons_per_count)
    var += camera.read_noise_counts**2  # counts >= 0, so var > 0
    normal *= lib.sqrt(var)
    counts += normal


class TorchBackend:
    """torch tensors (float32 / complex64 by default) on a device."""

    name = "torch"

    def __init__(self, precision: str = "single", device: Any = None) -> None:
        import torch

        if precision not in ("double", "single"):
            raise ValueError(f"precision must be 'double' or 'single', got {precision!r}")
        self.torch = torch
        self.precision = precision
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.rdtype = torch.float64 if precision == "double" else torch.float32
        self.cdtype = torch.complex128 if precision == "double" else torch.complex64

    def real(self, a: np.ndarray) -> Array:
        return self.torch.as_tensor(np.ascontiguousarray(a), dtype=self.rdtype, device=self.device)

    def complex(self, a: np.ndarray) -> Array:
        return self.torch.as_tensor(np.ascontiguousarray(a), dtype=self.cdtype, device=self.device)

    def from_user(self, a: Any) -> Array:
        if isinstance(a, self.torch.Tensor):
            return a.to(device=self.device, dtype=self.rdtype)
        return self.real(np.asarray(a, dtype=float))

    def exp_i(self, phi: Array) -> Array:
        return self.torch.polar(self.torch.ones_like(phi), phi)

    def flip2(self, a: Array) -> Array:
        return self.torch.flip(a, dims=(-2, -1))

    def abs2(self, a: Array) -> Array:
        return a.real**2 + a.imag**2

    def isfinite_all(self, a: Array) -> bool:
        return bool(self.torch.isfinite(a).all())

    def amax(self, a: Array, axis: tuple[int, ...]) -> Array:
        return self.torch.amax(a, dim=axis)

    def to_numpy(self, a: Array) -> np.ndarray:
        return cast("np.ndarray", a.detach().cpu().numpy())

    def concat(self, arrays: list[Array], axis: int) -> Array:
        return self.torch.cat(arrays, dim=axis)

    def stack(self, arrays: list[Array], axis: int) -> Array:
        return self.torch.stack(arrays, dim=axis)

    def fftconv_same(self, a: Array, k: Array) -> Array:
        fft = self.torch.fft
        m = a.shape[-1]
        s = (2 * m, 2 * m)
        full = fft.irfft2(fft.rfft2(a, s=s) * fft.rfft2(k, s=s), s=s)
        o = m // 2
        return full[..., o : o + m, o : o + m]

    def rng(self, seed: Any) -> Any:
        torch = self.torch
        if isinstance(seed, torch.Generator):
            return seed
        g = torch.Generator(device=self.device)
        if isinstance(seed, np.random.Generator):  # a numpy stream: draw the torch seed from it
            g.manual_seed(int(seed.integers(2**63)))
        elif seed is None:
            g.seed()
        else:
            g.manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
        return g

    def quantise(self, intensity: Array, scale: Array, camera: Any, rng: Any) -> Array:
        torch = self.torch
        counts = (intensity * scale).to(torch.float32)
        if camera.noise:
            normal = torch.randn(counts.shape, generator=rng, device=counts.device)
            add_noise(counts, camera, normal, torch)
        counts += camera.background_counts
        return torch.clamp(torch.round(counts), 0, 255).to(torch.uint8)

    def swap_last(self, a: Array) -> Array:
        """Contiguous copy with the last two axes swapped."""
        return a.transpose(-1, -2).contiguous()


def make_backend(backend: str, precision: str | None = None, device: Any = None) -> Any:
    """A backend by name: ``"numpy"`` (default precision double) or ``"torch"`` (single)."""
    if backend == "numpy":
        if device not in (None, "cpu"):
            raise ValueError(f"the numpy backend runs on the CPU only, got device={device!r}")
        return NumpyBackend(precision or "double")
    if backend == "torch":
        return TorchBackend(precision or "single", device)
    raise ValueError(f"backend must be 'numpy' or 'torch', got {backend!r}")
