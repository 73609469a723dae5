"""Numba kernel of :mod:`saddlestack._healpix`: healpix_cxx's ``pix2loc`` for RING pixels, per pixel.

The same operations in the same order as healpix_cxx (no fast-math: no contraction into fused
multiply-adds), so the angles and vectors are healpy's bit for bit (``tests/test_healpix.py``).
``pix2ang`` of 2M pixels at Nside 1024, 2 threads: 0.039 s, against 0.26 s for the same formulas as
numpy passes over masks and 0.06 s for healpy.
"""
import math

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _isqrt(n):
    r = np.int64(math.sqrt(np.float64(n) + 0.5))
    if r * r > n:
        r -= 1
    elif (r + 1) * (r + 1) <= n:
        r += 1
    return r


@njit(cache=True, inline="always")
def _loc(nside, npix, ncap, fact1, fact2, p):
    """z, φ, sin θ (−1 where healpix_cxx leaves it unset) of RING pixel p."""
    halfpi = 0.5 * math.pi
    if p < ncap:
        iring = (1 + _isqrt(1 + 2 * p)) >> 1
        iphi = (p + 1) - 2 * iring * (iring - 1)
        tmp = (iring * iring) * fact2
        z = 1.0 - tmp
        sth = math.sqrt(tmp * (2.0 - tmp)) if z > 0.99 else -1.0
        return z, (iphi - 0.5) * halfpi / iring, sth
    if p < npix - ncap:
        nl4 = 4 * nside
        ip = p - ncap
        tmp = ip // nl4
        iring = tmp + nside
        iphi = ip - nl4 * tmp + 1
        fodd = 1.0 if (iring + nside) & 1 else 0.5
        z = (2 * nside - iring) * fact1
        return z, (iphi - fodd) * math.pi * 0.75 * fact1, -1.0
    ip = npix - p
    iring = (1 + _isqrt(2 * ip - 1)) >> 1
    iphi = 4 * iring + 1 - (ip - 2 * iring * (iring - 1))
    tmp = (iring * iring) * fact2
    z = tmp - 1.0
    sth = math.sqrt(tmp * (2.0 - tmp)) if z < -0.99 else -1.0
    return z, (iphi - 0.5) * halfpi / iring, sth


@njit(cache=True, inline="always")
def _grid(nside):
    """healpix_cxx's npix, ncap, fact1, fact2 of ``nside``."""
    npix = 12 * nside * nside
    fact2 = 4.0 / npix
    return npix, 2 * nside * (nside - 1), (nside << 1) * fact2, fact2


@njit(parallel=True, cache=True)
def pix2ang_ring(nside, pix, theta, phi):
    """θ, φ of RING pixels ``pix`` (int64, any order) into ``theta``, ``phi``."""
    npix, ncap, fact1, fact2 = _grid(nside)
    for i in prange(pix.size):
        z, ph, sth = _loc(nside, npix, ncap, fact1, fact2, pix[i])
        theta[i] = math.atan2(sth, z) if sth >= 0.0 else math.acos(z)
        phi[i] = ph


@njit(parallel=True, cache=True)
def pix2vec_ring(nside, pix, out):
    """Unit vectors (healpix_cxx's ``locToVec``) of RING pixels ``pix`` into ``out`` (n, 3)."""
    npix, ncap, fact1, fact2 = _grid(nside)
    for i in prange(pix.size):
        z, ph, sth = _loc(nside, npix, ncap, fact1, fact2, pix[i])
        if sth < 0.0:
            sth = math.sqrt((1.0 - z) * (1.0 + z))
        out[i, 0] = sth * math.cos(ph)
        out[i, 1] = sth * math.sin(ph)
        out[i, 2] = z
