"""The HEALPix pixel functions of ``saddlestack run``'s path, without importing healpy.

``import healpy`` costs about 0.9 s beyond the package's other imports (it imports matplotlib and
astropy.coordinates for its plotting and rotation modules), all of it on one core before the
run's first step. These functions give healpy's results **bit for bit** (``tests/test_healpix.py``
compares them on every pixel of several Nside and on random angles):

* integer pixel maps (``ang2pix``, ``ring2nest``, ``nest2ring``, ``xyf2pix``, ``pix2xyf``,
  ``get_all_neighbours``, and ``reorder_n2r``: healpy's ``reorder(n2r=True)``) are ducc0's
  ``Healpix_Base``, which agrees with healpy exactly;
* the floating-point ones (``pix2ang``, ``pix2vec``: :mod:`saddlestack._healpix_kernels`;
  ``boundaries``) follow healpix_cxx's ``pix2loc``/``xyf2loc`` and ``locToVec`` operation by
  operation (ducc0's own ``pix2ang`` and ``pix2vec`` round differently, by up to one ulp), and
  ``ang2vec``, ``vec2ang``, ``gauss_beam`` are healpy's numpy code.

Inputs are trusted (the public functions check them first): RING order unless ``nest``; angles
in radians, θ in [0, π].
"""
from __future__ import annotations

import functools
import math

import numpy as np

#: healpy's sentinel of a bad pixel
UNSEEN = -1.6375e30

#: HEALPix base-face tables (healpix_base.cc): ring of each face's southern corner, in units of
#: Nside, and longitude of its corner, in units of π/4.
_JRLL = np.array([2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4], np.int64)
_JPLL = np.array([1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7], np.int64)


@functools.lru_cache(maxsize=8)
def _base(nside: int, nest: bool = False):
    import ducc0

    return ducc0.healpix.Healpix_Base(int(nside), "NEST" if nest else "RING")


def _threads() -> int:
    from .threads import n_threads

    return n_threads()


