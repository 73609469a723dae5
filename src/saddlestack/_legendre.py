"""Spin-0 syntheses on the HEALPix RING grid through ducc0's Legendre transforms, block by
block of mirrored ring pairs.

``ducc0.sht.alm2leg`` (the costly part of a synthesis) shares the recursion of the rings at θ
and π − θ, so each block holds both halves of a band of rings; ``ducc0.sht.leg2map`` then
makes the ring FFTs. The grid derivatives (:mod:`saddlestack.hessian`) and the spin-0
synthesis of :func:`saddlestack.sims.synthesize` both take f from :func:`value_rows`, the
same calls on the same blocks, so a simulated T map and the value row of its derivatives
are the same numbers bit for bit, and a pipeline may take one for the other.
"""
from __future__ import annotations

from typing import Iterator, NamedTuple

import numpy as np

#: Mirrored ring pairs per block (the derivative route's arrays stay ~50 MB at Nside 2048).
RING_BLOCK = 256


class Block(NamedTuple):
    """One block of rings (a north band and its mirror): their θ, their ``leg2map`` geometry,
    and the two bands as (first ring, last ring)."""

    theta: np.ndarray
    geom: dict
    bands: tuple


def ring_info(nside: int) -> dict:
    """ducc0's ``sht_info`` of the RING grid (theta, phi0, nphi, ringstart)."""
    import ducc0

    return ducc0.healpix.Healpix_Base(nside, "RING").sht_info()


def ring_blocks(info: dict, nthreads: int) -> Iterator[Block]:
    """The blocks of :data:`RING_BLOCK` mirrored ring pairs covering every ring once (the
    equator ring, when the number of rings is odd, in the last block's north band)."""
    theta = info["theta"]
    nring = theta.size
    north = (nring + 1) // 2
    for b0 in range(0, north, RING_BLOCK):
        b1 = min(b0 + RING_BLOCK, north)
        rings = np.unique(np.concatenate([np.arange(b0, b1), nring - 1 - np.arange(b0, b1)]))
        geom = dict(nphi=info["nphi"][rings], phi0=info["phi0"][rings], ringstart=info["ringstart"][rings],
                    nthreads=nthreads)
        yield Block(theta=theta[rings], geom=geom,
                    bands=((b0, b1 - 1), (max(nring - b1, b1), nring - 1 - b0)))


def leg_buffer(info: dict, lmax: int, ncomp: int = 1) -> np.ndarray:
    """Legendre coefficients of the largest block, complex (ncomp, rings, lmax + 1): one buffer
    for every block (fresh ones would cost a page fault per 4 kB each time)."""
    north = (info["theta"].size + 1) // 2
    return np.empty((ncomp, 2 * min(RING_BLOCK, north), lmax + 1), np.complex128)


def value_rows(alm: np.ndarray, lmax: int, block: Block, nthreads: int, leg: np.ndarray, out: np.ndarray):
    """F_m(θ) of the spin-0 coefficients ``alm`` on the block's rings (into ``leg``, returned)
    and f on their pixels (into ``out``, shape (1, npix))."""
    import ducc0

    f = leg[:, :block.theta.size]
    ducc0.sht.alm2leg(alm=alm[None], lmax=lmax, theta=block.theta, spin=0, nthreads=nthreads, leg=f)
    ducc0.sht.leg2map(leg=f, map=out, **block.geom)
    return f


def synthesize_scalar(alm: np.ndarray, lmax: int, nside: int, nthreads: int, out: np.ndarray | None = None) -> np.ndarray:
    """The spin-0 synthesis of ``alm`` (healpy ordering) on the RING grid, shape (npix,)."""
    info = ring_info(nside)
    out = np.empty((1, 12 * nside * nside)) if out is None else out.reshape(1, -1)
    leg = leg_buffer(info, lmax)
    for block in ring_blocks(info, nthreads):
        value_rows(alm, lmax, block, nthreads, leg, out)
    return out[0]
