"""Fourier–Bessel expansion and azimuthal-mode filtering of flat stacked images (µK).

Paper section 3.2, eqs. (FB_expansion)–(FB_norm): a function on the disc r ≤ s with
f(s, φ) = 0 is expanded as f = Σ_{n≥1} Σ_m P_nm Ψ_nm with

    Ψ_nm(r, φ) = J_m(x_mn r / s) e^{imφ} / sqrt(2π N_nm),   N_nm = (s²/2) J²_{m+1}(x_mn),

x_mn the n-th positive zero of J_m, and P_nm = ∫_0^s ∫_0^{2π} f Ψ*_nm r dr dφ.

Conventions
    Images are ``img[iy, ix]`` on uniform bin-centre vectors ``x`` (axis 1) and ``y``
    (axis 0) in radians; r = hypot(x, y), φ = atan2(y, x) (from the x-axis towards y), as
    in :mod:`saddlestack.stacking`. Q + iU and Q_r + iU_r are passed as ONE complex image
    each, as the paper does; T (or Q, U alone) as a real image.
Negative m
    J_{−m} = (−1)^m J_m and x_{−m,n} = x_{|m|,n}, so Ψ_{n,−m} = (−1)^m conj(Ψ_nm). The paper's
    N_nm holds for negative m as written: at a zero of J_|m| the recurrence
    J_{ν−1} + J_{ν+1} = (2ν/x) J_ν gives J²_{1−|m|} = J²_{|m|−1} = J²_{|m|+1}, so every Ψ_nm
    has unit norm on the disc. A real image therefore has P_{n,−m} = (−1)^m conj(P_nm).
How the integral is computed
    The image is interpolated with a cubic B-spline (:func:`scipy.ndimage.map_coordinates`,
    half-sample-symmetric ``"reflect"`` boundary, so the disc may reach the outer pixel
    edges: s = 2° on a 4° stack is allowed) onto a polar grid: Gauss–Legendre nodes in r on
    [0, s] and uniform φ. An FFT in φ gives the azimuthal modes f_m(r) exactly for the
    interpolant (the φ grid has more points than the angular band limit of the image plus
    m_max, so nothing aliases), and P_nm = sqrt(2π/N_nm) ∫_0^s f_m(r) J_m(x_mn r/s) r dr by
    Gauss–Legendre quadrature (more nodes than the oscillations of J_m and of the image at
    pixel scale need). The quadrature of the interpolant is then accurate to ~1e-10; what
    remains is the cubic-spline error of the image itself, ∝ (k h)^4 for a smooth image
    with wavenumber k and pixel h, and ∝ h² for an image with a kink (e.g. cut at r = s).
    Measured (tests/test_fourier_bessel.py, 80×80 px over side 2.1 s unless stated): a
    single Ψ_nm with x_mn ≤ 15, zeroed outside the disc, returns its own coefficient to
    ≤ 6e-5 and leaks ≤ 2.3e-4 into the others (≤ 1.2e-2 at 20 px; ~h³ convergence);
    Parseval for a smooth tapered random field (ℓ ≈ 7.6 px) holds to 5e-6; a saddle-like
    stack (80 px over 4°, s = 2°, features ~7 px) with only m = ±2 puts < 2e-11 of its
    power into other m (the square grid couples m to m ± 4).
Azimuthal modes
    :func:`azimuthal_modes` returns f_m(r) = (1/2π) ∫ f(r, φ) e^{−imφ} dφ on circles;
    :func:`m_filter` keeps chosen m (or removes them, ``complement=True``) by evaluating the
    kept f_m(r) e^{imφ} at every pixel (cubic spline of f_m in r), without the n-truncation
    and the Dirichlet assumption of the Fourier–Bessel route; :func:`radial_profile` is the
    m = 0 circle average (paper Figure 5). For a saddle stack, Q − m_filter(Q, x, y, [0]) is
    the m = 4 part of Q, equal to U rotated clockwise by 22.5° (paper Figure 4).
"""
from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Iterable

import numpy as np
from scipy import ndimage, special

from ._atomic import atomic_path
from .errors import InputError

