"""Every sign, frame and centre rule of saddlestack, each defined once.

Everything else imports from here; ``docs/conventions.md`` lists each one with the test
that pins it.

* Polarisation convention of every array inside the package: HEALPix/COSMO (Planck,
  healpy). Files in the IAU convention are converted on reading by flipping U.
* Radial Stokes parameters about a patch centre at azimuth ψ (from the patch x-axis
  towards y): Q_r + iU_r = sign · (Q + iU) e^{−2iψ}. ``RADIAL_SIGN = +1`` makes Q_r > 0
  radial (the paper's, Kamionkowski et al. 1997); −1 is WMAP 2011's tangential-positive.
* Centre of a patch: samples closer than ``CENTRE_EPS`` radians to the centre have no
  defined ψ and add Q_r = U_r = 0 (theory profiles use the same rule).
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["POLARIZATION_CONVENTION", "POLARIZATION_CONVENTIONS", "RADIAL_SIGN", "CENTRE_EPS",
           "check_radial_sign", "radial_rotation", "radial_stokes"]

#: Polarisation convention of every Sky: HEALPix/COSMO. IAU differs by the sign of U.
POLARIZATION_CONVENTION = "COSMO"
#: Values of the FITS ``POLCCONV`` keyword that saddlestack understands.
POLARIZATION_CONVENTIONS = ("COSMO", "IAU")

#: +1: Q_r > 0 for radial polarisation (the paper's); −1: tangential-positive (WMAP 2011).
RADIAL_SIGN = +1

#: Radius (radians) below which a sample counts as the patch centre: Q_r = U_r = 0 there.
CENTRE_EPS = 1e-9


def check_radial_sign(sign) -> int:
    """``sign`` as the int +1 or −1; InputError otherwise."""
    if sign not in (1, -1) or isinstance(sign, bool):
        raise InputError(f"radial_sign must be +1 or -1, got {sign!r}")
    return int(sign)


def radial_rotation(q, u, cos2psi, sin2psi, sign):
    """Q_r, U_r from Q, U and (cos 2ψ, sin 2ψ): the one formula of the radial sign.

    Plain arithmetic, so the numba stacking kernel compiles this very function
    (``numba.njit(radial_rotation)``) and numpy callers use it on arrays.
    Q_r + iU_r = sign · (Q + iU)(cos 2ψ − i sin 2ψ).
    """
    qr = sign * (q * cos2psi + u * sin2psi)
    ur = sign * (u * cos2psi - q * sin2psi)
    return qr, ur


def radial_stokes(q, u, psi, sign: int = RADIAL_SIGN):
    """Radial Stokes parameters (µK) from patch-frame Q, U (µK) at azimuth ψ (radians).

    Q_r + iU_r = sign · (Q + iU) e^{−2iψ}; with ``sign = +1`` (:data:`RADIAL_SIGN`) Q_r > 0
    is radial and Q_r < 0 tangential polarisation about the patch centre, U_r the same
    pattern rotated by 45°. ``sign = −1`` is the tangential-positive convention.

    Parameters
    ----------
    q, u : array_like
        Stokes parameters in the patch frame (COSMO), µK.
    psi : array_like
        Azimuth from the patch x-axis towards its y-axis, radians.
    sign : {+1, −1}

    Returns
    -------
    qr, ur : ndarray
    """
    sign = check_radial_sign(sign)
    psi = np.asarray(psi, dtype=float)
    return radial_rotation(np.asarray(q, dtype=float), np.asarray(u, dtype=float),
                           np.cos(2 * psi), np.sin(2 * psi), sign)
