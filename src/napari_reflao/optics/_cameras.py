"""The detection side of a forward model: pinhole, camera planes, 8-bit camera images.

Each camera plane ``k`` is ``|F{P_ret exp(i delta_k Z_4)}|^2`` on the camera grid; ``Z_4`` is
separable, so each plane's defocus is folded into its DFT matrices. numpy (even grids) splits
each DFT into real cosine and sine matrices on the mirrored pixel sums and differences; with
``fast_transforms`` off, or on torch where the grid allows (a pitch that makes the DFT an
ordinary FFT), a pruned FFT replaces the matrices.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from napari_reflao.optics._grids import Array, _apply, _dft, _Grids
from napari_reflao.optics.parameters import CameraModel

if TYPE_CHECKING:
    from napari_reflao.optics.forward import _Plan


class _Cameras(_Grids):
    """The pinhole and cameras of a model: a part of :class:`~napari_reflao.optics.ForwardModel`."""

    _plan: _Plan
    _disk: Array
    _cam_t: Array
    _cam_lt: Array
    fft_workers: int | None
    #: torch backend: use the pruned FFT for the cameras too (where the grid allows) instead of
    #: the matrix DFT -- several times faster on a CPU; the numpy backend always does
    fft_cameras: bool = False

    def _camera_dfts(self, e0: float) -> tuple[np.ndarray, np.ndarray]:
        """Right factors ``(N, P*M)`` (planes side by side) and left ``(P, M, N)`` of the cameras.

        Each side carries ``1/sqrt(e0)``: camera fields come out normalised to the unaberrated
        focus.
        """
        # Z4 = sqrt(3) (2 x^2 + 2 y^2 - 1) is separable: fold each camera plane's defocus into
        # its DFT matrices (exp(i d sqrt3 (2 r^2 - 1/2)) per axis).
        # A camera shifted by (sx, sy) pixels samples u + s * pitch: its own DFT per axis.
        p = self.params
        lefts, rights = [], []
        for k, delta in enumerate(p.defocus_planes_rad):
            f = np.exp(1j * delta * math.sqrt(3.0) * (2.0 * self._r**2 - 0.5))
            sx, sy = p.camera_shift_px(k)
            dx = _dft(self._ucam + sx * p.camera_pitch, self._r, -1, self._drho) * f[None, :]
            dy = _dft(self._ucam + sy * p.camera_pitch, self._r, -1, self._drho) * f[None, :]
            # the GEMMs of _camera_planes contract y with the "right" factors first (the
            # pupil transposed), then x with the "left" ones
            rights.append(dy.T)
            lefts.append(dx)
        cam_t = np.concatenate(rights, axis=1) / math.sqrt(e0)
        cam_l = np.stack(lefts) / math.sqrt(e0)
        return cam_t, cam_l

    def _pinhole(self, pupil: Array) -> Array:
        d = self.params.pinhole_diameter
        if d is None:
            return pupil
        xp = self.xp

        def make() -> tuple[Array, Array, Array, Array]:
            g = _dft(self._u2, self._r, -1, self._drho)
            h = _dft(self._r, self._u2, +1, 0.25)
            uu = np.hypot(*np.meshgrid(self._u2, self._u2))
            circ = (uu <= d / 2.0).astype(float)
            return xp.complex(g), xp.complex(g.T.copy()), xp.complex(h), xp.real(circ)

        g, gt, h, circ = self._const("pinhole", make)
        focal = _apply(pupil, g, gt) * circ
        return _apply(focal, h, h.T) * self._disk  # relay optics after the pinhole: same NA

    def camera_fields(self, pupil: Array) -> Array:
        """Complex camera fields ``(B, P, M, M)`` from a return pupil field.

        Normalised to the unaberrated in-focus field.
        """
        pupil = self._pinhole(pupil)
        return self.xp.stack(list(self._camera_planes(pupil)), axis=1)

    def _fft_factors(self) -> tuple[int, list[tuple[Array, Array]], Array] | None:
        """Pre/post factors of the pruned-FFT camera transform, or None when it does not apply.

        With ``u_k r_i = (k - b)(i - a) / N_fft`` (``N_fft = N / (2 pitch)``, ``a = (N-1)/2``,
        ``b = (M-1)/2``) the pixel-centred DFT is an ordinary FFT between a pre-multiplication
        (which also carries each plane's defocus and the normalisation) and a unit-modulus
        post-multiplication; only the first ``M`` outputs of each 1-D FFT are kept.
        """

        def make() -> tuple[int, list[tuple[Array, Array]], Array] | None:
            p, n = self.params, self._n
            nf = n / (2.0 * p.camera_pitch)
            m = p.camera_size_px
            fft_ok = self.xp.name == "numpy" or getattr(self, "fft_cameras", False)
            if not fft_ok or abs(nf - round(nf)) > 1e-9 or round(nf) < max(n, m):
                return None
            nf_i = round(nf)
            a, b = (n - 1) / 2.0, (m - 1) / 2.0
            i = np.arange(n)
            base = np.exp(2j * np.pi * b * i / nf_i) * self._drho / math.sqrt(self._plan.e0)
            pres = []
            for k, delta in enumerate(p.defocus_planes_rad):
                f = base * np.exp(1j * delta * math.sqrt(3.0) * (2.0 * self._r**2 - 0.5))
                sx, sy = p.camera_shift_px(k)  # a shifted camera: a linear phase per axis
                fx = f * np.exp(-2j * np.pi * sx * p.camera_pitch * self._r)
                fy = f * np.exp(-2j * np.pi * sy * p.camera_pitch * self._r)
                pres.append((fx, fy))
            k = np.arange(m)
            post1 = np.exp(2j * np.pi * k * a / nf_i) * np.exp(-2j * np.pi * a * b / nf_i)
            xp = self.xp
            return (nf_i, [(xp.complex(fx), xp.complex(fy)) for fx, fy in pres],
                    xp.complex(np.outer(post1, post1)))

        return self._const("fft_factors", make)

    def _real_dft_factors(self) -> tuple[Any, ...]:
        """Constants of :meth:`_camera_planes_real` (both grids are even: ``OpticalParams``).

        With pixel-centred grids ``r_{N/2+b} = -r_{N/2-1-b}`` and ``u_{M/2+a} = -u_{M/2-1-a}``,
        so ``exp(-2 pi i u r) = cos(2 pi u r) - i sin(2 pi u r)`` splits a DFT into two real
        ``(M/2, N/2)`` matrices acting on the sum (cosine) and the difference (sine) of each
        pixel and its mirror image: a quarter of the complex matrix's multiplications.
        Returns ``(cos, sin, cos.T, sin.T, even, factors, norm)``: ``factors`` is each plane's
        pupil-plane factor (defocus, camera shift; ``None`` when it is 1), on the upper half
        of the rows when ``even`` (no camera shifted: every factor symmetric in y).
        """

        def make() -> tuple[Any, ...]:
            p, n, m = self.params, self._n, self.params.camera_size_px
            h, mh = n // 2, m // 2
            arg = 2.0 * np.pi * np.outer(self._ucam[mh:], self._r[h:])
            xp = self.xp
            cos, sin = xp.real(np.cos(arg)), xp.real(np.sin(arg))
            shifts = [p.camera_shift_px(k) for k in range(p.n_planes)]
            even = all(sx == 0.0 and sy == 0.0 for sx, sy in shifts)
            factors: list[Array | None] = []
            for delta, (sx, sy) in zip(p.defocus_planes_rad, shifts, strict=True):
                if delta == 0.0 and sx == 0.0 and sy == 0.0:
                    factors.append(None)
                    continue
                f = np.exp(1j * delta * math.sqrt(3.0) * (2.0 * self._r**2 - 0.5))
                fx = f * np.exp(-2j * np.pi * sx * p.camera_pitch * self._r)
                fy = f * np.exp(-2j * np.pi * sy * p.camera_pitch * self._r)
                g = np.outer(fy, fx)
                factors.append(xp.complex(g[h:] if even else g))
            norm = self._drho**2 / self._plan.e0
            return (cos, sin, xp.real(cos.T), xp.real(sin.T), even, factors, norm)

        return self._const("real_dft", make)

    def _camera_planes_real(self, pupil: np.ndarray, factors: tuple[Any, ...]) -> Any:
        """Yield each plane's normalised camera field ``(B, M, M)`` by real matrix products.

        numpy: the y DFT is ``cos @ (sum)`` and ``sin @ (difference)`` of mirrored rows on the
        complex pupil seen as pairs of reals; the x DFT the same on the (planar) result; the
        four quadrants of the camera follow from the four real products (see
        :meth:`_real_dft_factors`). Each stack's products are its own (``matmul`` over the
        batch), so a stack renders the same in any batch.
        """
        cos, sin, cos_t, sin_t, even, plane_factors, norm = factors
        n, m = self._n, self.params.camera_size_px
        h, mh = n // 2, m // 2
        b = pupil.shape[0]
        rdt, cdt = self.xp.rdtype, self.xp.cdtype
        up_m, lo_m = slice(mh, None), slice(mh - 1, None, -1)

        def split_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            up, lo = a[:, h:], a[:, h - 1 :: -1]
            return up + lo, up - lo

        def planar(a: np.ndarray) -> np.ndarray:
            # complex (B, M/2, N/2) -> real (B, M, N/2): each row's real part, then its imaginary
            # part, so a real matrix on the right acts on both
            pairs = a.view(rdt).reshape(b, mh, h, 2).transpose(0, 1, 3, 2)
            return np.ascontiguousarray(pairs).reshape(b, 2 * mh, h)

        def x_pass(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # the mirrored-column sum and difference of (B, M/2, N) complex rows, as planar
            # reals, times the real matrices: planar (B, M/2, 2, M/2) cos and sin parts
            up, lo = y[..., h:], y[..., h - 1 :: -1]
            xc = np.matmul(planar(up + lo), cos_t).reshape(b, mh, 2, mh)
            xs = np.matmul(planar(up - lo), sin_t).reshape(b, mh, 2, mh)
            return xc, xs

        if even:
            pe, po = split_rows(pupil)
        for g in plane_factors:
            if even:
                qe = pe if g is None else pe * g
                qo = po if g is None else po * g
            else:
                qe, qo = split_rows(pupil if g is None else pupil * g)
            ye = np.matmul(cos, qe.view(rdt)).view(cdt)  # (B, M/2, N): cos part of the y DFT
            yo = np.matmul(sin, qo.view(rdt)).view(cdt)  # sin part
            a1, a2 = x_pass(ye)
            b1, b2 = x_pass(yo)
            # E = X(ye - i yo) on the upper camera rows, X(ye + i yo) on the lower; X(.) on the
            # upper columns is (cos part) - i (sin part), on the lower (cos part) + i (sin part)
            s, t = a1 - b2, a2 + b1
            u, v = a1 + b2, a2 - b1
            for z in (s, t, u, v):
                z *= norm
            e = np.empty((b, m, m), dtype=cdt)
            er, ei = e.real, e.imag
            np.add(s[:, :, 0], t[:, :, 1], out=er[:, up_m, up_m])  # s - i t
            np.subtract(s[:, :, 1], t[:, :, 0], out=ei[:, up_m, up_m])
            np.subtract(s[:, :, 0], t[:, :, 1], out=er[:, lo_m, lo_m])  # s + i t
            np.add(s[:, :, 1], t[:, :, 0], out=ei[:, lo_m, lo_m])
            np.subtract(u[:, :, 0], v[:, :, 1], out=er[:, up_m, lo_m])  # u + i v
            np.add(u[:, :, 1], v[:, :, 0], out=ei[:, up_m, lo_m])
            np.add(u[:, :, 0], v[:, :, 1], out=er[:, lo_m, up_m])  # u - i v
            np.subtract(u[:, :, 1], v[:, :, 0], out=ei[:, lo_m, up_m])
            yield e

    def _camera_planes(self, pupil: Array, phase_exact: bool = True) -> Any:
        """Yield the normalised camera field of each plane, ``(B, M, M)``.

        ``phase_exact=False`` lets the FFT path skip the unit-modulus output phase (intensity).
        """
        xp = self.xp
        if xp.name == "numpy" and self.fast_transforms:
            yield from self._camera_planes_real(np.ascontiguousarray(pupil),
                                                self._real_dft_factors())
            return
        fft = self._fft_factors()
        if fft is not None and xp.name != "numpy":
            # the same pruned FFT on torch (differentiable): pad, transform, keep M outputs
            nf, pres, post = fft
            m = self.params.camera_size_px
            for pre_x, pre_y in pres:
                x = xp.torch.fft.fft(pupil * pre_x, n=nf, dim=-1)[..., :m]
                y = xp.torch.fft.fft(x * pre_y[:, None], n=nf, dim=-2)[..., :m, :]
                yield y * post if phase_exact else y
            return
        if fft is not None:
            import scipy.fft

            nf, pres, post = fft
            m, n = self.params.camera_size_px, self._n
            b = pupil.shape[0]
            workers = self.fft_workers or (2 if b > 1 else 1)  # one stack: threads cost more
            # zero-padded work buffers, reused: only their leading blocks are ever written
            buf_x = self._const(("fft_buf_x", b), lambda: np.zeros((b, n, nf), xp.cdtype))
            buf_y = self._const(("fft_buf_y", b), lambda: np.zeros((b, nf, m), xp.cdtype))
            for pre_x, pre_y in pres:
                # x factor on the way in, y factor fused with the copy into the second buffer
                np.multiply(pupil, pre_x, out=buf_x[..., :n])
                x = scipy.fft.fft(buf_x, axis=-1, workers=workers)
                np.multiply(x[..., :m], pre_y[:, None], out=buf_y[:, :n, :])
                y = scipy.fft.fft(buf_y, axis=-2, workers=workers)[..., :m, :]
                yield y * post if phase_exact else y
            return
        m = self.params.camera_size_px
        b, n = pupil.shape[0], self._n
        # Two large GEMMs per plane instead of B small ones: with P^T, X = P^T [D_k^T ...] holds
        # (D_k P)^T side by side; transposing each block back gives (D_k P), then (D_k P) D_k^T.
        x = (xp.swap_last(pupil).reshape(b * n, n) @ self._cam_t).reshape(b, n, -1)
        for k in range(self.params.n_planes):
            xk = xp.swap_last(x[..., k * m : (k + 1) * m]).reshape(b * m, n)
            yield (xk @ self._cam_lt[k]).reshape(b, m, m)

    def _camera_intensity(self, pupil: Array) -> Array:
        """Normalised camera intensities ``(B, P, M, M)`` from a return pupil field."""
        pupil = self._pinhole(pupil)
        planes = self._camera_planes(pupil, phase_exact=False)
        xp = self.xp
        if xp.name != "numpy":
            return xp.stack([xp.abs2(e) for e in planes], axis=1)
        m = self.params.camera_size_px
        out = np.empty((pupil.shape[0], self.params.n_planes, m, m), dtype=xp.rdtype)
        for k, e in enumerate(planes):  # |E|^2 straight into the output, no temporaries
            o = out[:, k]
            np.abs(e, out=o)  # twice as fast as re^2 + im^2 on the strided views
            np.square(o, out=o)
        return out

    def render(self, intensity: Array, camera: CameraModel | None = None, rng: Any = None) -> Array:
        """8-bit camera images from normalised intensities (``(..., P, M, M)``).

        Auto-exposure scales each stack (all planes together) so its brightest pixel reaches
        ``camera.auto_level_counts``; a fixed exposure multiplies by ``camera.exposure``.
        """
        camera = camera if camera is not None else CameraModel()
        xp = self.xp
        if camera.exposure is None:
            peak = xp.amax(intensity, axis=(-3, -2, -1))
            scale = camera.auto_level_counts / (peak + 1e-30)
            scale = scale[..., None, None, None]
        else:
            scale = camera.exposure
        return xp.quantise(intensity, scale, camera, xp.rng(rng))
