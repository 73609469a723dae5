"""Numba kernel of the Legendre route to the grid derivatives (:mod:`saddlestack.hessian`)."""
from __future__ import annotations

from numba import njit, prange


@njit(parallel=True, cache=True)
def derivative_rows(f, d, sin_theta, cos_theta, rows):
    """The four ring transforms of ∇f and (H_φφ, H_θφ), times sin²θ, from the Legendre
    coefficients F_m(θ) of f and G_m(θ) of sin θ ∂_θ f (complex (nring, mmax + 1)):

    rows[0] = G sin θ, rows[1] = i m F sin θ, rows[2] = −m² F + G cos θ,
    rows[3] = i m (G − F cos θ), written into the first nring rings of ``rows``
    (4, >= nring, mmax + 1) in one pass.
    """
    nring, nm = f.shape
    for r in prange(nring):
        st = sin_theta[r]
        ct = cos_theta[r]
        for m in range(nm):
            fm = f[r, m]
            gm = d[r, m]
            rows[0, r, m] = gm * st
            rows[1, r, m] = 1j * m * st * fm
            rows[2, r, m] = -(m * m) * fm + ct * gm
            rows[3, r, m] = 1j * m * (gm - ct * fm)