__all__ = [
    "FBCoefficients",
    "fb_transform",
    "fb_basis",
    "azimuthal_modes",
    "azimuthal_mode_operator",
    "m_filter",
    "radial_profile",
]

log = logging.getLogger(__name__)

_FORMAT = "saddlestack.FBCoefficients/1"


# -- input checks ------------------------------------------------------------------
def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _check_axis(v, name: str, size: int, what: str) -> tuple[np.ndarray, float]:
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 1 or v.size != size:
        raise InputError(f"{name} must be a 1-D array of {size} bin centres ({what}), got shape {v.shape}")
    if v.size < 4:
        raise InputError(f"{name} needs at least 4 bin centres for cubic interpolation, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{name} holds non-finite values")
    step = np.diff(v)
    d = float(step.mean())
    # 1e-6 relative: linspace/arange grids agree to ~1e-15; float32 grids to ~1e-7.
    if d <= 0 or not np.allclose(step, d, rtol=1e-6, atol=0):
        raise InputError(f"{name} must be uniformly spaced and increasing (bin centres in radians)")
    return v, d


def _check_image(image, x, y):
    """Validate an image and its grid; return (image, x, y, dx, dy, half_width)."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise InputError(f"image must be a 2-D array img[iy, ix], got shape {img.shape}")
    if img.shape[0] != img.shape[1]:
        raise InputError(f"image must be square, got shape {img.shape}")
    if not (np.issubdtype(img.dtype, np.number) or img.dtype == bool):
        raise InputError(f"image must be numeric, got dtype {img.dtype}")
    img = img.astype(np.complex128 if np.iscomplexobj(img) else np.float64)
    x, dx = _check_axis(x, "x", img.shape[1], "one per image column, axis 1")
    y, dy = _check_axis(y, "y", img.shape[0], "one per image row, axis 0")
    nbad = int((~np.isfinite(img)).sum())
    if nbad:
        raise InputError(f"image holds {nbad} NaN/inf pixels; fill them before the transform")
    # Distance from the origin to the nearest outer pixel edge.
    half = min(-x[0] + dx / 2, x[-1] + dx / 2, -y[0] + dy / 2, y[-1] + dy / 2)
    if half <= 0:
        raise InputError("x and y must straddle 0: the origin (r = 0) has to lie inside the image")
    return img, x, y, dx, dy, half


def _check_radius(value, half: float, name: str) -> float:
    try:
        r = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a positive number in radians, got {value!r}") from None
    if not math.isfinite(r) or r <= 0:
        raise InputError(f"{name} must be a positive finite angle in radians, got {value!r}")
    # 1e-9 relative slack: radius = size/2 computed from the bin centres differs by rounding.
    if r > half * (1 + 1e-9):
        raise InputError(
            f"{name}={r:.6g} rad exceeds the image half-width {half:.6g} rad (origin to the "
            "nearest outer pixel edge): the disc must lie inside the image"
        )
    return min(r, half)


def _check_m_list(m_keep, name: str = "m_keep") -> list[int]:
    if isinstance(m_keep, numbers.Integral) and not isinstance(m_keep, bool):
        m_keep = [m_keep]
    try:
        values = list(m_keep)
    except TypeError:
        raise InputError(f"{name} must be a sequence of integers, got {m_keep!r}") from None
    out = []
    for m in values:
        if isinstance(m, bool) or not isinstance(m, numbers.Integral):
            raise InputError(f"{name} must hold integers (azimuthal orders), got {m!r}")
        out.append(int(m))
    return sorted(set(out))


def _symmetric(ms: Iterable[int]) -> bool:
    s = set(ms)
    return s == {-m for m in s}


# -- polar sampling kernel ------------------------------------------------------------
def _n_phi(r_max: float, h: float, m_max: int) -> int:
    """Points on a circle of radius r_max: 4 per pixel of circumference (the cubic
    interpolant's angular content is ~π r/h) plus 2 m_max, so f_m for |m| ≤ m_max does not
    alias; even, and at least 64."""
    n = 4 * math.ceil(math.pi * r_max / h) + 2 * m_max + 2
    return max(64, n + (n % 2))


def _n_r(r_max: float, h: float, kmax: float) -> int:
    """Gauss–Legendre nodes on [0, r_max] for an integrand oscillating at up to π/h + kmax:
    0.7 nodes per radian of phase (ωs), comfortably above the ~e/4 ≈ 0.68 that Gauss–Legendre
    needs to integrate e^{iωr} to machine precision, plus 16."""
    return int(math.ceil(0.7 * (math.pi / h + kmax) * r_max)) + 16


class _Sampler:
    """Cubic B-spline interpolant of an image, evaluated at polar points (r, φ)."""

    def __init__(self, img, x, y, dx, dy):
        self.complex = np.iscomplexobj(img)
        parts = (img.real, img.imag) if self.complex else (img,)
        # Prefilter once; "reflect" = half-sample symmetric about the outer pixel edges.
        self.coef = [ndimage.spline_filter(p, order=3, mode="reflect") for p in parts]
        self.x0, self.y0, self.dx, self.dy = x[0], y[0], dx, dy

    def __call__(self, r: np.ndarray, phi: np.ndarray) -> np.ndarray:
        rr, pp = np.meshgrid(r, phi, indexing="ij")
        coords = np.array([((rr * np.sin(pp)) - self.y0) / self.dy, ((rr * np.cos(pp)) - self.x0) / self.dx])
        vals = [ndimage.map_coordinates(c, coords, order=3, mode="reflect", prefilter=False) for c in self.coef]
        return vals[0] + 1j * vals[1] if self.complex else vals[0] + 0j


def _modes_on_circles(sampler: _Sampler, r: np.ndarray, ms: np.ndarray, n_phi: int) -> np.ndarray:
    """f_m(r_i) = (1/2π)∮ f e^{−imφ} dφ for the interpolant, shape (r.size, ms.size)."""
    phi = 2 * np.pi * np.arange(n_phi) / n_phi
    fft = np.fft.fft(sampler(r, phi), axis=1) / n_phi
    return fft[:, np.mod(ms, n_phi)]


@lru_cache(maxsize=64)
def _zeros_and_norm(m: int, n_max: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """x_mn (n = 1..n_max) and N_nm = (s²/2) J²_{m+1}(x_mn) (valid for negative m, see module doc).

    Cached (read-only arrays): the zeros are found by iteration, the slow part of a transform."""
    zeros = special.jn_zeros(abs(m), n_max)
    norm = 0.5 * radius**2 * special.jv(m + 1, zeros) ** 2
    zeros.flags.writeable = norm.flags.writeable = False
    return zeros, norm


@lru_cache(maxsize=16)
def _fb_kernels(radius: float, nr: int, n_max: int, m_max: int) -> tuple[np.ndarray, tuple]:
    """Gauss–Legendre nodes r (nr,) on [0, s] and, for |m| = 0..m_max, the (n_max, nr) matrices
    J_|m|(x_mn r/s) sqrt(2π/N_nm) w r that map f_m(r) to P_nm (times (−1)^m for m < 0).

    Cached (read-only): a stack's images share the grid, so repeated transforms (Q + iU,
    Q_r + iU_r, T, simulations) pay for the nodes and Bessel functions once."""
    t, w = np.polynomial.legendre.leggauss(nr)
    r = 0.5 * radius * (t + 1)
    w = 0.5 * radius * w
    kernels = []
    for mu in range(m_max + 1):
        zeros, norm = _zeros_and_norm(mu, n_max, radius)
        kernel = special.jv(mu, np.outer(zeros / radius, r)) * np.sqrt(2 * np.pi / norm)[:, None] * (w * r)
        kernel.flags.writeable = False
        kernels.append(kernel)
    r.flags.writeable = False
    return r, tuple(kernels)


def _disc_image(image, x, y, r_max):
    """Checked image and grid, the disc radius (default and maximum: origin to the nearest
    outer pixel edge) and the pixel size h = min(dx, dy)."""
    img, x, y, dx, dy, half = _check_image(image, x, y)
    r_max = half if r_max is None else _check_radius(r_max, half, "r_max")
    return img, x, y, dx, dy, r_max, min(dx, dy)


# -- results --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FBCoefficients:
    """Fourier–Bessel coefficients P_nm of an image on the disc r ≤ ``radius`` (µK·rad).

    P_nm carries the image unit times radians (Ψ_nm has unit 1/rad), so that
    Σ |P_nm|² = ∫_disc |f|² r dr dφ.

    Attributes
    ----------
    coeffs : ndarray of complex, shape (n_max, 2 m_max + 1)
        P_nm at ``coeffs[n - 1, m + m_max]``.
    n : ndarray of int, shape (n_max,)
        Radial orders 1..n_max.
    m : ndarray of int, shape (2 m_max + 1,)
        Azimuthal orders −m_max..m_max.
    radius : float
        Disc radius s, radians.
    real : bool
        True if the coefficients describe a real image (a real input, and for
        :meth:`filtered` a set of kept m symmetric under m → −m); :meth:`reconstruct`
        then returns a real array.
    """

    coeffs: np.ndarray
    n: np.ndarray
    m: np.ndarray
    radius: float
    real: bool = False

    def __post_init__(self):
        coeffs = np.asarray(self.coeffs, dtype=np.complex128)
        n = np.asarray(self.n, dtype=np.int64)
        m = np.asarray(self.m, dtype=np.int64)
        if coeffs.ndim != 2 or coeffs.shape != (n.size, m.size):
            raise InputError(f"coeffs has shape {coeffs.shape}, expected (len(n), len(m)) = ({n.size}, {m.size})")
        if n.size == 0 or not np.array_equal(n, np.arange(1, n.size + 1)):
            raise InputError("n must be 1..n_max")
        m_max = (m.size - 1) // 2
        if m.size % 2 != 1 or not np.array_equal(m, np.arange(-m_max, m_max + 1)):
            raise InputError("m must be -m_max..m_max")
        radius = float(self.radius)
        if not math.isfinite(radius) or radius <= 0:
            raise InputError(f"radius must be a positive angle in radians, got {self.radius!r}")
        checked = {"coeffs": coeffs, "n": n, "m": m, "radius": radius, "real": bool(self.real)}
        for name, value in checked.items():  # frozen: normalise the fields in place
            object.__setattr__(self, name, value)

    @property
    def n_max(self) -> int:
        return int(self.n.size)

    @property
    def m_max(self) -> int:
        return int((self.m.size - 1) // 2)

    def __getitem__(self, nm: tuple[int, int]) -> complex:
        """P_nm for ``coeffs[n, m]`` with the paper's indices (n ≥ 1, |m| ≤ m_max)."""
        n, m = nm
        if not (1 <= n <= self.n_max and -self.m_max <= m <= self.m_max):
            raise InputError(f"(n, m) = {nm!r} outside n = 1..{self.n_max}, |m| <= {self.m_max}")
        return complex(self.coeffs[n - 1, m + self.m_max])

    def power_by_m(self) -> np.ndarray:
        """⟨|P_nm|²⟩_n (µK² rad²) for each m, shape (2 m_max + 1,), aligned with :attr:`m`."""
        return np.mean(np.abs(self.coeffs) ** 2, axis=0)

    def power_by_n(self) -> np.ndarray:
        """⟨|P_nm|²⟩_m (µK² rad²) for each n, shape (n_max,), aligned with :attr:`n`."""
        return np.mean(np.abs(self.coeffs) ** 2, axis=1)

    def filtered(self, m_keep) -> "FBCoefficients":
        """A copy with only the azimuthal orders in ``m_keep`` kept, all others zeroed.

        Parameters
        ----------
        m_keep : int or sequence of int
            Orders to keep, each within −m_max..m_max.
        """
        keep = _check_m_list(m_keep)
        bad = [m for m in keep if abs(m) > self.m_max]
        if bad:
            raise InputError(f"m_keep holds {bad}, outside the expansion's |m| <= {self.m_max}")
        coeffs = np.zeros_like(self.coeffs)
        cols = [m + self.m_max for m in keep]
        coeffs[:, cols] = self.coeffs[:, cols]
        return replace(self, coeffs=coeffs, real=self.real and _symmetric(keep))

    def reconstruct(self, x, y) -> np.ndarray:
        """Σ_nm P_nm Ψ_nm (µK) on a grid, zero outside the disc.

        Parameters
        ----------
        x, y : array_like, shape (nx,), (ny,)
            Bin centres in radians (x along axis 1, y along axis 0); any 1-D vectors.

        Returns
        -------
        ndarray, shape (ny, nx)
            Real if :attr:`real`, else complex.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.ndim != 1 or y.ndim != 1:
            raise InputError(f"x and y must be 1-D coordinate vectors, got shapes {x.shape}, {y.shape}")
        rr = np.hypot(x[None, :], y[:, None])
        pp = np.arctan2(y[:, None], x[None, :])
        inside = rr <= self.radius
        # Bessel functions are the cost: evaluate them once per distinct radius (a grid
        # symmetric about 0 repeats each radius up to 8 times) and once per |m|, using
        # J_{-m} = (-1)^m J_m. Radii equal to 1e-14 s (rounding of a symmetric grid)
        # share one evaluation: a relative change of J below ~1e-14 x_mn.
        key, r_index = np.unique(np.round(rr[inside] / self.radius, 14), return_inverse=True)
        r = key * self.radius
        phi = pp[inside]
        total = np.zeros(phi.size, dtype=np.complex128)
        for mu in range(self.m_max + 1):
            orders = [m for m in {mu, -mu} if np.any(self.coeffs[:, m + self.m_max])]
            if not orders:
                continue
            zeros, norm = _zeros_and_norm(mu, self.n_max, self.radius)
            bessel = special.jv(mu, np.outer(r, zeros / self.radius)) / np.sqrt(2 * np.pi * norm)
            for m in orders:
                sign = (-1) ** mu if m < 0 else 1
                c = self.coeffs[:, m + self.m_max]
                radial = sign * (bessel @ c.real + 1j * (bessel @ c.imag))  # BLAS: real @ real
                total += radial[r_index] * np.exp(1j * m * phi)
        out = np.zeros(rr.shape, dtype=np.complex128)
        out[inside] = total
        return out.real.copy() if self.real else out

    # -- persistence ----------------------------------------------------------
    def save(self, path) -> None:
        """Write to a ``.npz`` file (atomically)."""
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, format=np.array(_FORMAT), coeffs=self.coeffs, n=self.n, m=self.m,
                         radius=np.array(self.radius), real=np.array(self.real))

    @classmethod
    def load(cls, path) -> "FBCoefficients":
        """Read coefficients written by :meth:`save`."""
        try:
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
                if str(data["format"]) != _FORMAT:
                    raise InputError(f"{path} is not a saddlestack FBCoefficients file")
                kw = {k: np.array(data[k]) for k in ("coeffs", "n", "m")}
                kw["radius"] = float(data["radius"])
                kw["real"] = bool(data["real"])
        except InputError:
            raise
        except FileNotFoundError:
            raise InputError(f"FBCoefficients file {path} does not exist") from None
        except Exception as exc:  # zipfile, EOF, missing keys: all mean a bad file
            raise InputError(f"FBCoefficients file {path} is unreadable or corrupt: {exc}") from None
        return cls(**kw)


# -- public functions -------------------------------------------------------------------
def fb_basis(n: int, m: int, x, y, *, radius: float) -> np.ndarray:
    """Ψ_nm (1/rad) on a grid, zero outside the disc r ≤ ``radius`` (paper eq. FB_efunc).

    Parameters
    ----------
    n, m : int
        Radial order n ≥ 1 and azimuthal order m (any sign).
    x, y : array_like, shape (nx,), (ny,)
        Bin centres in radians (x along axis 1, y along axis 0).
    radius : float
        Disc radius s, radians.

    Returns
    -------
    ndarray of complex, shape (ny, nx)
    """
    n = _check_int(n, "n", 1)
    if isinstance(m, bool) or not isinstance(m, numbers.Integral):
        raise InputError(f"m must be an integer, got {m!r}")
    m = int(m)
    coeffs = np.zeros((n, 2 * abs(m) + 1), dtype=np.complex128)
    coeffs[n - 1, m + abs(m)] = 1.0
    fb = FBCoefficients(coeffs, np.arange(1, n + 1), np.arange(-abs(m), abs(m) + 1), radius)
    return fb.reconstruct(x, y)


def fb_transform(image, x, y, *, radius: float, n_max: int = 30, m_max: int = 8) -> FBCoefficients:
    """Fourier–Bessel coefficients P_nm (µK·rad) of an image on the disc r ≤ ``radius``.

    P_nm = ∫_0^s ∫_0^{2π} f(r, φ) Ψ*_nm(r, φ) r dr dφ (paper section 3.2), computed from a
    cubic-spline interpolant of the image on a Gauss–Legendre × uniform polar grid (see
    the module docstring for the method and its accuracy).

    Parameters
    ----------
    image : array_like, shape (npix, npix)
        Real (T, Q, U, ...) or complex (Q + iU, Q_r + iU_r) image in µK, ``img[iy, ix]``.
    x, y : array_like, shape (npix,)
        Uniform, increasing bin centres in radians (x along axis 1, y along axis 0); the
        origin must lie inside the image.
    radius : float
        Disc radius s in radians; at most the distance from the origin to the nearest
        outer pixel edge (so s = size/2 of a centred stack is allowed).
    n_max : int
        Radial orders n = 1..n_max.
    m_max : int
        Azimuthal orders m = −m_max..m_max.

    Returns
    -------
    FBCoefficients
    """
    img, x, y, dx, dy, half = _check_image(image, x, y)
    s = _check_radius(radius, half, "radius")
    n_max = _check_int(n_max, "n_max", 1)
    m_max = _check_int(m_max, "m_max", 0)
    h = min(dx, dy)
    ms = np.arange(-m_max, m_max + 1)
    kmax = float(_zeros_and_norm(m_max, n_max, s)[0][-1]) / s
    nr, nphi = _n_r(s, h, kmax), _n_phi(s, h, m_max)
    r, kernels = _fb_kernels(s, nr, n_max, m_max)
    fm = _modes_on_circles(_Sampler(img, x, y, dx, dy), r, ms, nphi)
    log.debug("fb_transform: %d radial x %d azimuthal nodes for n_max=%d, m_max=%d", nr, nphi, n_max, m_max)
    coeffs = np.empty((n_max, ms.size), dtype=np.complex128)
    for mu, kernel in enumerate(kernels):  # J_{-m} = (-1)^m J_m
        cols = sorted({m_max + mu, m_max - mu})
        block = fm[:, cols]
        # real kernel times real and imaginary parts: BLAS, where real @ complex is not
        block = kernel @ block.real + 1j * (kernel @ block.imag)
        if mu % 2:
            block[:, 0] *= -1  # column m = −mu
        coeffs[:, cols] = block
    return FBCoefficients(coeffs, np.arange(1, n_max + 1), ms, s, real=not np.iscomplexobj(img))


def azimuthal_modes(image, x, y, *, m_max: int = 8, nr: int | None = None,
                    r_max: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal Fourier components f_m(r) (µK) of an image on circles about the origin.

    f_m(r) = (1/2π) ∫_0^{2π} f(r, φ) e^{−imφ} dφ, so f = Σ_m f_m(r) e^{imφ}. A real image
    has f_{−m} = conj(f_m).

    Parameters
    ----------
    image : array_like, shape (npix, npix)
        Real or complex image in µK, ``img[iy, ix]``.
    x, y : array_like, shape (npix,)
        Uniform bin centres in radians (x along axis 1, y along axis 0).
    m_max : int
        Orders m = −m_max..m_max.
    nr : int, optional
        Number of radial bins of equal width on [0, r_max]; default one per pixel.
    r_max : float, optional
        Outer radius in radians; default (and maximum) the distance from the origin to the
        nearest outer pixel edge.

    Returns
    -------
    r : ndarray, shape (nr,)
        Bin centres (i + 1/2) r_max / nr, radians; each f_m is the exact circle average of
        the cubic interpolant at that radius (not an average over the annulus).
    modes : ndarray of complex, shape (nr, 2 m_max + 1)
        f_m(r_i) at ``modes[i, m + m_max]``.
    """
    img, x, y, dx, dy, r_max, h = _disc_image(image, x, y, r_max)
    m_max = _check_int(m_max, "m_max", 0)
    nr = max(1, int(round(r_max / h))) if nr is None else _check_int(nr, "nr", 1)
    r = (np.arange(nr) + 0.5) * r_max / nr
    ms = np.arange(-m_max, m_max + 1)
    return r, _modes_on_circles(_Sampler(img, x, y, dx, dy), r, ms, _n_phi(r_max, h, m_max))


