"""Numba kernel of the simulated coefficients (:mod:`saddlestack.sims`); sees only clean arrays."""
from __future__ import annotations

from numba import njit, prange


@njit(cache=True, parallel=True)
def correlated_alm(chol, z0, z1, z2, bt, bp, out):
    """``out`` (3, nalm): the T, E, B coefficients b_ℓ L_ℓ z of unit Gaussian ``z0, z1, z2``
    (healpy order, m-major), with ``chol`` (6, lmax + 1) the rows L00, L10, L11, L20, L21, L22
    of each ℓ's lower Cholesky factor and ``bt``, ``bp`` the temperature and polarisation
    windows. The products run in numpy's order ((L z) b), so the result is numpy's bit for bit."""
    lmax = chol.shape[1] - 1
    for m in prange(lmax + 1):
        base = m * (2 * lmax + 1 - m) // 2
        for ell in range(m, lmax + 1):
            i = base + ell
            a, b, c = z0[i], z1[i], z2[i]
            out[0, i] = chol[0, ell] * a * bt[ell]
            out[1, i] = (chol[1, ell] * a + chol[2, ell] * b) * bp[ell]
            out[2, i] = (chol[3, ell] * a + chol[4, ell] * b + chol[5, ell] * c) * bp[ell]
