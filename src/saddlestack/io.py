"""HEALPix FITS input/output in µK: :class:`~saddlestack.sky.Sky` files and Planck PR3 CMB maps.

* :func:`write_sky` / :func:`read_sky` store a :class:`Sky` exactly (maps, beam, mask, alm,
  meta) in a file that ``healpy.read_map(path, field=(0, 1, 2))`` also reads.
* :func:`read_planck` reads Planck PR3 component-separated IQU maps (SMICA, Commander, NILC,
  SEVEM; full/hm1/hm2), or any plain healpy map file, converting to RING and µK and
  optionally re-smoothing to a larger Gaussian beam in harmonic space.
* :func:`read_planck_halfdiff` forms the half-mission half-difference noise estimate.

Layout written by :func:`write_sky` (all values µK, RING, COSMO):

HDU1 ``SKYMAP`` (BINTABLE, one pixel per row)
    columns ``I_STOKES``, ``Q_STOKES``, ``U_STOKES`` (float64, TUNIT ``uK_CMB``) and, when the
    sky has a mask, ``MASK`` (uint8, 1 = usable). Header: ``PIXTYPE``, ``ORDERING``, ``NSIDE``,
    ``INDXSCHM``, ``FIRSTPIX``, ``LASTPIX``, ``OBJECT``, ``POLCCONV``, ``POLAR``, ``BAD_DATA``,
    ``FWHM`` (degrees), ``SS_FWHMR`` (the FWHM in radians as an exact decimal string),
    ``SS_VERS`` (package version), ``SS_META`` (``sky.meta`` as JSON, in CONTINUE cards),
    ``COORDSYS`` when ``meta['coordsys']`` is a string.
HDU2 ``ALM_TEB`` (BINTABLE, only when ``sky.alm`` is set)
    columns ``INDEX`` (int64, l*l + l + m + 1 as in ``healpy.write_alm``), ``T_REAL``,
    ``T_IMAG``, ``E_REAL``, ``E_IMAG``, ``B_REAL``, ``B_IMAG`` (float64, µK); header ``LMAX``,
    ``MMAX``. ``healpy.read_alm(path, hdu=2)`` returns the T coefficients.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import warnings
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import healpy as hp
import numpy as np
from astropy.io import fits

from ._atomic import atomic_path
from .errors import InputError, check_finite_maps, check_fwhm, check_nside, nside_from_npix
from .conventions import POLARIZATION_CONVENTION
from .sky import Sky

__all__ = ["write_sky", "read_sky", "read_planck", "read_planck_halfdiff", "read_mask", "PLANCK_NATIVE_FWHM"]

log = logging.getLogger(__name__)

#: Beam FWHM of the Planck PR3 component-separated CMB maps, radians (5 arcmin).
PLANCK_NATIVE_FWHM = math.radians(5.0 / 60.0)

_ARCMIN = math.radians(1.0 / 60.0)
# Accepted spellings of each Stokes column (upper case), first one preferred.
_COLUMNS = {
    "I_STOKES": ("I_STOKES", "TEMPERATURE", "I", "T"),
    "Q_STOKES": ("Q_STOKES", "Q_POLARISATION", "Q_POLARIZATION", "Q"),
    "U_STOKES": ("U_STOKES", "U_POLARISATION", "U_POLARIZATION", "U"),
}
# Multiplicative factor to µK for each accepted unit (normalised: lower case, no spaces).
_UNITS = {"k_cmb": 1e6, "kcmb": 1e6, "k": 1e6, "mk_cmb": 1e3, "mkcmb": 1e3, "mk": 1e3}
_UNITS.update({f"{u}{s}": 1.0 for u in ("uk", "µk", "μk", "muk") for s in ("_cmb", "cmb", "")})
_CORRUPT = ("truncated", "corrupt", "multiple of 2880")
_ALM_PARTS = ("T_REAL", "T_IMAG", "E_REAL", "E_IMAG", "B_REAL", "B_IMAG")


# -- public layer -------------------------------------------------------------------------
def write_sky(sky: Sky, path, *, overwrite: bool = True) -> None:
    """Write a µK :class:`Sky` to a HEALPix FITS file, atomically (layout in the module docstring).

    Parameters
    ----------
    sky : Sky
        The sky to store; ``sky.meta`` must be JSON-serialisable (numpy scalars and arrays
        are stored as numbers and lists, paths as strings).
    path : str or os.PathLike
        Output file; its directory is created if needed.
    overwrite : bool
        If False and ``path`` exists, raise :class:`InputError` instead of replacing it.
    """
    if not isinstance(sky, Sky):
        raise InputError(f"write_sky expects a Sky, got {type(sky).__name__}")
    path = Path(path)
    if path.is_dir():
        raise InputError(f"output path {path} is a directory")
    if path.exists() and not overwrite:
        raise InputError(f"output file {path} already exists; pass overwrite=True to replace it")
    hdus = [fits.PrimaryHDU(), _sky_hdu(sky)]
    if sky.alm is not None:
        hdus.append(_alm_hdu(sky.alm))
    with atomic_path(path) as tmp:
        fits.HDUList(hdus).writeto(tmp)
    log.info("wrote %s (nside %d, alm %s)", path, sky.nside, sky.lmax)


def read_sky(path) -> Sky:
    """Read a µK :class:`Sky` written by :func:`write_sky`, or any healpy-written T,Q,U file.

    Maps, alm, mask, beam and meta come back exactly as written. A foreign file (no
    saddlestack keys) gets ``fwhm`` from its ``FWHM`` card (degrees) or 0, no alm, and
    ``meta = {'source': path}``; NESTED files are reordered and K/mK units converted.
    """
    path = Path(path)
    with _open_fits(path, "sky file") as hdul:
        hdr, cols = _table(hdul, 1, path)
        nside = _nside(hdr, cols, path)
        nest = _ordering(hdr, None, path, hint="read it with read_planck(path, nest=...)")
        npix = 12 * nside * nside
        maps = np.stack([_stokes_column(hdul[1], _find_column(cols, key, path), path, npix, unit=None,
                                        mark_bad=False)[0] for key in _COLUMNS])
        mask_name = next((n for n in cols.names if n.upper() == "MASK"), None)
        mask = _read_column(hdul[1], mask_name, path, npix) > 0.5 if mask_name else None
        alm = _read_alm(hdul, path) if "ALM_TEB" in hdul else None
    maps = _to_ring(maps, nside, nest)
    if mask is not None:
        mask = _to_ring(mask, nside, nest)
    if "SS_FWHMR" in hdr:
        fwhm = float(hdr["SS_FWHMR"])
    else:
        fwhm = math.radians(float(hdr.get("FWHM", 0.0)))
    if "SS_META" in hdr:
        try:
            meta = json.loads(hdr["SS_META"])
        except ValueError as exc:
            raise InputError(f"{path}: SS_META header is not valid JSON ({exc})") from None
    else:
        meta = {"source": str(path)}
    return Sky(maps=maps, fwhm=fwhm, mask=mask, alm=alm, meta=meta)


@dataclass(frozen=True)
class SkyFileInfo:
    """What the header of a sky file says, read without touching its data."""

    path: str
    nside: int
    nested: bool
    has_pol: bool
    has_alm: bool
    lmax: int | None


def inspect_sky_file(path) -> SkyFileInfo:
    """Check that ``path`` is a sky :func:`read_sky` can read, from its headers only.

    Raises InputError naming the problem (missing file, not FITS, no T/Q/U column, a table
    whose size is not 12·nside², an unknown ORDERING) before any map is loaded.
    """
    path = Path(path)
    with _open_fits(path, "sky file") as hdul:
        hdr, cols = _table(hdul, 1, path)
        nside = _nside(hdr, cols, path)
        nest = _ordering(hdr, None, path, hint="read it with read_planck(path, nest=...)")
        for key in _COLUMNS:
            _find_column(cols, key, path)
        has_alm = "ALM_TEB" in hdul
        lmax = int(hdul["ALM_TEB"].header["LMAX"]) if has_alm and "LMAX" in hdul["ALM_TEB"].header else None
        meta = {}
        if "SS_META" in hdr:
            try:
                meta = json.loads(hdr["SS_META"])
            except ValueError:
                meta = {}
    return SkyFileInfo(path=str(path), nside=nside, nested=nest, has_pol=meta.get("has_pol") is not False,
                       has_alm=has_alm, lmax=lmax)


def read_planck(path, *, fwhm: float | None = None, field_mask: bool = True, nest: bool | None = None,
                mask=None, lmax: int | None = None, native_fwhm: float = PLANCK_NATIVE_FWHM,
                unit: str | None = None) -> Sky:
    """Read a Planck PR3 IQU CMB map (or a plain healpy map file) as a µK RING :class:`Sky`.

    Parameters
    ----------
    path : str or os.PathLike
        FITS file with columns ``I_STOKES`` and optionally ``Q_STOKES``, ``U_STOKES``
        (healpy's ``TEMPERATURE``, ``Q_POLARISATION``, ``U_POLARISATION`` also accepted),
        ``TMASK``, ``PMASK``; other columns (``*_INP``) are ignored. Without Q and U the
        polarisation is set to 0 and ``meta['has_pol']`` is False.
    fwhm : float, optional
        Total target Gaussian beam FWHM, radians, >= ``native_fwhm``. When given the maps
        are re-smoothed in harmonic space (T by b_target/b_native, E and B with the spin-2
        beams) and the alm are kept in ``Sky.alm``. None returns the maps as stored.
    field_mask : bool
        Use ``(TMASK > 0.5) & (PMASK > 0.5)`` from the file as the mask (when present).
    nest : bool, optional
        Pixel ordering of the file; None reads the header ``ORDERING`` (which must then
        exist). A value contradicting the header raises.
    mask : str, os.PathLike or array of bool, optional
        Extra mask, True = usable: a HEALPix FITS file (first column, ordering from its
        header) or a RING array of the same Nside. Combined with the field mask by AND.
    lmax : int, optional
        Band limit of the re-smoothing (default 3*nside - 1); only with ``fwhm``.
    native_fwhm : float
        Beam FWHM of the file, radians (5 arcmin for Planck PR3 CMB maps).
    unit : str, optional
        Unit of the Stokes columns when their TUNIT is missing (K_CMB, mK_CMB, uK_CMB);
        without either, µK is assumed and a warning logged.

    Returns
    -------
    Sky
        Maps in µK, RING; ``fwhm`` is the target (or native) beam; bad (UNSEEN/NaN) pixels,
        which must all be masked, are set to 0.
    """
    opts = _check_planck_options(fwhm, lmax, native_fwhm, nest, field_mask)
    raw = _load_map_file(Path(path), nest=nest, field_mask=field_mask, unit=unit)
    return _finish(raw, mask=mask, **opts)


def read_planck_halfdiff(hm1, hm2, *, fwhm: float | None = None, field_mask: bool = True,
                         nest: bool | None = None, mask=None, lmax: int | None = None,
                         native_fwhm: float = PLANCK_NATIVE_FWHM, unit: str | None = None) -> Sky:
    """Half-mission half-difference (hm1 - hm2)/2 in µK: a signal-free noise estimate.

    ``hm1`` and ``hm2`` are Planck PR3 files of the same Nside (e.g. ``..._hm1.fits`` and
    ``..._hm2.fits``); ``fwhm`` and the other keywords are those of :func:`read_planck`
    and apply to both (the masks of the two files are combined by AND).
    """
    opts = _check_planck_options(fwhm, lmax, native_fwhm, nest, field_mask)
    a, b = (_load_map_file(Path(p), nest=nest, field_mask=field_mask, unit=unit) for p in (hm1, hm2))
    if a.meta["nside"] != b.meta["nside"]:
        raise InputError(f"half-mission files differ in Nside: {hm1} has {a.meta['nside']}, "
                         f"{hm2} has {b.meta['nside']}")
    if a.meta["source"] == b.meta["source"]:
        log.warning("read_planck_halfdiff: hm1 and hm2 are the same file %s; the result is zero", hm1)
    meta = dict(a.meta, source=[a.meta["source"], b.meta["source"]],
                product=[a.meta["product"], b.meta["product"]],
                has_pol=a.meta["has_pol"] and b.meta["has_pol"],
                halfdiff="(hm1 - hm2)/2: half-mission half-difference noise estimate (signal cancels)")
    masks = [m for m in (a.field_mask, b.field_mask) if m is not None]
    fm = np.logical_and.reduce(masks) if masks else None
    raw = _Raw((a.maps - b.maps) / 2, fm, meta)
    return _finish(raw, mask=mask, **opts)


# -- options, masks and smoothing ------------------------------------------------------------
@dataclass
class _Raw:
    """Maps in µK RING (NaN marks bad pixels), the file's field mask and provenance."""

    maps: np.ndarray
    field_mask: np.ndarray | None
    meta: dict


def _check_planck_options(fwhm, lmax, native_fwhm, nest, field_mask) -> dict:
    """Validate the keywords shared by the Planck readers; return those :func:`_finish` takes."""
    if nest is not None and not isinstance(nest, (bool, np.bool_)):
        raise InputError(f"nest must be True, False or None, got {nest!r}")
    if not isinstance(field_mask, (bool, np.bool_)):
        raise InputError(f"field_mask must be True or False, got {field_mask!r}")
    native = check_fwhm(native_fwhm, "native_fwhm")
    if fwhm is not None:
        fwhm = check_fwhm(fwhm, "fwhm")
        if fwhm < native * (1 - 1e-12):
            raise InputError(f"fwhm={fwhm / _ARCMIN:.4g} arcmin is smaller than the native "
                             f"{native / _ARCMIN:.1f} arcmin beam; maps cannot be deconvolved")
    if lmax is not None:
        if fwhm is None:
            raise InputError("lmax only applies when re-smoothing; pass fwhm= too "
                             "(fwhm=native_fwhm band-limits the maps without changing the beam)")
        if isinstance(lmax, bool) or not isinstance(lmax, (int, np.integer)) or lmax < 1:
            raise InputError(f"lmax must be a positive integer, got {lmax!r}")
        lmax = int(lmax)
    return {"fwhm": fwhm, "lmax": lmax, "native": native}


def _finish(raw: _Raw, *, mask, fwhm, lmax, native) -> Sky:
    """Apply masks, check bad pixels, re-smooth if asked, and build the Sky."""
    nside = raw.meta["nside"]
    meta = dict(raw.meta, native_fwhm_arcmin=native / _ARCMIN, masks=list(raw.meta["masks"]))
    usable = raw.field_mask
    if mask is not None:
        user, label = _user_mask(mask, nside)
        usable = user if usable is None else usable & user
        meta["masks"].append(label)
    maps = raw.maps
    bad = np.isnan(maps).any(axis=0)
    if bad.any():
        src = meta["source"]
        what = src if isinstance(src, str) else " minus ".join(src)
        check_finite_maps(maps, usable, what=what)  # raises unless every bad pixel is masked
        maps = np.where(bad, 0.0, maps)
    meta["n_bad_pixels_filled"] = int(bad.sum())
    alm = None
    if fwhm is not None:
        lmax = 3 * nside - 1 if lmax is None else lmax
        maps, alm, method = _resmooth(maps, fwhm, native, lmax)
        meta.update(lmax=lmax, map2alm=method)
    meta.update(fwhm_arcmin=(native if fwhm is None else fwhm) / _ARCMIN, smoothed=fwhm is not None)
    return Sky(maps=maps, fwhm=native if fwhm is None else fwhm, mask=usable, alm=alm, meta=meta)


def read_mask(mask, nside: int) -> np.ndarray:
    """A RING boolean mask (True = usable) of ``nside`` from a HEALPix FITS file or an array.

    The file's ORDERING is honoured (NESTED masks are converted); UNSEEN/NaN count as masked.
    A mask of another Nside raises :class:`InputError`.
    """
    return _user_mask(mask, check_nside(nside))[0]


def _user_mask(mask, nside):
    """RING bool mask (True = usable) from a FITS path or an array, and a label for meta."""
    if isinstance(mask, (str, Path)) or hasattr(mask, "__fspath__"):
        path = Path(mask)
        with _open_fits(path, "mask file") as hdul:
            hdr, cols = _table(hdul, 1, path)
            mnside = _nside(hdr, cols, path)
            mnest = _ordering(hdr, None, path, hint="read it yourself and pass a RING boolean array")
            if len(cols.names) > 1:
                log.info("mask file %s has %d columns; using the first, %s",
                         path, len(cols.names), cols.names[0])
            values = _read_column(hdul[1], cols.names[0], path, 12 * mnside * mnside)
        if mnside != nside:
            raise InputError(f"mask file {path} has Nside {mnside} but the maps have Nside {nside}; "
                             "regrade the mask first")
        good = np.isfinite(values) & (values > 0.5)  # UNSEEN and NaN count as masked
        return _to_ring(good, nside, mnest), f"file:{path}"
    arr = np.asarray(mask)
    npix = 12 * nside * nside
    if arr.shape != (npix,):
        other = f" (Nside {hp.npix2nside(arr.size)})" if arr.ndim == 1 and hp.isnpixok(arr.size) else ""
        raise InputError(f"mask array has shape {arr.shape}{other} but the maps have Nside {nside} "
                         f"({npix} pixels); pass a RING mask of the same Nside")
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number) or not np.all(np.isfinite(arr)):
            raise InputError("mask array must hold booleans or finite 0/1 values (True = usable)")
        arr = arr > 0.5
    return arr, "array"


