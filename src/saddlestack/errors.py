"""Exceptions and the input checks shared by every module.

Every problem with user input raises :class:`InputError` (a ``ValueError``) whose
message names the offending parameter or file, so that callers can catch either.
"""
from __future__ import annotations

import math

import numpy as np

from . import _healpix as hpx

__all__ = ["InputError", "PerformanceWarning", "check_nside", "check_fwhm", "check_nonnegative", "check_choice", "bad_pixels",
           "check_finite_maps", "lmax_of_alm", "nside_from_npix"]


class InputError(ValueError):
    """Bad input to a saddlestack function: the message names the problem."""


class PerformanceWarning(UserWarning):
    """Valid settings that make a step much slower than it need be; the message says why
    and what avoids it. Silence it with ``warnings.simplefilter("ignore", PerformanceWarning)``."""


def check_nside(nside, name: str = "nside") -> int:
    """Return ``nside`` as an int, or raise if it is not a positive power of two."""
    try:
        value = int(nside)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be an integer power of two, got {nside!r}") from None
    if value != nside or value < 1 or value & (value - 1):
        raise InputError(f"{name} must be a positive power of two (HEALPix), got {nside!r}")
    if value > 8192:
        raise InputError(f"{name}={value} is beyond what saddlestack supports (<= 8192)")
    return value


def nside_from_npix(npix: int, what: str = "map") -> int:
    """Nside of a HEALPix map with ``npix`` pixels; raise if ``npix`` is not 12 nside^2."""
    nside = int(hpx.npix2nside(int(npix))) if hpx.isnpixok(int(npix)) else 0
    if nside < 1 or nside & (nside - 1):
        raise InputError(
            f"{what} has {npix} pixels, which is not 12*nside^2 for a power-of-two nside"
        )
    return nside


def lmax_of_alm(nalm: int, what: str = "alm") -> int:
    """Band limit of a healpy alm array of length ``nalm`` (mmax = lmax); raise if it is not one."""
    lmax = int(hpx.alm_getlmax(int(nalm)))
    if lmax < 0:
        raise InputError(f"{what} length {nalm} is not (lmax+1)(lmax+2)/2")
    return lmax


def check_fwhm(fwhm, name: str = "fwhm", *, allow_zero: bool = True) -> float:
    """Return a beam FWHM in radians as float; reject negative, non-finite or absurd values."""
    try:
        value = float(fwhm)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number in radians, got {fwhm!r}") from None
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise InputError(f"{name} must be a finite non-negative angle in radians, got {fwhm!r}")
    if value > math.radians(20.0):
        raise InputError(
            f"{name}={math.degrees(value):.3g} deg is absurd for a CMB beam (radians expected; "
            "did you pass arcmin or degrees?)"
        )
    return value


def check_nonnegative(value, name: str) -> float:
    """Return ``value`` as float, or raise if it is negative or not finite."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out) or out < 0:
        raise InputError(f"{name} must be finite and >= 0, got {value!r}")
    return out


def check_choice(value, choices, name: str):
    """Return ``value`` if it is one of ``choices``, else raise naming the valid options."""
    if value not in choices:
        raise InputError(f"unknown {name} {value!r}; expected one of {', '.join(map(repr, choices))}")
    return value


def bad_pixels(maps) -> np.ndarray:
    """True where ``maps`` is UNSEEN or not finite; same shape as ``maps``.

    UNSEEN as ``healpy.mask_bad`` defines it (|m − UNSEEN| <= 1e-5 |UNSEEN|), by two
    comparisons instead of its subtraction and absolute value (0.6 s -> 0.1 s on 3 maps at
    Nside 1024).
    """
    maps = np.asarray(maps)
    tol = abs(hpx.UNSEEN) * 1e-5
    return ((maps >= hpx.UNSEEN - tol) & (maps <= hpx.UNSEEN + tol)) | ~np.isfinite(maps)


def check_finite_maps(maps: np.ndarray, mask=None, what: str = "map") -> None:
    """Raise if ``maps`` holds UNSEEN or NaN pixels outside ``mask`` (True = usable).

    Spherical-harmonic transforms need a value in every pixel; masked pixels are
    allowed to be bad because callers fill them before transforming.
    """
    bad = bad_pixels(maps)
    if maps.ndim > 1:
        bad = bad.any(axis=0)
    if mask is not None:
        bad &= mask
    nbad = int(bad.sum())
    if nbad:
        where = "unmasked " if mask is not None else ""
        raise InputError(
            f"{what} has {nbad} {where}UNSEEN/NaN pixels; the harmonic transform needs a full sky. "
            "Pass a mask (True = usable) that excludes them."
        )
