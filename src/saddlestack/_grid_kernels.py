"""Numba kernels of the grid detection (:mod:`saddlestack.critical`); they see only clean arrays."""
from __future__ import annotations

from numba import njit, prange


@njit(cache=True, parallel=True)
def ring_minima(v, start, nphi, out):
    """``out[p]``: v[p] is below both its neighbours on its own RING ring (the pixels p ∓ 1,
    wrapping at the ring's ends): the prefilter of the full 8-neighbour test."""
    for r in prange(start.size):
        s = start[r]
        n = nphi[r]
        for j in range(n):
            p = s + j
            west = s + n - 1 if j == 0 else p - 1
            east = s if j == n - 1 else p + 1
            out[p] = v[p] < v[west] and v[p] < v[east]


@njit(cache=True, parallel=True)
def below_neighbours(v, pix, nb, out):
    """``out[k]``: v[pix[k]] is strictly below v at every neighbour ``nb[k]`` (−1: none)."""
    for k in prange(pix.size):
        vp = v[pix[k]]
        ok = True
        for m in range(nb.shape[1]):
            q = nb[k, m]
            if q >= 0 and not vp < v[q]:
                ok = False
        out[k] = ok