def _resmooth(maps, fwhm, native, lmax):
    """Re-beam µK T,Q,U maps from ``native`` to ``fwhm`` (radians) up to ``lmax``."""
    alm, method = _map2alm(maps, lmax)
    ratio = hp.gauss_beam(fwhm, lmax=lmax, pol=True) / hp.gauss_beam(native, lmax=lmax, pol=True)
    for i in range(3):  # columns of gauss_beam(pol=True): T, E, B, TE
        alm[i] = hp.almxfl(alm[i], ratio[:, i])
    nside = hp.npix2nside(maps.shape[1])
    return hp.alm2map(alm, nside, lmax=lmax, pol=True), alm, method


def _map2alm(maps, lmax):
    """healpy map2alm (pol=True) with pixel weights when they are cached locally, else iter=3."""
    nside = hp.npix2nside(maps.shape[1])
    if _pixel_weights_cached(nside):
        alm = hp.map2alm(maps, lmax=lmax, iter=3, pol=True, use_pixel_weights=True)
        return alm, "pixel weights, iter=3"
    return hp.map2alm(maps, lmax=lmax, iter=3, pol=True), "iter=3"


def _pixel_weights_cached(nside) -> bool:
    """True if healpy's pixel-weight file for ``nside`` is available without a download."""
    from astropy.utils import data

    sph = hp.sphtfunc
    try:
        # A probe only: a failed lookup is the expected answer offline, so silence it.
        with warnings.catch_warnings(), data.conf.set_temp("allow_internet", False), \
                data.conf.set_temp("dataurl", sph.DATAURL), \
                data.conf.set_temp("dataurl_mirror", sph.DATAURL_MIRROR):
            warnings.simplefilter("ignore")
            data.get_pkg_data_filename(f"full_weights/healpix_full_weights_nside_{nside:04d}.fits",
                                       package="healpy")
        return True
    except Exception:  # noqa: BLE001 - any failure means "not available"
        return False