def azimuthal_mode_operator(x, y, m: int, *, nr: int, r_max: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The linear map image -> f_m(r_i) of :func:`azimuthal_modes` for one order ``m``, as a
    matrix: ``r, op = azimuthal_mode_operator(x, y, m, nr=nr)`` and then
    ``images.reshape(k, -1) @ op.reshape(nr, -1).T`` gives ``azimuthal_modes(image, x, y,
    m_max=m, nr=nr)[1][:, 2 * m]`` for k images at once (a jackknife's 48 delete-one stacks
    in one product; a 4-index ``einsum`` of the same is far slower), equal to rounding
    (~1e-15 relative).

    ``azimuthal_modes`` samples the cubic B-spline interpolant on ``n_phi`` points of each
    circle (:func:`_n_phi` of ``m_max = m``) and takes their discrete Fourier component;
    the interpolant is the prefilter F (``scipy.ndimage.spline_filter1d``, half-sample
    symmetric, a matrix per axis) followed by four B-spline weights per axis at each point,
    with the same reflection at the edges. So f_m = Σ_ab op[r, a, b] img[a, b] with
    op = F_yᵀ B F_x, B holding the e^{−imφ}/n_phi-weighted B-spline weights. Cached per grid.

    Returns
    -------
    r : ndarray (nr,)
        Bin centres, radians (as :func:`azimuthal_modes`).
    op : complex ndarray (nr, ny, nx), read-only
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    _disc_image(np.zeros((y.size, x.size)), x, y, r_max)  # the checks of azimuthal_modes
    m = _check_int(m, "m", 0)
    nr = _check_int(nr, "nr", 1)
    return _mode_operator(x.tobytes(), y.tobytes(), m, nr, None if r_max is None else float(r_max))


@lru_cache(maxsize=32)
def _mode_operator(xb: bytes, yb: bytes, m: int, nr: int, r_max):
    x, y = np.frombuffer(xb), np.frombuffer(yb)
    _, x, y, dx, dy, r_max, h = _disc_image(np.zeros((y.size, x.size)), x, y, r_max)
    n_phi = _n_phi(r_max, h, m)
    r = (np.arange(nr) + 0.5) * r_max / nr
    rr, pp = np.meshgrid(r, 2 * np.pi * np.arange(n_phi) / n_phi, indexing="ij")
    iy, wy = _bspline3((rr * np.sin(pp) - y[0]) / dy, y.size)
    ix, wx = _bspline3((rr * np.cos(pp) - x[0]) / dx, x.size)
    weights = (np.exp(-1j * m * pp) / n_phi)[..., None, None] * wy[..., :, None] * wx[..., None, :]
    shape = iy.shape[:2] + (4, 4)
    b = np.zeros((nr, y.size, x.size), complex)
    np.add.at(b, (np.broadcast_to(np.arange(nr)[:, None, None, None], shape),
                  np.broadcast_to(iy[..., :, None], shape), np.broadcast_to(ix[..., None, :], shape)), weights)
    fy = ndimage.spline_filter1d(np.eye(y.size), order=3, axis=0, mode="reflect")
    fx = ndimage.spline_filter1d(np.eye(x.size), order=3, axis=0, mode="reflect")
    op = fy.T @ b @ fx  # per radius r: F_yᵀ B_r F_x (matrix products, not a 4-index einsum)
    r.flags.writeable = op.flags.writeable = False
    return r, op


def _bspline3(u, n):
    """The four coefficient indices (reflected at the edges as ``mode="reflect"``: −1 → 0,
    n → n − 1) and cubic B-spline weights of each coordinate ``u`` (in pixels): (..., 4) each."""
    f = np.floor(u)
    t = u - f
    w = np.stack([(1 - t) ** 3 / 6, (3 * t**3 - 6 * t**2 + 4) / 6, (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6,
                  t**3 / 6], -1)
    idx = f.astype(np.int64)[..., None] + np.arange(-1, 3)
    idx = np.where(idx < 0, -idx - 1, idx)
    return np.where(idx >= n, 2 * n - idx - 1, idx), w


def m_filter(image, x, y, m_keep, *, complement: bool = False, r_max: float | None = None,
             fill_value: float = 0.0) -> np.ndarray:
    """The image (µK) with only the azimuthal orders ``m_keep`` kept (or removed).

    The kept part Σ_{m ∈ m_keep} f_m(r) e^{imφ} is evaluated at every pixel centre inside
    r_max: f_m is computed on circles every quarter pixel in r (as in
    :func:`azimuthal_modes`) and cubic-spline interpolated to the pixel's r. Unlike
    ``fb_transform(...).filtered(m_keep).reconstruct(x, y)`` this neither truncates in n
    nor assumes f(s) = 0. Its error is the cubic-interpolation error of the image
    (~1e-4 of the peak for features ~7 pixels wide; see the tests).

    Parameters
    ----------
    image, x, y
        As in :func:`azimuthal_modes`.
    m_keep : int or sequence of int
        Azimuthal orders to keep (any sign; duplicates ignored).
    complement : bool
        If True return ``image`` minus the ``m_keep`` part, i.e. every other order at the
        image's native resolution: ``m_filter(Q, x, y, [0], complement=True)`` is Q without
        its monopole (the m = 4 part of a saddle-stack Q).
    r_max : float, optional
        Radius in radians within which the modes are computed (default as in
        :func:`azimuthal_modes`).
    fill_value : float
        Value of the pixels beyond r_max, where circles leave the image (the corners).

    Returns
    -------
    ndarray, shape (npix, npix)
        Real if ``image`` is real and ``m_keep`` is symmetric under m → −m (then the kept
        part of a real image is real), else complex.
    """
    img, x, y, dx, dy, r_max, h = _disc_image(image, x, y, r_max)
    keep = _check_m_list(m_keep)
    real_out = not np.iscomplexobj(img) and _symmetric(keep)
    rr = np.hypot(x[None, :], y[:, None])
    pp = np.arctan2(y[:, None], x[None, :])
    inside = rr <= r_max
    kept = np.zeros(int(inside.sum()), dtype=np.complex128)
    if keep:
        from scipy.interpolate import CubicSpline  # (here: its import costs the main job's theory 0.3 s)

        # Quarter-pixel radial spacing: the cubic spline of f_m(r) then adds an error
        # ~(1/4)^4 of the image's own interpolation error.
        r = np.linspace(0.0, r_max, int(math.ceil(4 * r_max / h)) + 1)
        ms = np.array(keep)
        fm = _modes_on_circles(_Sampler(img, x, y, dx, dy), r, ms, _n_phi(r_max, h, int(np.abs(ms).max())))
        r_in, p_in = rr[inside], pp[inside]
        for j, m in enumerate(ms):
            spline_re = CubicSpline(r, fm[:, j].real)
            spline_im = CubicSpline(r, fm[:, j].imag)
            kept += (spline_re(r_in) + 1j * spline_im(r_in)) * np.exp(1j * m * p_in)
    out = np.full(rr.shape, fill_value, dtype=np.complex128)
    out[inside] = img[inside] - kept if complement else kept
    return out.real.copy() if real_out else out


def radial_profile(image, x, y, nbins: int, *, r_max: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal mean (µK) of an image, the m = 0 radial profile (paper Figure 5).

    Parameters
    ----------
    image, x, y, r_max
        As in :func:`azimuthal_modes`.
    nbins : int
        Number of radial bins of equal width on [0, r_max].

    Returns
    -------
    r : ndarray, shape (nbins,)
        Bin centres, radians.
    profile : ndarray, shape (nbins,)
        (1/2π) ∮ f(r, φ) dφ at each r (circle average of the cubic interpolant); real for a
        real image.
    """
    nbins = _check_int(nbins, "nbins", 1)
    r, modes = azimuthal_modes(image, x, y, m_max=0, nr=nbins, r_max=r_max)
    prof = modes[:, 0]
    return r, (prof.real.copy() if not np.iscomplexobj(image) else prof)