def isnpixok(npix) -> bool:
    """True if ``npix`` = 12 Nside² for an integer Nside >= 1 (healpy also accepts 0)."""
    npix = int(npix)
    nside = math.isqrt(npix // 12) if npix >= 12 else 0
    return nside >= 1 and 12 * nside * nside == npix


def npix2nside(npix) -> int:
    """Nside of a map of ``npix`` pixels (ValueError if there is none)."""
    if not isnpixok(npix):
        raise ValueError(f"{npix} is not a valid number of HEALPix pixels (12 Nside²)")
    return math.isqrt(int(npix) // 12)


def nside2resol(nside) -> float:
    """Side of a pixel of equal area, radians: √(4π / 12 Nside²)."""
    return math.sqrt(4.0 * math.pi / (12 * int(nside) ** 2))


def nside2pixarea(nside) -> float:
    """Pixel area, steradians."""
    return 4.0 * math.pi / (12 * int(nside) ** 2)


def alm_getlmax(nalm) -> int:
    """ℓ_max of a healpy-ordered a_ℓm array of ``nalm`` (m_max = ℓ_max) entries, −1 if none fits."""
    x = (-3 + math.sqrt(1 + 8 * int(nalm))) / 2
    return int(x) if x == math.floor(x) else -1


def alm_getlm(lmax: int):
    """(ℓ, m) of every entry of a healpy-ordered a_ℓm array of ℓ_max = m_max = ``lmax``."""
    i = np.arange((lmax + 1) * (lmax + 2) // 2)
    m = (np.ceil(((2 * lmax + 1) - np.sqrt((2 * lmax + 1) ** 2 - 8 * (i - lmax))) / 2)).astype(int)
    return i - m * (2 * lmax + 1 - m) // 2, m


def alm_getidx(lmax: int, ell, m):
    """Index of (ℓ, m) in a healpy-ordered a_ℓm array of ℓ_max = m_max = ``lmax``."""
    return m * (2 * lmax + 1 - m) // 2 + ell


def ang2pix(nside, theta, phi, nest: bool = False):
    """Pixel of each (θ, φ)."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, np.float64), np.asarray(phi, np.float64))
    pix = _base(nside, nest).ang2pix(np.stack([theta, phi], axis=-1), nthreads=_threads())
    return pix if pix.ndim else int(pix)


def ring2nest(nside, pix):
    return _base(nside).ring2nest(np.asarray(pix, np.int64), nthreads=_threads())


def nest2ring(nside, pix):
    return _base(nside).nest2ring(np.asarray(pix, np.int64), nthreads=_threads())


def xyf2pix(nside, x, y, face):
    """RING pixel at face coordinates (x, y) of base face ``face``."""
    x, y, face = np.broadcast_arrays(*(np.asarray(a, np.int64) for a in (x, y, face)))
    return _base(nside).xyf2pix(np.stack([x, y, face], axis=-1), nthreads=_threads())


def pix2xyf(nside, pix):
    """(x, y, face) of RING pixels, as three arrays."""
    out = _base(nside).pix2xyf(np.asarray(pix, np.int64), nthreads=_threads())
    return out[..., 0], out[..., 1], out[..., 2]


def reorder_n2r(maps):
    """NESTED maps (..., npix) in RING order (a permutation: values and dtype unchanged)."""
    maps = np.asarray(maps)
    nside = npix2nside(maps.shape[-1])
    return maps[..., ring2nest(nside, np.arange(maps.shape[-1]))]


def get_all_neighbours(nside, pix):
    """(8, ...) RING neighbours SW, W, NW, N, NE, E, SE, S of RING pixels, −1 where missing."""
    return np.moveaxis(_base(nside).neighbors(np.asarray(pix, np.int64), nthreads=_threads()), -1, 0)


def pix2ang(nside, pix):
    """(θ, φ) of RING pixel centres, radians (healpix_cxx's ``pix2ang``: a numba kernel)."""
    from ._healpix_kernels import pix2ang_ring

    pix = np.asarray(pix, np.int64)
    flat = np.ascontiguousarray(pix.ravel())
    theta, phi = np.empty(flat.size), np.empty(flat.size)
    pix2ang_ring(int(nside), flat, theta, phi)
    return theta.reshape(pix.shape), phi.reshape(pix.shape)


def pix2vec(nside, pix):
    """Unit vectors of RING pixel centres, as healpy's tuple (x, y, z)."""
    from ._healpix_kernels import pix2vec_ring

    pix = np.asarray(pix, np.int64)
    flat = np.ascontiguousarray(pix.ravel())
    out = np.empty((flat.size, 3))
    pix2vec_ring(int(nside), flat, out)
    return tuple(out[:, k].reshape(pix.shape) for k in range(3))


def _loc2vec(z, phi, sth):
    """healpix_cxx's ``locToVec``: (..., 3) unit vectors; ``sth`` NaN where it is not known."""
    have = ~np.isnan(sth)
    s = np.where(have, sth, np.sqrt((1.0 - z) * (1.0 + z)))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def ang2vec(theta, phi):
    """(..., 3) unit vectors at (θ, φ) (healpy's ``ang2vec``)."""
    sintheta = np.sin(theta)
    return np.array([sintheta * np.cos(phi), sintheta * np.sin(phi), np.cos(theta)]).T


def vec2ang(vectors):
    """(θ, φ), φ in [0, 2π), of (..., 3) vectors (healpy's ``vec2ang``)."""
    vectors = np.asarray(vectors).reshape(-1, 3)
    dnorm = np.sqrt(np.sum(np.square(vectors), axis=1))
    theta = np.arccos(vectors[:, 2] / dnorm)
    phi = np.arctan2(vectors[:, 1], vectors[:, 0])
    phi[phi < 0] += 2 * np.pi
    return theta, phi


def _xyf2loc(x, y, face):
    """healpix_cxx's ``xyf2loc``: z, φ, sin θ (NaN where not computed) at face coordinates in [0, 1]."""
    jr = _JRLL[face] - x - y
    north = jr < 1
    south = jr > 3
    nr = np.where(north, jr, np.where(south, 4 - jr, 1.0))
    tmp = nr * nr / 3.0
    z = np.where(north, 1 - tmp, np.where(south, tmp - 1, (2 - jr) * 2.0 / 3.0))
    polar = (north & (z > 0.99)) | (south & (z < -0.99))
    sth = np.where(polar, np.sqrt(np.where(polar, tmp * (2.0 - tmp), 0.0)), np.nan)
    t = _JPLL[face] * nr + x - y
    t = np.where(t < 0, t + 8, t)
    t = np.where(t >= 8, t - 8, t)
    phi = np.where(nr < 1e-15, 0.0, (0.5 * (0.5 * math.pi) * t) / np.where(nr < 1e-15, 1.0, nr))
    return z, phi, sth


def face_vec(x, y, face):
    """(..., 3) unit vectors at face coordinates x, y in [0, 1] of base faces ``face``: healpix_cxx's
    ``xyf2loc`` and ``locToVec``, as ``boundaries`` places its points."""
    return _loc2vec(*_xyf2loc(x, y, face))


def boundaries(nside, pix, step: int = 1):
    """Points along the boundary of RING pixels, healpy's ``boundaries``: (3, 4 step) for one
    pixel, (N, 3, 4 step) for an array; from the corner (x+1, y+1), the sides y+1, x, y, x+1."""
    scalar = np.ndim(pix) == 0
    x, y, face = pix2xyf(nside, np.atleast_1d(np.asarray(pix, np.int64)))
    dc = 0.5 / nside
    xc = (x + 0.5) / nside
    yc = (y + 0.5) / nside
    d = 1.0 / (step * nside)
    i = np.arange(step)[None, :] * d
    xc, yc, face = xc[:, None], yc[:, None], face[:, None]
    shape = (xc.size, step)
    xs = np.concatenate([xc + dc - i, np.broadcast_to(xc - dc, shape), xc - dc + i, np.broadcast_to(xc + dc, shape)],
                        axis=1)
    ys = np.concatenate([np.broadcast_to(yc + dc, shape), yc + dc - i, np.broadcast_to(yc - dc, shape), yc - dc + i],
                        axis=1)
    out = np.moveaxis(face_vec(xs, ys, np.broadcast_to(face, xs.shape)), -1, 1)  # (N, 3, 4 step)
    return out[0] if scalar else out


def gauss_beam(fwhm, lmax: int = 512, pol: bool = False):
    """Gaussian beam window b_ℓ (healpy's ``gauss_beam``; with ``pol`` the (lmax + 1, 4) T, E, B,
    TE columns)."""
    sigma = fwhm / np.sqrt(8.0 * np.log(2.0))
    ell = np.arange(lmax + 1)
    sigma2 = sigma ** 2
    g = np.exp(-0.5 * ell * (ell + 1) * sigma2)
    if not pol:
        return g
    pol_factor = np.exp([0.0, 2 * sigma2, 2 * sigma2, sigma2])
    return g[:, np.newaxis] * pol_factor