# -- FITS helpers ------------------------------------------------------------------------------
@contextlib.contextmanager
def _open_fits(path: Path, what: str):
    """Open ``path`` read-only (memmap); unreadable, truncated or missing files raise InputError."""
    if not path.is_file():
        problem = "is not a file" if path.exists() else "does not exist"
        raise InputError(f"{what} {path} {problem}")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            hdul = fits.open(path, memmap=True)
            len(hdul)  # parse every header now, so that truncation is reported here
    except (OSError, ValueError, TypeError, IndexError, KeyError) as exc:
        raise InputError(f"{what} {path} is not a readable FITS file: {exc}") from None
    problems = [str(w.message) for w in caught]
    try:
        if any(word in p for p in problems for word in _CORRUPT):
            raise InputError(f"{what} {path} is truncated or corrupt: {problems[0].splitlines()[0]}")
        for p in problems:
            log.warning("%s: %s", path, p)
        yield hdul
    finally:
        hdul.close()


def _table(hdul, index, path):
    """Header and column definitions of the full-sky HEALPix table in HDU ``index``."""
    hdu = hdul[index] if len(hdul) > index else None
    if not isinstance(hdu, fits.BinTableHDU) or not hdu.columns.names:
        raise InputError(f"{path} has no binary table in HDU {index}; not a HEALPix map file")
    header = hdu.header
    if str(header.get("INDXSCHM", "IMPLICIT")).strip().upper() != "IMPLICIT":
        raise InputError(f"{path} is a partial-sky (INDXSCHM={header['INDXSCHM']}) map; only full-sky "
                         "maps are supported")
    return header, hdu.columns


