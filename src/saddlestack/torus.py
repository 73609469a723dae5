"""Band-limited fields at arbitrary points: one transform, then interpolation on the doubled sphere.

A field with harmonics up to ℓ_max, continued across the poles by f(−θ, φ) = f(θ, φ + π), is a
2-D trigonometric polynomial of degree ℓ_max in (θ, φ) on the torus [0, 2π)². Its Fourier
coefficients follow exactly from one Clenshaw–Curtis synthesis (ℓ_max + 2 rings of
2 ℓ_max + 2 pixels) and two FFTs. Divided by the Fourier transform of a Kaiser–Bessel window
and resampled on a grid oversampled by ``sigma``, they give a real grid g such that

    f(θ, φ) = Σ_ij g_ij ψ((θ − θ_i)/h_θ) ψ((φ − φ_j)/h_φ)

to a relative accuracy of about 1e-13 (``w`` = 16, ``sigma`` = 1.5; measured against
``ducc0.sht.synthesis_general`` in ``tests/test_torus.py``). This is what a non-uniform
spherical transform does internally (``ducc0.sht.synthesis_general``); here the grid is
built *once* and kept, so each further evaluation costs only the w × w sum, and the first
and second partial derivatives come from differentiating the window (ψ is an entire
function, so they are as accurate as the value). A Newton iteration over 10⁶ points then
pays one transform in all, not three transforms per iteration.

The covariant gradient and Hessian in the orthonormal frame (e_θ, e_φ) follow from the partial
derivatives:

    ∇_θ f = f_θ,   ∇_φ f = f_φ / sin θ,
    H_θθ = f_θθ,   H_φφ = f_φφ / sin²θ + cot θ f_θ,   H_θφ = (f_θφ − cot θ f_φ) / sin θ,

the same quantities as :class:`saddlestack.hessian.PointEvaluator` (which stays the reference).
The 1/sin θ factors amplify the window's (constant, absolute) error of the φ partials towards
the poles: measured over ℓ_max 200–3000 (``tests/test_torus.py``), relative to the maxima, the
gradient is good to 1e-11 + 1.1e-12/sin θ and the Hessian to 1e-8 + 3e-11/sin²θ. At ℓ_max 3000
that is 2e-9 and 1e-4 one pixel (Nside 1024) from a pole, 1e-7 for the Hessian 1° away; the
roots Newton finds depend only on the gradient.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .threads import n_threads, numba_threads

__all__ = ["TorusEvaluator"]


def _kb(a, w, beta, deriv=0):
    """Kaiser–Bessel window ψ(a) = I₀(β√(1 − (2a/w)²)) / I₀(β) on |a| ≤ w/2, or its derivatives
    (in the units of a), from the entire functions I₁(z)/z and I₂(z)/z² (finite at the edge)."""
    from scipy.special import ive

    s = 2.0 * np.asarray(a, float) / w
    z = beta * np.sqrt(np.clip(1.0 - s * s, 0.0, None))
    # I_ν(z) / I₀(β) = ive(ν, z) e^{z − β}; the ratios I₁(z)/z, I₂(z)/z² by series near z = 0.
    scale = np.exp(z - beta) / ive(0, beta)
    small = z < 1e-3
    zs = np.where(small, 1.0, z)
    # (ive carries e^{−z}; so must the series)
    j1 = np.where(small, (0.5 + z * z / 16.0) * np.exp(-z), ive(1, zs) / zs)
    j2 = np.where(small, (0.125 + z * z / 96.0) * np.exp(-z), ive(2, zs) / (zs * zs))
    if deriv == 0:
        return ive(0, z) * scale
    if deriv == 1:
        return -(2.0 / w) * beta ** 2 * s * j1 * scale
    return -(2.0 / w) ** 2 * beta ** 2 * (j1 - beta ** 2 * s * s * j2) * scale


def _window(w: int, sigma: float, degree: int):
    """β, and the polynomial coefficients (3, w, degree + 1) of ψ, ψ′, ψ″ on each of the w unit
    pieces, lowest power first: piece i is a = t + w/2 − 1 − i for t ∈ [0, 1), in the variable
    x = 2t − 1. Fitted in the Chebyshev basis; the coefficients of the entire ψ decay fast
    enough that the power basis loses nothing (degree 13: 7e-15 of max |ψ⁽ᵈ⁾|, all d)."""
    from numpy.polynomial import chebyshev as C

    beta = math.pi * math.sqrt((w / sigma) ** 2 * (sigma - 0.5) ** 2 - 0.8)
    x = np.cos(np.pi * (np.arange(4 * degree) + 0.5) / (4 * degree))
    t = 0.5 * (x + 1.0)
    coef = np.empty((3, w, degree + 1))
    for i in range(w):
        a = t + 0.5 * w - 1 - i
        for d in range(3):
            coef[d, i] = C.cheb2poly(C.chebfit(x, _kb(a, w, beta, d), degree))
    return beta, coef


def _window_ft(xi, w, beta, nodes: int = 400):
    """ψ̂(ξ) = ∫ ψ(a) cos(ξ a) da over |a| ≤ w/2, by Gauss–Legendre quadrature."""
    x, wt = np.polynomial.legendre.leggauss(nodes)
    a = 0.5 * w * x
    psi = _kb(a, w, beta) * wt * 0.5 * w
    out = np.empty(xi.size)
    for lo in range(0, xi.size, 4096):
        out[lo:lo + 4096] = np.cos(np.outer(xi[lo:lo + 4096], a)) @ psi
    return out


def _even_fast_len(n: int) -> int:
    from scipy.fft import next_fast_len

    n = next_fast_len(n)
    while n % 2:
        n = next_fast_len(n + 1)
    return n


class TorusEvaluator:
    """Value, gradient and Hessian of one band-limited field at arbitrary points, from a grid
    built once (see the module docstring): the same interface as
    :class:`saddlestack.hessian.PointEvaluator`, for callers that evaluate the same field many
    times (Newton refinement).

    Parameters
    ----------
    alm : ndarray
        Coefficients of the field (healpy ordering, µK).
    w : int
        Window support in grid points (even). With ``sigma`` = 1.5: w = 16 gives ~1e-13 of
        max |f|, 5e-12 of max |∇f| and 3e-10 of max |H| on a red (C_ℓ ∝ ℓ⁻²) test field away
        from the poles (near them see the module docstring), w = 14 about 40× more.
    sigma : float
        Oversampling of the kept grid; memory is about 2 σ² ℓ_max² × 8 bytes (ℓ_max = 3000:
        0.33 GB at σ = 1.5, 0.59 GB at σ = 2).
    nthreads : int, optional
        Threads for the transforms and the interpolation (default: all cores).
    """

    def __init__(self, alm: np.ndarray, *, w: int = 16, sigma: float = 1.5, degree: int = 13,
                 nthreads: int | None = None):
        import ducc0
        from ._healpix import alm_getlmax
        from scipy import fft

        if w % 2 or w < 4:
            raise ValueError(f"w must be an even number >= 4, got {w}")
        self.alm = np.ascontiguousarray(alm, dtype=np.complex128)
        self.lmax = lmax = alm_getlmax(self.alm.size)
        self.nthreads = nt = n_threads(nthreads)
        self.w = w
        self._exact = None
        beta, coef = _window(w, sigma, degree)
        self._coef = np.ascontiguousarray(coef.transpose(0, 2, 1)[:, ::-1])  # (3, degree + 1, w), Horner order
        # samples of the doubled circle, both directions (at least 2w, so that the window
        # never spans the circle at tiny ℓ_max)
        m = max(2 * lmax + 2, 2 * w)
        ntheta = m // 2 + 1
        # (and at least w + 6 points, so that the rows kept below, half the circle and a band
        # of w/2 + 2 either side, are distinct rows of it: only a tiny ℓ_max with σ < 1 needs more)
        n = _even_fast_len(max(int(math.ceil(sigma * m)), w + 6))
        self.n = n
        self.h = 2.0 * math.pi / n
        band = w // 2 + 2
        self._band = band
        inv_ft = 1.0 / _window_ft(np.arange(lmax + 1) * self.h, w, beta)
        # Clenshaw–Curtis rings θ_j = jπ/(ntheta − 1), j = 0..ntheta − 1 (poles included), on
        # the n points of the grid along φ, deconvolved by ψ̂ there: the φ-Fourier mode m of
        # the field is Σ_ℓ a_ℓm Y_ℓm, so the deconvolution scales a_ℓm by 1/ψ̂(m h). (The same
        # rows, to 1e-13, as synthesising on m points and resampling by FFT, without that FFT
        # pair: 0.4-0.9 s at ℓ_max 3000 on 2 threads.)
        per_m = np.repeat(inv_ft, lmax + 1 - np.arange(lmax + 1))  # healpy order: m-major
        nrow = n // 2 + 2 * band + 1
        grid = np.empty((max(nrow, ntheta), n))
        # The rings are synthesised into the grid's own first rows: each block of columns
        # below is read whole before the same columns are written, so they need no array of
        # their own (217 MB less at ℓ_max 3000, memory that was touched fresh on every build)
        rows = grid[:ntheta]
        ducc0.sht.synthesis_2d(alm=(self.alm * per_m)[None], spin=0, lmax=lmax, geometry="CC", ntheta=ntheta,
                               nphi=n, nthreads=nt, map=rows[None])
        del per_m
        # Along θ, column by column: the doubled circle is rows 0..lmax+1 then, going on
        # past the south pole, rows lmax..1 of the column half a turn away in φ. The column
        # at φ + π is the same circle run backwards (f(θ, φ + π) = f(−θ, φ)), so only the
        # first half of the columns are transformed.
        half = n // 2
        for lo in range(0, half, 1024):
            hi = min(lo + 1024, half)
            col = np.concatenate([rows[:, lo:hi], rows[ntheta - 2:0:-1, lo + half:hi + half]], axis=0)
            a = fft.rfft(col, axis=0, workers=nt)
            del col
            a = a[:lmax + 1]
            a *= (inv_ft * (n / m))[:, None]
            full = fft.irfft(a, n=n, axis=0, workers=nt)
            del a
            # rows k % n and (−k) % n of the doubled circle, k = −band..half + band, as slices
            # (half + band < n; the same copies as indexing by those arrays, 0.2-0.3 s faster at
            # ℓ_max 3000)
            grid[:band, lo:hi] = full[n - band:]
            grid[band:nrow, lo:hi] = full[:half + band + 1]
            grid[:band + 1, lo + half:hi + half] = full[band::-1]
            grid[band + 1:nrow, lo + half:hi + half] = full[n - 1:n - half - band - 1:-1]
            del full
        self._grid = grid if grid.shape[0] == nrow else grid[:nrow].copy()

    @property
    def nbytes(self) -> int:
        return self._grid.nbytes

    def locality_order(self, theta, phi) -> np.ndarray:
        """The permutation that evaluates points fastest: by bands of 8 grid rows in θ, then by φ
        within a band, so that consecutive points share the grid's cache lines (measured on 10⁶
        random points at ℓ_max 3000: 2.0× faster than random order, 1.3× faster than by θ alone)."""
        theta = np.asarray(theta, np.float64).ravel()
        phi = np.asarray(phi, np.float64).ravel()
        band = np.floor(theta / self.h).astype(np.int64) >> 3
        col = np.floor(np.mod(phi, 2.0 * math.pi) / self.h).astype(np.int64)
        return np.argsort(band * (self.n + 1) + col, kind="stable")

    def partials(self, theta, phi, *, second: bool = True, ordered: bool = False) -> np.ndarray:
        """(f, f_θ, f_φ, f_θθ, f_θφ, f_φφ): the field and its coordinate partial derivatives,
        shape (6, N) (3 rows with ``second=False``). ``ordered=True``: the points are already
        (nearly) in :meth:`locality_order`, e.g. a Newton iteration's points sorted once at
        its start; they are evaluated as given (the result is the same, only the speed differs)."""
        theta = np.ascontiguousarray(np.asarray(theta, np.float64).ravel())
        phi = np.ascontiguousarray(np.asarray(phi, np.float64).ravel())
        nder = 3 if second else 2
        out = np.empty((6 if second else 3, theta.size))
        with numba_threads(self.nthreads):
            if theta.size > 4096 and not ordered:
                order = self.locality_order(theta, phi)
                tmp = np.empty_like(out)
                _interpolate(self._grid, self._coef, nder, self.h, self._band, theta[order], phi[order], tmp)
                out[:, order] = tmp
            else:
                _interpolate(self._grid, self._coef, nder, self.h, self._band, theta, phi, out)
        return out

    def _polar(self, polar):
        """``polar`` (bool, from :func:`_covariant`): the points within 1/ℓ_max of a pole, where
        the 1/sin θ factors would amplify the window's error most (Hessian ~3e-11/sin²θ
        relative, 3e-4 at sin θ ℓ_max = 1 and ℓ_max 3000): these go to the transform."""
        if polar.any() and self._exact is None:
            from .hessian import PointEvaluator

            self._exact = PointEvaluator(self.alm, nthreads=self.nthreads)
        return polar

    def __call__(self, theta, phi, *, value: bool = True, ordered: bool = False):
        """``(value or None, gradient (2, N), hessian (3, N))`` as in ``PointEvaluator``
        (``ordered``: see :meth:`partials`)."""
        theta = np.asarray(theta, np.float64).ravel()
        phi = np.asarray(phi, np.float64).ravel()
        p = self.partials(theta, phi, ordered=ordered)
        grad, hess = np.empty((2, theta.size)), np.empty((3, theta.size))
        polar = np.empty(theta.size, bool)
        with numba_threads(self.nthreads):
            _covariant(theta, p, float(self.lmax), grad, hess, polar)
        polar = self._polar(polar)
        if polar.any():
            _, grad[:, polar], hess[:, polar] = self._exact(theta[polar], phi[polar], value=False)
        return (p[0] if value else None), grad, hess

    def value(self, theta, phi) -> np.ndarray:
        """f (µK), shape (N,)."""
        return self.partials(theta, phi, second=False)[0]

    def gradient(self, theta, phi, *, exact_poles: bool = True, ordered: bool = False) -> np.ndarray:
        """(∂_θ f, ∂_φ f / sin θ) in µK/rad, shape (2, N). ``exact_poles=False`` skips the
        transform near the poles (relative error ~1e-12/sin θ, ample for a direction);
        ``ordered``: see :meth:`partials`."""
        theta = np.asarray(theta, np.float64).ravel()
        phi = np.asarray(phi, np.float64).ravel()
        p = self.partials(theta, phi, second=False, ordered=ordered)
        grad = np.empty((2, theta.size))
        polar = np.empty(theta.size, bool)
        with numba_threads(self.nthreads):
            _covariant(theta, p, float(self.lmax), grad, np.empty((0, 0)), polar)
        if not exact_poles:
            return grad
        polar = self._polar(polar)
        if polar.any():
            grad[:, polar] = self._exact.gradient(theta[polar], phi[polar])
        return grad

    def hessian(self, theta, phi) -> np.ndarray:
        """(H_θθ, H_φφ, H_θφ) in µK/rad², shape (3, N)."""
        return self(theta, phi, value=False)[2]


@njit(cache=True, fastmath=True, inline="always")
def _pieces(coef, nder, t, s, kt, kp):
    """ψ, ψ′ (and ψ″ if ``nder`` = 3) on every piece, at fraction t ∈ [0, 1) into ``kt`` and at
    fraction s into ``kp``: Horner sums in x = 2t − 1 and y = 2s − 1, vectorised across the w
    pieces; ``coef`` (3, degree + 1, w), highest power first. The two coordinates' sums share
    one loop: two independent chains per step hide each other's latency (the partials 10-21%
    faster on 2 threads, the same sums bit for bit; 0.96M points near the roots of the
    Nside-1024 sky, interleaved A/B)."""
    x = 2.0 * t - 1.0
    y = 2.0 * s - 1.0
    nd = coef.shape[1]
    w = coef.shape[2]
    for d in range(nder):
        cd = coef[d]
        td = kt[d]
        pd = kp[d]
        for i in range(w):
            td[i] = cd[0, i]
            pd[i] = cd[0, i]
        for k in range(1, nd):
            for i in range(w):
                td[i] = td[i] * x + cd[k, i]
                pd[i] = pd[i] * y + cd[k, i]


@njit(cache=True, parallel=True, fastmath=True)
def _interpolate(grid, coef, nder, h, band, theta, phi, out):
    """The sums of the module docstring at each point: ``out`` rows f, f_θ, f_φ and, if
    ``nder`` = 3, f_θθ, f_θφ, f_φφ (reductions reordered by fastmath: ~1e-16 relative).

    The window's rows are first combined with the θ weights ψ, ψ′ (ψ″) into w-vectors, and
    each vector is dotted once with the φ weights at the end: no reduction per row. Against
    three dot products per row, 14-18% less time with the Hessian and 16-24% for the gradient
    alone (the best and median of 7 interleaved runs, in two such sets; 5·10⁵ random points at
    ℓ_max 3000, 2 threads); the sums differ in their rounding only (at most 1.5e-15 of the largest, f_φφ).
    The two loops over the window's columns are written out for a segment of the row and for
    a window that wraps round in φ: one name for both (a view or the copy) made the sums 2-17%
    slower (two sets of the runs above)."""
    w = coef.shape[2]
    n = grid.shape[1]
    inv_h = 1.0 / h
    npts = theta.size
    nchunk = min(npts, 256)
    for c in prange(nchunk):
        kt = np.empty((3, w))
        kp = np.empty((3, w))
        a0 = np.empty(w)
        a1 = np.empty(w)
        a2 = np.empty(w)
        vals = np.empty(w)
        for p in range(c * npts // nchunk, (c + 1) * npts // nchunk):
            u = theta[p] * inv_h
            fu = math.floor(u)
            v = phi[p] * inv_h
            fv = math.floor(v)
            _pieces(coef, nder, u - fu, v - fv, kt, kp)
            r0 = int(fu) - w // 2 + 1 + band
            c0 = (int(fv) - w // 2 + 1) % n
            for j in range(w):
                a0[j] = 0.0
                a1[j] = 0.0
                a2[j] = 0.0
            wrap = c0 + w > n
            for i in range(w):
                # a view and unsigned indices: numba's wrap-around of negative indices would
                # otherwise load the window element by element (24% slower, same sums)
                row = grid[np.uint64(r0 + i)]
                t0 = kt[0, i]
                t1 = kt[1, i]
                t2 = kt[2, i] if nder == 3 else 0.0  # (row 2 is not filled for the gradient alone)
                if not wrap:
                    seg = row[c0:c0 + w]
                    if nder == 3:
                        for j in range(w):
                            g = seg[j]
                            a0[j] += t0 * g
                            a1[j] += t1 * g
                            a2[j] += t2 * g
                    else:
                        for j in range(w):
                            g = seg[j]
                            a0[j] += t0 * g
                            a1[j] += t1 * g
                else:
                    for j in range(w):
                        vals[j] = row[np.uint64((c0 + j) % n)]
                    for j in range(w):
                        g = vals[j]
                        a0[j] += t0 * g
                        a1[j] += t1 * g
                        a2[j] += t2 * g
            f = ft = fp = ftt = ftp = fpp = 0.0
            for j in range(w):
                f += a0[j] * kp[0, j]
                ft += a1[j] * kp[0, j]
                fp += a0[j] * kp[1, j]
            if nder == 3:
                for j in range(w):
                    ftt += a2[j] * kp[0, j]
                    ftp += a1[j] * kp[1, j]
                    fpp += a0[j] * kp[2, j]
            # The window's argument is in grid units: each derivative brings 1/h.
            out[0, p] = f
            out[1, p] = ft * inv_h
            out[2, p] = fp * inv_h
            if nder == 3:
                out[3, p] = ftt * inv_h * inv_h
                out[4, p] = ftp * inv_h * inv_h
                out[5, p] = fpp * inv_h * inv_h


@njit(cache=True, parallel=True, error_model="numpy")
def _covariant(theta, p, lmax, grad, hess, polar):
    """The covariant gradient (and Hessian, unless ``hess`` is empty) of the module docstring
    from the partials ``p`` (rows f, f_θ, f_φ[, f_θθ, f_θφ, f_φφ]), and ``polar``: sin θ ℓ_max < 1
    (:meth:`TorusEvaluator._polar`). On a pole (sin θ = 0) the 1/sin θ terms are not finite,
    as in numpy (the callers evaluate the polar points exactly)."""
    second = hess.shape[0] > 0
    for k in prange(theta.size):
        st = math.sin(theta[k])
        polar[k] = st * lmax < 1.0
        grad[0, k] = p[1, k]
        grad[1, k] = p[2, k] / st
        if second:
            ct = math.cos(theta[k])
            hess[0, k] = p[3, k]
            hess[1, k] = p[5, k] / st ** 2 + ct / st * p[1, k]
            hess[2, k] = (p[4, k] - ct / st * p[2, k]) / st
