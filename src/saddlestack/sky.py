"""The :class:`Sky` container: T, Q, U maps in µK on a HEALPix RING grid, with provenance."""
from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from importlib import metadata
from typing import Any

import numpy as np

from . import _healpix as hpx
from .conventions import POLARIZATION_CONVENTION
from .errors import InputError, nside_from_npix

__all__ = ["Sky", "POLARIZATION_CONVENTION", "sky_fingerprint", "package_version"]


@dataclass(frozen=True, eq=False)
class Sky:
    """A CMB sky: T, Q, U maps in µK, HEALPix RING ordering, COSMO polarisation convention.

    Parameters
    ----------
    maps : ndarray, shape (3, npix)
        T, Q, U in µK (float64).
    fwhm : float
        Total Gaussian beam FWHM of the maps, radians (0 for none).
    mask : ndarray of bool, shape (npix,), optional
        True where the pixel is usable. None means the full sky is usable.
    alm : ndarray of complex, shape (3, nalm), optional
        T, E, B harmonic coefficients of ``maps`` (healpy ordering, mmax = lmax,
        beam included) when the maps are exactly band-limited, else None.
    meta : dict
        Provenance: seed, mode, alpha, pol_noise, source file, package version...

    A Sky is immutable: its arrays are read-only by contract (checks of them, such as the
    UNSEEN/NaN scan behind :meth:`usable`, are made once and remembered).
    """

    maps: np.ndarray
    fwhm: float = 0.0
    mask: np.ndarray | None = None
    alm: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        # C order (rows T, Q, U): the layout the kernels read a row at a time, and one compiled
        # signature for them (a NESTED file reordered to RING arrives in Fortran order)
        maps = np.ascontiguousarray(self.maps, dtype=np.float64)
        if maps.ndim != 2 or maps.shape[0] != 3:
            raise InputError(f"Sky maps must have shape (3, npix) for T, Q, U; got {maps.shape}")
        nside_from_npix(maps.shape[1], "Sky maps")
        object.__setattr__(self, "maps", maps)
        if self.mask is not None:
            mask = np.asarray(self.mask)
            if mask.shape != (maps.shape[1],):
                other = f" (nside {hpx.npix2nside(mask.size)})" if hpx.isnpixok(mask.size) else ""
                raise InputError(
                    f"mask has {mask.size} pixels{other} but the maps have {maps.shape[1]} "
                    f"(nside {self.nside}); regrade the mask first"
                )
            if mask.dtype != bool:
                if not np.all(np.isfinite(mask)):
                    raise InputError("mask holds NaN values; expected booleans or 0/1")
                mask = mask > 0.5
            object.__setattr__(self, "mask", mask)
        if self.alm is not None:
            alm = np.asarray(self.alm, dtype=np.complex128)
            if alm.ndim != 2 or alm.shape[0] != 3:
                raise InputError(f"Sky alm must have shape (3, nalm) for T, E, B; got {alm.shape}")
            lmax = hpx.alm_getlmax(alm.shape[1])
            if lmax < 0:
                raise InputError(f"Sky alm length {alm.shape[1]} is not a valid healpy alm size")
            object.__setattr__(self, "alm", alm)
        object.__setattr__(self, "meta", dict(self.meta))

    # -- derived quantities -------------------------------------------------
    @property
    def nside(self) -> int:
        """HEALPix Nside of the maps."""
        return nside_from_npix(self.maps.shape[1])

    @property
    def npix(self) -> int:
        return self.maps.shape[1]

    @property
    def lmax(self) -> int | None:
        """Band limit of ``alm`` (None when the harmonic coefficients are not known)."""
        return None if self.alm is None else hpx.alm_getlmax(self.alm.shape[1])

    @functools.cached_property
    def has_polarization(self) -> bool:
        """True when the sky carries polarisation: non-zero E/B a_lm or Q/U maps.

        ``meta["has_pol"] = False`` (a temperature-only file) overrides both.
        """
        if self.meta.get("has_pol") is False:
            return False
        if self.alm is not None and np.any(self.alm[1:] != 0):
            return True
        return bool(np.any(self.maps[1:] != 0))

    @property
    def T(self) -> np.ndarray:
        return self.maps[0]

    @property
    def Q(self) -> np.ndarray:
        return self.maps[1]

    @property
    def U(self) -> np.ndarray:
        return self.maps[2]

    def with_mask(self, mask) -> "Sky":
        """A copy of this sky with ``mask`` (True = usable) attached."""
        return replace(self, mask=mask)

    def usable(self, mask=None) -> np.ndarray | None:
        """Usable pixels: the sky's mask AND ``mask`` (bool, or weights > 0.5), None if all.

        Raises InputError for a mask of another size, or UNSEEN/NaN in a usable pixel.
        """
        from .errors import check_finite_maps

        usable = self.mask
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.npix,):
                other = f" (nside {hpx.npix2nside(mask.size)})" if hpx.isnpixok(mask.size) else ""
                raise InputError(f"mask has {mask.size} pixels{other}, the sky {self.npix} (nside {self.nside})")
            mask = mask if mask.dtype == bool else mask > 0.5
            usable = mask if usable is None else usable & mask
        if usable is not None and usable.all():
            usable = None
        if not self._all_finite:
            check_finite_maps(self.maps, usable, "sky")
        return usable

    @functools.cached_property
    def _all_finite(self) -> bool:
        # one scan of the maps per Sky (its arrays are read-only by contract): stacking a
        # catalogue region by region asks for usable() hundreds of times
        from .errors import bad_pixels

        return not bool(bad_pixels(self.maps).any())

    def __repr__(self) -> str:
        masked = "none" if self.mask is None else f"{self.mask.mean():.1%} usable"
        return (
            f"Sky(nside={self.nside}, fwhm={np.degrees(self.fwhm) * 60:.2f} arcmin, "
            f"lmax={self.lmax}, mask={masked}, meta={self.meta!r})"
        )


def sky_fingerprint(sky: Sky) -> str:
    """A short hash identifying a sky's maps (used to match catalogues and stacks to skies)."""
    import hashlib

    step = max(sky.npix // 4096, 1)
    h = hashlib.sha1(np.ascontiguousarray(sky.maps[:, ::step]).tobytes())
    h.update(str(sky.nside).encode())
    return h.hexdigest()[:16]


def package_version() -> str:
    """The installed saddlestack version ("unknown" when run from an uninstalled tree)."""
    try:
        return metadata.version("saddlestack")
    except metadata.PackageNotFoundError:
        return "unknown"