def _read_column(hdu, name, path, npix) -> np.ndarray:
    """Column ``name`` flattened to one value per pixel (``npix`` of them), native-endian copy."""
    try:
        values = np.asarray(hdu.data[name]).ravel()
        values = values.astype(values.dtype.newbyteorder("="), copy=True)
    except (OSError, ValueError, TypeError, IndexError) as exc:
        raise InputError(f"{path}: cannot read column {name} ({exc}); the file may be truncated"
                         ) from None
    if npix is not None and values.size != npix:
        raise InputError(f"{path}: column {name} holds {values.size} values, expected {npix}")
    return values


def _find_column(cols, key, path, *, required=True):
    """Actual name of the Stokes column ``key`` (any accepted spelling, any case), or None."""
    present = {n.upper(): n for n in cols.names}
    for alias in _COLUMNS[key]:
        if alias in present:
            return present[alias]
    if required:
        raise InputError(f"{path} has no {key} column (also tried {', '.join(_COLUMNS[key][1:])}); "
                         f"columns present: {', '.join(cols.names)}")
    return None


def _nside(header, cols, path) -> int:
    """Nside from the ``NSIDE`` card (checked against the table size) or from the pixel count."""
    nrows = header.get("NAXIS2", 0)
    repeat = _repeat(cols.formats[0])
    npix = nrows * repeat
    if "NSIDE" not in header:
        return nside_from_npix(npix, str(path))
    nside = check_nside(header["NSIDE"], f"NSIDE in the header of {path}")
    if 12 * nside * nside != npix:
        raise InputError(f"{path}: header NSIDE={nside} implies {12 * nside * nside} pixels but the "
                         f"table holds {npix}")
    return nside


def _repeat(tform: str) -> int:
    match = re.match(r"\s*(\d*)", tform)
    return int(match.group(1)) if match and match.group(1) else 1


def _ordering(header, nest, path, hint="pass nest=True or nest=False") -> bool:
    """True for NESTED; reconcile the ``ORDERING`` card with an explicit ``nest``."""
    if "ORDERING" not in header:
        if nest is None:
            raise InputError(f"{path} has no ORDERING header keyword; {hint}")
        return bool(nest)
    value = str(header["ORDERING"]).strip().upper()
    if value not in ("RING", "NESTED", "NEST"):
        raise InputError(f"{path}: unknown ORDERING {header['ORDERING']!r} (expected RING or NESTED)")
    file_nest = value != "RING"
    if nest is not None and bool(nest) != file_nest:
        said = "NESTED" if nest else "RING"
        raise InputError(f"{path}: header says ORDERING={value} but nest={nest} asks for {said} "
                         f"(NESTED vs RING); drop nest= to use the header")
    return file_nest


def _to_ring(arr, nside, nest):
    return arr[..., hp.ring2nest(nside, np.arange(12 * nside * nside))] if nest else arr


def _unit_factor(col_unit, unit, column, path):
    """Factor to µK for a column whose TUNIT is ``col_unit`` (``unit`` fills/overrides it)."""
    def factor(u):
        key = u.strip().replace(" ", "").lower()
        if key not in _UNITS:
            raise InputError(f"{path}: unknown unit {u!r} for column {column}; "
                             "expected K_CMB, mK_CMB or uK_CMB")
        return _UNITS[key]
    have = bool(col_unit and col_unit.strip())
    if unit is not None and have and factor(unit) != factor(col_unit):
        raise InputError(f"{path}: unit={unit!r} contradicts TUNIT {col_unit!r} of column {column}")
    if have:
        return factor(col_unit), col_unit.strip()
    if unit is not None:
        return factor(unit), unit
    log.warning("%s: column %s has no TUNIT; assuming uK_CMB (pass unit= to say otherwise)",
                path, column)
    return 1.0, "uK_CMB (assumed)"


def _stokes_column(hdu, name, path, npix, *, unit, mark_bad=True):
    """Column ``name`` in µK as float64 and its unit label.

    UNSEEN or non-finite pixels become NaN when ``mark_bad``, else are kept unscaled.
    """
    raw = _read_column(hdu, name, path, npix).astype(np.float64)
    factor, label = _unit_factor(hdu.columns[name].unit, unit, name, path)
    bad = ~np.isfinite(raw) | np.isclose(raw, hp.UNSEEN, rtol=0, atol=1e-5 * abs(hp.UNSEEN))
    if factor != 1.0:
        raw = np.where(bad, raw, raw * factor)
    if mark_bad and bad.any():
        raw[bad] = np.nan
    return raw, label


def _load_map_file(path: Path, *, nest, field_mask, unit) -> _Raw:
    """Read T(,Q,U) in µK RING (NaN = bad) and the TMASK & PMASK field mask of a map file."""
    with _open_fits(path, "map file") as hdul:
        hdr, cols = _table(hdul, 1, path)
        nside = _nside(hdr, cols, path)
        file_nest = _ordering(hdr, nest, path)
        names = {key: _find_column(cols, key, path, required=key == "I_STOKES") for key in _COLUMNS}
        has_pol = names["Q_STOKES"] is not None or names["U_STOKES"] is not None
        if has_pol:  # one of Q, U without the other is an error naming the missing one
            names = {key: _find_column(cols, key, path) for key in _COLUMNS}
        npix = 12 * nside * nside
        maps = np.zeros((3, npix))
        units = {}
        for i, (key, name) in enumerate(names.items()):
            if name is not None:
                maps[i], units[name] = _stokes_column(hdul[1], name, path, npix, unit=unit)
        upper = {n.upper(): n for n in cols.names}
        masks, fmask = [], None
        if field_mask:
            if "TMASK" in upper and "PMASK" in upper:
                fmask = np.ones(npix, bool)
                for key in ("TMASK", "PMASK"):
                    fmask &= _read_column(hdul[1], upper[key], path, npix) > 0.5
                masks.append("TMASK&PMASK")
            else:
                log.info("%s has no TMASK/PMASK columns; no field mask applied", path)
    maps = _to_ring(maps, nside, file_nest)
    if fmask is not None:
        fmask = _to_ring(fmask, nside, file_nest)
    stem = path.name.split(".fits")[0]
    product = re.match(r"^COM_CMB_IQU-(?P<method>.+?)_\d+_R(?P<release>\d+\.\d+)_(?P<split>.+)$", stem)
    meta = {"source": str(path.resolve()), "product": stem, "nside": nside,
            "ordering_in": "NESTED" if file_nest else "RING", "has_pol": has_pol,
            "units": {name: f"{u} -> uK_CMB" for name, u in units.items()}, "masks": masks}
    if product:
        meta.update(method=product["method"], split=product["split"], release=product["release"])
    if isinstance(hdr.get("COORDSYS"), str):
        meta["coordsys"] = hdr["COORDSYS"].strip()
    return _Raw(maps, fmask, meta)


def _sky_hdu(sky: Sky) -> fits.BinTableHDU:
    """HDU1 of a Sky file: T, Q, U (and MASK) columns with the HEALPix and saddlestack cards."""
    try:
        # ASCII JSON; ' and & (FITS string quote, CONTINUE marker) as JSON \u escapes
        meta_json = json.dumps(sky.meta, default=_json_default)
        meta_json = meta_json.replace("'", "\\u0027").replace("&", "\\u0026")
    except (TypeError, ValueError) as exc:
        raise InputError(f"sky.meta cannot be stored as JSON: {exc}") from None
    cols = [fits.Column(name=name, format="D", unit="uK_CMB", array=sky.maps[i])
            for i, name in enumerate(_COLUMNS)]
    if sky.mask is not None:
        cols.append(fits.Column(name="MASK", format="B", array=sky.mask.astype(np.uint8)))
    try:
        version = metadata.version("saddlestack")
    except metadata.PackageNotFoundError:
        version = "unknown"
    hdr = fits.Header()
    hdr["EXTNAME"] = "SKYMAP"
    hdr["PIXTYPE"] = ("HEALPIX", "HEALPIX pixelisation")
    hdr["ORDERING"] = ("RING", "Pixel ordering scheme")
    hdr["NSIDE"] = (sky.nside, "Resolution parameter of HEALPIX")
    hdr["INDXSCHM"] = ("IMPLICIT", "Indexing: IMPLICIT or EXPLICIT")
    hdr["FIRSTPIX"] = (0, "First pixel # (0 based)")
    hdr["LASTPIX"] = (sky.npix - 1, "Last pixel # (0 based)")
    hdr["OBJECT"] = ("FULLSKY", "Sky coverage")
    hdr["POLCCONV"] = (POLARIZATION_CONVENTION, "Polarisation convention")
    hdr["POLAR"] = (True, "Polarisation included")
    hdr["BAD_DATA"] = (hp.UNSEEN, "Sentinel value given to bad pixels")
    hdr["FWHM"] = (math.degrees(sky.fwhm), "[deg] total Gaussian beam FWHM")
    hdr["SS_FWHMR"] = (repr(float(sky.fwhm)), "[rad] beam FWHM, exact")
    if isinstance(sky.meta.get("coordsys"), str):
        hdr["COORDSYS"] = (sky.meta["coordsys"], "Coordinate system")
    hdr["SS_VERS"] = (version, "saddlestack version that wrote this file")
    hdr["SS_META"] = meta_json  # Sky.meta as JSON, in CONTINUE cards when long
    return fits.BinTableHDU.from_columns(cols, header=hdr)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} {obj!r} is not JSON-serialisable")


def _alm_hdu(alm: np.ndarray) -> fits.BinTableHDU:
    """HDU2 of a Sky file: INDEX = l*l + l + m + 1 and the real/imaginary parts of T, E, B."""
    lmax = hp.Alm.getlmax(alm.shape[1])
    ell, m = hp.Alm.getlm(lmax)
    cols = [fits.Column(name="INDEX", format="K", array=ell.astype(np.int64) ** 2 + ell + m + 1)]
    for i, part in enumerate(_ALM_PARTS):
        comp = alm[i // 2]
        values = comp.imag if i % 2 else comp.real
        cols.append(fits.Column(name=part, format="D", unit="uK_CMB", array=values))
    hdr = fits.Header()
    hdr["EXTNAME"] = "ALM_TEB"
    hdr["LMAX"] = (lmax, "Maximum multipole")
    hdr["MMAX"] = (lmax, "Maximum m")
    hdr["COMMENT"] = "T, E, B a_lm of the maps (beam included); INDEX = l*l + l + m + 1"
    return fits.BinTableHDU.from_columns(cols, header=hdr)


def _read_alm(hdul, path) -> np.ndarray:
    """T, E, B alm (µK, healpy order) from the ALM_TEB table, whatever order its rows are in."""
    hdu = hdul["ALM_TEB"]
    names = [n.upper() for n in hdu.columns.names]
    missing = [n for n in ("INDEX", *_ALM_PARTS) if n not in names]
    if missing:
        raise InputError(f"{path}: ALM_TEB table lacks column(s) {', '.join(missing)}")
    index = _read_column(hdu, "INDEX", path, None).astype(np.int64) - 1
    ell = np.floor(np.sqrt(index)).astype(np.int64)
    ell += (ell + 1) ** 2 <= index  # guard against rounding of the square root
    ell -= ell * ell > index
    m = index - ell * ell - ell
    lmax = int(ell.max()) if ell.size else 0
    nalm = (lmax + 1) * (lmax + 2) // 2
    where = hp.Alm.getidx(lmax, ell, m) if ell.size == nalm and (m >= 0).all() else None
    if where is None or np.unique(where).size != nalm:
        raise InputError(f"{path}: ALM_TEB does not hold a complete lmax = mmax set of coefficients")
    alm = np.zeros((3, nalm), np.complex128)
    for i in range(3):
        alm[i].real[where] = _read_column(hdu, _ALM_PARTS[2 * i], path, nalm)
        alm[i].imag[where] = _read_column(hdu, _ALM_PARTS[2 * i + 1], path, nalm)
    return alm
