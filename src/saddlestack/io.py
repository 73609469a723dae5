"""HEALPix FITS input/output in µK: :class:`~saddlestack.sky.Sky` files and Planck PR3 CMB maps.

* :func:`write_sky` / :func:`read_sky` store a :class:`Sky` exactly (maps, beam, mask, alm,
  meta) in a file that ``healpy.read_map(path, field=(0, 1, 2))`` also reads.
* :func:`read_planck` reads Planck PR3 component-separated IQU maps (SMICA, Commander, NILC,
  SEVEM; full/hm1/hm2), or any plain healpy map file, converting to RING and µK and
  optionally re-smoothing to a larger Gaussian beam in harmonic space.
* :func:`read_planck_halfdiff` forms the half-mission half-difference noise estimate.
* :func:`write_points` / :func:`read_points` and :func:`write_stack` / :func:`read_stack`
  store critical-point catalogues and stacks (``CriticalPoints.save/load`` and
  ``Stack.save/load`` call them).

Every file keeps its ``meta`` dict as JSON in the ``SS_META`` card, written by one
serialiser (:func:`_meta_to_header`) that escapes what FITS cannot hold, so the dict
comes back equal (tuples come back as lists, numpy scalars as Python numbers).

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
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from astropy.io import fits

from . import _healpix as hpx
from ._atomic import atomic_path
from .conventions import POLARIZATION_CONVENTION, POLARIZATION_CONVENTIONS
from .errors import InputError, bad_pixels, check_finite_maps, check_fwhm, check_nside, nside_from_npix
from .sims import ANALYSIS_EPSILON, ANALYSIS_LMAX_PER_NSIDE
from .sky import Sky, package_version

__all__ = ["write_sky", "read_sky", "read_planck", "read_planck_halfdiff", "read_mask", "write_points",
           "read_points", "write_stack", "read_stack", "PLANCK_NATIVE_FWHM", "inspect_map_file", "MapFileInfo", "inspect_mask_nside",
           "unit_warning"]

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
_PRODUCT = re.compile(r"^COM_CMB_IQU-(?P<method>.+?)_\d+_R(?P<release>\d+\.\d+)_(?P<split>.+)$")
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
    path = _check_output(path, overwrite)
    tables = [_sky_table(sky)]
    if sky.alm is not None:
        tables.append(_alm_table(sky.alm))
    _write_numeric_tables(path, tables)
    log.info("wrote %s (nside %d, alm %s)", path, sky.nside, sky.lmax)


def read_sky(path) -> Sky:
    """Read a µK :class:`Sky` written by :func:`write_sky`, or any healpy-written T,Q,U file.

    Maps, alm, mask, beam and meta come back exactly as written. A foreign file (no
    saddlestack keys) gets ``fwhm`` from its ``FWHM`` card (degrees) or 0, no alm, and
    ``meta = {'source': path, 'polcconv_in': ..., 'polcconv': 'COSMO'}``; NESTED files are
    reordered and K/mK units converted. An IAU file (``POLCCONV = IAU``) has U negated to
    COSMO; a file without ``POLCCONV`` is taken as COSMO (``polcconv_in = 'COSMO (assumed)'``).
    Both facts are recorded in ``meta`` (saddlestack files written in COSMO are left as they
    are). The a_lm of an ``ALM_TEB`` table are kept: E and B are properties of the
    polarisation pattern, not of the sign convention of U.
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
    convention = _polcconv(hdr, path)
    maps = _to_cosmo(maps, convention)
    if nest:
        maps = hpx.reorder_n2r(maps)
        mask = None if mask is None else hpx.reorder_n2r(mask)
    if "SS_FWHMR" in hdr:
        fwhm = float(hdr["SS_FWHMR"])
    else:
        fwhm = math.radians(float(hdr.get("FWHM", 0.0)))
    ours = _META_KEY in hdr
    meta = _meta_from_header(hdr, path) if ours else {"source": str(path)}
    if not ours or convention != POLARIZATION_CONVENTION:
        meta.update(polcconv_in=convention, polcconv=POLARIZATION_CONVENTION)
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


@dataclass(frozen=True)
class MapFileInfo:
    """What the header of a Planck/healpy map file says (:func:`inspect_map_file`), no data read."""

    path: str
    nside: int
    nested: bool
    has_pol: bool
    columns: dict  # Stokes key (I_STOKES, Q_STOKES, U_STOKES) -> the file's column name
    units: dict  # column name -> TUNIT as written ("" when missing)
    has_field_mask: bool  # TMASK and PMASK columns
    product: str | None  # e.g. "smica/full" for a Planck PR3 file name, else None


def inspect_map_file(path, *, nest: bool | None = None, unit: str | None = None, mask=None) -> MapFileInfo:
    """Check from its headers that :func:`read_planck` can read ``path`` (and ``mask``).

    Raises InputError naming the problem before any map is loaded: a missing file, not FITS,
    no I_STOKES column (or Q without U), a table that is not 12·nside², a missing or unknown
    ORDERING (unless ``nest`` says it), an unknown or contradicting unit, an unknown
    POLCCONV, or a ``mask`` file of another Nside.
    """
    path = Path(path)
    with _open_fits(path, "map file") as hdul:
        hdr, cols = _table(hdul, 1, path)
        nside = _nside(hdr, cols, path)
        file_nest = _ordering(hdr, nest, path, hint="pass the ordering (nest=True/False)")
        names = {key: _find_column(cols, key, path, required=key == "I_STOKES") for key in _COLUMNS}
        has_pol = names["Q_STOKES"] is not None or names["U_STOKES"] is not None
        if has_pol:
            names = {key: _find_column(cols, key, path) for key in _COLUMNS}
        units = {}
        for name in (n for n in names.values() if n is not None):
            col_unit = cols[name].unit or ""
            if col_unit.strip() or unit is not None:
                _unit_factor(col_unit, unit, name, path)  # raises on an unknown or contradicting unit
            units[name] = col_unit.strip()
        upper = {n.upper() for n in cols.names}
        _polcconv(hdr, path)
    if mask is not None and (isinstance(mask, (str, Path)) or hasattr(mask, "__fspath__")):
        inspect_mask_nside(mask, nside, path)
    stem = path.name.split(".fits")[0]
    match = _PRODUCT.match(stem)
    return MapFileInfo(path=str(path), nside=nside, nested=file_nest, has_pol=has_pol,
                       columns={k: v for k, v in names.items() if v is not None}, units=units,
                       has_field_mask={"TMASK", "PMASK"} <= upper,
                       product=f"{match['method']}/{match['split']}" if match else None)


def inspect_mask_nside(mask, nside: int, against) -> None:
    """Check from its header that the mask file ``mask`` is a full-sky HEALPix map of ``nside``
    (that of the file ``against``) with an ORDERING; InputError naming the problem otherwise."""
    mpath = Path(mask)
    with _open_fits(mpath, "mask file") as hdul:
        mhdr, mcols = _table(hdul, 1, mpath)
        mnside = _nside(mhdr, mcols, mpath)
        _ordering(mhdr, None, mpath, hint="read it yourself and pass a RING boolean array")
    if mnside != nside:
        raise InputError(f"mask file {mpath} has Nside {mnside} but {against} has Nside {nside}; "
                         "regrade the mask first")


#: rms of CMB temperature maps, µK: about 30 (degree beams) to 300 (with foreground residuals).
CMB_T_RMS_RANGE = (20.0, 1000.0)


def unit_warning(t_rms: float, unit_label: str = "uK_CMB") -> str | None:
    """A sentence saying which unit a T map of rms ``t_rms`` (µK, as read) looks like, if not µK.

    A CMB temperature map has an rms in :data:`CMB_T_RMS_RANGE` µK. If the rms is outside but
    a factor 10³ or 10⁶ brings it inside, the map is probably in mK or K (or labelled so wrongly);
    None when it looks right (or matches no unit).
    """
    lo, hi = CMB_T_RMS_RANGE
    if not math.isfinite(t_rms) or t_rms <= 0 or lo <= t_rms <= hi:
        return None
    for factor, name in ((1e3, "mK_CMB"), (1e6, "K_CMB"), (1e-3, "nK (or K_CMB labelled µK)"),
                         (1e-6, "µK labelled K_CMB")):
        if lo <= t_rms * factor <= hi:
            return (f"the T map has rms {t_rms:.3g} µK read as {unit_label}; a CMB map has {lo:g}-{hi:g} µK, "
                    f"so it looks like {name} (rms {t_rms * factor:.3g} µK after ×{factor:g}); "
                    "give the right unit (--unit / unit=)")
    return None


def read_planck(path, *, fwhm: float | None = None, field_mask: bool = True, nest: bool | None = None,
                mask=None, lmax: int | None = None, native_fwhm: float = PLANCK_NATIVE_FWHM,
                unit: str | None = None, epsilon: float | None = None) -> Sky:
    """Read a Planck PR3 IQU CMB map (or a plain healpy map file) as a µK RING :class:`Sky`.

    Parameters
    ----------
    path : str or os.PathLike
        FITS file with columns ``I_STOKES`` and optionally ``Q_STOKES``, ``U_STOKES``
        (healpy's ``TEMPERATURE``, ``Q_POLARISATION``, ``U_POLARISATION`` also accepted),
        ``TMASK``, ``PMASK``; other columns (``*_INP``) are ignored. Without Q and U the
        polarisation is set to 0 and ``meta['has_pol']`` is False. ``POLCCONV = IAU`` files
        have U negated to COSMO; without ``POLCCONV`` COSMO is assumed (the Planck and
        healpy convention); ``meta['polcconv_in']`` records which. Other values raise.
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
        Band limit of the re-smoothing (default ``floor(2.5 nside)``, the highest at which the
        analysis is well conditioned, :data:`saddlestack.sims.ANALYSIS_LMAX_PER_NSIDE`); only
        with ``fwhm``. ``meta['analysis']`` records the analysis (iterations, residual).
    native_fwhm : float
        Beam FWHM of the file, radians (5 arcmin for Planck PR3 CMB maps).
    unit : str, optional
        Unit of the Stokes columns when their TUNIT is missing (K_CMB, mK_CMB, uK_CMB);
        without either, µK is assumed and a warning logged.
    epsilon : float, optional
        Relative accuracy of the re-smoothing's analysis (:func:`saddlestack.sims.analyse`;
        default :data:`~saddlestack.sims.ANALYSIS_EPSILON`); only with ``fwhm``. 1e-7 is the
        precision of a float32 map and takes about half the iterations of 1e-10.

    Returns
    -------
    Sky
        Maps in µK, RING; ``fwhm`` is the target (or native) beam; bad (UNSEEN/NaN) pixels,
        which must all be masked, are set to 0.
    """
    opts = _check_planck_options(fwhm, lmax, native_fwhm, nest, field_mask, epsilon)
    raw = _load_map_file(Path(path), nest=nest, field_mask=field_mask, unit=unit)
    return _finish(raw, mask=mask, **opts)


def read_planck_halfdiff(hm1, hm2, *, fwhm: float | None = None, field_mask: bool = True,
                         nest: bool | None = None, mask=None, lmax: int | None = None,
                         native_fwhm: float = PLANCK_NATIVE_FWHM, unit: str | None = None,
                         epsilon: float | None = None) -> Sky:
    """Half-mission half-difference (hm1 - hm2)/2 in µK: a signal-free noise estimate.

    ``hm1`` and ``hm2`` are Planck PR3 files of the same Nside (e.g. ``..._hm1.fits`` and
    ``..._hm2.fits``); ``fwhm`` and the other keywords are those of :func:`read_planck`
    and apply to both (the masks of the two files are combined by AND).
    """
    opts = _check_planck_options(fwhm, lmax, native_fwhm, nest, field_mask, epsilon)
    a, b = (_load_map_file(Path(p), nest=nest, field_mask=field_mask, unit=unit) for p in (hm1, hm2))
    if a.meta["nside"] != b.meta["nside"]:
        raise InputError(f"half-mission files differ in Nside: {hm1} has {a.meta['nside']}, "
                         f"{hm2} has {b.meta['nside']}")
    if a.meta["source"] == b.meta["source"]:
        log.warning("read_planck_halfdiff: hm1 and hm2 are the same file %s; the result is zero", hm1)
    meta = dict(a.meta, source=[a.meta["source"], b.meta["source"]],
                product=[a.meta["product"], b.meta["product"]],
                has_pol=a.meta["has_pol"] and b.meta["has_pol"],
                polcconv_in=a.meta["polcconv_in"] if a.meta["polcconv_in"] == b.meta["polcconv_in"]
                else [a.meta["polcconv_in"], b.meta["polcconv_in"]],
                halfdiff="(hm1 - hm2)/2: half-mission half-difference noise estimate (signal cancels)")
    masks = [m for m in (a.field_mask, b.field_mask) if m is not None]
    fm = np.logical_and.reduce(masks) if masks else None
    raw = _Raw((a.maps - b.maps) / 2, fm, meta)
    return _finish(raw, mask=mask, **opts)


# -- catalogues and stacks ------------------------------------------------------------------------
# (column, FITS format, unit) of a critical-point catalogue; CONVERGED ("L") is optional
_POINT_COLUMNS = (("THETA", "D", "rad"), ("PHI", "D", "rad"), ("KIND", "6A", ""), ("PIX", "K", ""),
                  ("VALUE", "D", "uK"), ("NU", "D", ""), ("GRAD2", "D", "uK2/rad2"),
                  ("HESSIAN", "3D", "uK/rad2"), ("EIGENVALUES", "2D", "uK/rad2"), ("ANGLE", "D", "rad"),
                  ("LAPLACIAN", "D", "uK/rad2"))


def write_points(points, path, *, overwrite: bool = True) -> None:
    """Write a :class:`~saddlestack.critical.CriticalPoints` catalogue as a FITS table, atomically.

    HDU1 ``POINTS`` holds one row per point (columns THETA, PHI in rad, KIND, PIX, VALUE in
    µK, NU, GRAD2, HESSIAN (3 per row), EIGENVALUES (2 per row), ANGLE, LAPLACIAN and, for
    refined catalogues, CONVERGED), with ``NPOINTS`` and the meta in ``SS_META``.
    """
    path = _check_output(path, overwrite)
    hdr = fits.Header()
    _meta_to_header(hdr, points.meta, "points")
    hdr["NPOINTS"] = (len(points), "critical points in the catalogue")
    hdr["EXTNAME"] = ("POINTS", "extension name")  # as from_columns(name=...) writes it
    cols = [(name, fmt, unit or None, getattr(points, name.lower())) for name, fmt, unit in _POINT_COLUMNS]
    if points.converged is not None:
        cols.append(("CONVERGED", "L", None, points.converged))
    _write_numeric_tables(path, [(hdr, cols)])


def read_points(path) -> dict:
    """The fields of a catalogue written by :func:`write_points`: ``CriticalPoints(**read_points(p))``."""
    path = Path(path)
    with _open_fits(path, "catalogue") as hdul:
        if "POINTS" not in hdul or not isinstance(hdul["POINTS"], fits.BinTableHDU):
            raise InputError(f"{path} is not a saddlestack catalogue (no POINTS table)")
        hdu = hdul["POINTS"]
        names = [c.upper() for c in hdu.columns.names]
        missing = [c for c, _, _ in _POINT_COLUMNS if c not in names]
        if missing:
            raise InputError(f"{path} is not a saddlestack catalogue: missing columns {missing}")
        out = {c.lower(): _read_column(hdu, c, path, None) for c, _, _ in _POINT_COLUMNS}
        out["converged"] = _read_column(hdu, "CONVERGED", path, None) if "CONVERGED" in names else None
        meta = _meta_from_header(hdu.header, path) if _META_KEY in hdu.header else {}
    n = out["theta"].size
    out["kind"] = np.char.strip(out["kind"].astype(str))
    out["hessian"] = out["hessian"].reshape(n, 3)
    out["eigenvalues"] = out["eigenvalues"].reshape(n, 2)
    return dict(out, meta=meta)


def write_stack(stack, path, *, overwrite: bool = True) -> None:
    """Write a :class:`~saddlestack.stacking.Stack` as multi-extension FITS, atomically.

    One image HDU per field and one ``HITS``; image headers carry a linear (x, y) grid in
    degrees (CTYPE ``X``/``Y``, CRPIX at the patch centre, CRVAL 0, CDELT the bin width)
    and BUNIT uK; the primary header NPOINTS, SIZE (deg), NPIX, FIELDS and the meta (SS_META).
    """
    path = _check_output(path, overwrite)
    primary = fits.PrimaryHDU()
    hdr = primary.header
    _meta_to_header(hdr, stack.meta, "stack")
    hdr["NPOINTS"] = (stack.n_points, "points stacked")
    hdr["SIZE"] = (math.degrees(stack.size), "[deg] full side of the patch")
    hdr["NPIX"] = (stack.x.size, "bins per side")
    hdr["FIELDS"] = ",".join(stack.images)
    hdus = [primary]
    for name, img in list(stack.images.items()) + [("HITS", stack.hits)]:
        hdu = fits.ImageHDU(img, name=name.upper())
        h = hdu.header
        h["FIELD"] = (name, "stacked field" if name != "HITS" else "samples per bin")
        h["BUNIT"] = "uK" if name != "HITS" else ""
        for axis, grid, label in ((1, stack.x, "X"), (2, stack.y, "Y")):
            h[f"CTYPE{axis}"] = (label, "azimuthal equidistant patch coordinate")
            h[f"CUNIT{axis}"] = "deg"
            h[f"CRPIX{axis}"] = ((grid.size + 1) / 2.0, "patch centre (1-based pixel)")
            h[f"CRVAL{axis}"] = 0.0
            h[f"CDELT{axis}"] = math.degrees(grid[1] - grid[0]) if grid.size > 1 else 0.0
        h["NPOINTS"] = stack.n_points
        hdus.append(hdu)
    _write_hdus(hdus, path)


def read_stack(path) -> dict:
    """The contents of a file written by :func:`write_stack`.

    Returns a dict with ``images`` (field -> array, in the file's field order), ``hits``,
    ``n_points``, ``meta``, ``size`` (full side, radians, exact from the meta) and ``npix``.
    """
    path = Path(path)
    with _open_fits(path, "stack file") as hdul:
        hdr = hdul[0].header
        if _META_KEY not in hdr or "HITS" not in hdul:
            raise InputError(f"{path} is not a saddlestack stack (no SS_META/HITS)")
        meta = _meta_from_header(hdr, path)
        images, hits = {}, None
        for hdu in hdul[1:]:
            name = hdu.header.get("FIELD", hdu.name)
            if name == "HITS":
                hits = np.array(hdu.data, dtype=np.int64)
            else:
                images[name] = np.array(hdu.data, dtype=np.float64)
        try:
            n_points, npix = int(hdr["NPOINTS"]), int(hdr["NPIX"])
            # the exact radians from the meta (SIZE, in degrees, is for readers and does not
            # survive the deg -> rad round trip bit for bit)
            size = float(meta["size"]) if "size" in meta else math.radians(float(hdr["SIZE"]))
        except (KeyError, ValueError, TypeError) as exc:
            raise InputError(f"{path}: bad stack header ({exc})") from None
        order = [n for n in str(hdr.get("FIELDS", "")).split(",") if n in images]
    images = {n: images[n] for n in order} | images
    return {"images": images, "hits": hits, "n_points": n_points, "meta": meta, "size": size, "npix": npix}


# -- options, masks and smoothing ------------------------------------------------------------
@dataclass
class _Raw:
    """Maps in µK RING (NaN marks bad pixels), the file's field mask and provenance."""

    maps: np.ndarray
    field_mask: np.ndarray | None
    meta: dict


def _check_planck_options(fwhm, lmax, native_fwhm, nest, field_mask, epsilon=None) -> dict:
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
    if epsilon is not None and fwhm is None:
        raise InputError("epsilon only applies when re-smoothing; pass fwhm= too")
    return {"fwhm": fwhm, "lmax": lmax, "native": native, "epsilon": ANALYSIS_EPSILON if epsilon is None else epsilon}


def _finish(raw: _Raw, *, mask, fwhm, lmax, native, epsilon) -> Sky:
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
    good = ~bad if usable is None else usable & ~bad
    t_rms = float(np.sqrt(np.mean(maps[0][good] ** 2))) if good.any() else math.nan
    label = next(iter(meta.get("units", {}).values()), "uK_CMB").split(" -> ")[0]
    warning = unit_warning(t_rms, label)
    if warning:
        log.warning("%s: %s", meta["source"], warning)
        meta["unit_warning"] = warning
    alm = None
    if fwhm is not None:
        lmax = int(ANALYSIS_LMAX_PER_NSIDE * nside) if lmax is None else lmax
        maps, alm, analysis = _resmooth(maps, fwhm, native, lmax, epsilon)
        meta.update(lmax=lmax, analysis=analysis)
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
        good = ~bad_pixels(values) & (values > 0.5)  # UNSEEN and NaN count as masked
        return (hpx.reorder_n2r(good) if mnest else good), f"file:{path}"
    arr = np.asarray(mask)
    npix = 12 * nside * nside
    if arr.shape != (npix,):
        other = f" (Nside {hpx.npix2nside(arr.size)})" if arr.ndim == 1 and hpx.isnpixok(arr.size) else ""
        raise InputError(f"mask array has shape {arr.shape}{other} but the maps have Nside {nside} "
                         f"({npix} pixels); pass a RING mask of the same Nside")
    if arr.dtype != bool:
        if not np.issubdtype(arr.dtype, np.number) or not np.all(np.isfinite(arr)):
            raise InputError("mask array must hold booleans or finite 0/1 values (True = usable)")
        arr = arr > 0.5
    return arr, "array"


def _resmooth(maps, fwhm, native, lmax, epsilon):
    """Re-beam µK T,Q,U maps from ``native`` to ``fwhm`` (radians) up to ``lmax``.

    The a_ℓm come from :func:`saddlestack.sims.analyse` (iterative least squares to ``epsilon``);
    returns the maps, the a_ℓm and the analysis record (method, iterations, residual).
    """
    from .sims import analyse, synthesize

    alm, info = analyse(maps, lmax, epsilon=epsilon)
    import healpy as hp

    ratio = hpx.gauss_beam(fwhm, lmax=lmax, pol=True) / hpx.gauss_beam(native, lmax=lmax, pol=True)
    for i in range(3):  # columns of gauss_beam(pol=True): T, E, B, TE
        alm[i] = hp.almxfl(alm[i], ratio[:, i])
    nside = hpx.npix2nside(maps.shape[1])
    return synthesize(alm, nside), alm, info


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


def _polcconv(header, path) -> str:
    """Polarisation convention of a map file: its ``POLCCONV``, or "COSMO (assumed)" without one."""
    if "POLCCONV" not in header:
        return f"{POLARIZATION_CONVENTION} (assumed)"
    value = str(header["POLCCONV"]).strip().upper()
    if value not in POLARIZATION_CONVENTIONS:
        raise InputError(f"{path}: unknown POLCCONV {header['POLCCONV']!r} "
                         f"(expected {' or '.join(POLARIZATION_CONVENTIONS)})")
    return value


def _to_cosmo(maps: np.ndarray, convention: str) -> np.ndarray:
    """T, Q, U in COSMO: IAU measures the polarisation angle the other way, so U changes sign.

    No a_lm transform does this: healpy's map2alm of IAU maps mixes multipoles, so E and B
    are only defined once U is in COSMO.
    """
    if convention != "IAU":
        return maps
    out = maps.copy()
    out[2] = np.where(bad_pixels(maps[2]), maps[2], -maps[2])  # UNSEEN stays UNSEEN, not -UNSEEN
    return out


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
    bad = bad_pixels(raw)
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
    convention = _polcconv(hdr, path)
    maps = _to_cosmo(maps, convention)
    if file_nest:
        maps = hpx.reorder_n2r(maps)
        fmask = None if fmask is None else hpx.reorder_n2r(fmask)
    stem = path.name.split(".fits")[0]
    product = _PRODUCT.match(stem)
    meta = {"source": str(path.resolve()), "product": stem, "nside": nside,
            "ordering_in": "NESTED" if file_nest else "RING", "has_pol": has_pol,
            "polcconv_in": convention, "polcconv": POLARIZATION_CONVENTION,
            "units": {name: f"{u} -> uK_CMB" for name, u in units.items()}, "masks": masks}
    if product:
        meta.update(method=product["method"], split=product["split"], release=product["release"])
    if isinstance(hdr.get("COORDSYS"), str):
        meta["coordsys"] = hdr["COORDSYS"].strip()
    return _Raw(maps, fmask, meta)


def _sky_table(sky: Sky) -> tuple:
    """HDU1 of a Sky file (:func:`_write_numeric_tables`): T, Q, U (and MASK) columns with the
    HEALPix and saddlestack cards."""
    hdr = fits.Header()
    _meta_to_header(hdr, sky.meta, "sky")  # first: bad meta raises before anything is written
    cols = [(name, "D", "uK_CMB", sky.maps[i]) for i, name in enumerate(_COLUMNS)]
    if sky.mask is not None:
        cols.append(("MASK", "B", None, sky.mask.astype(np.uint8)))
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
    hdr["BAD_DATA"] = (hpx.UNSEEN, "Sentinel value given to bad pixels")
    hdr["FWHM"] = (math.degrees(sky.fwhm), "[deg] total Gaussian beam FWHM")
    hdr["SS_FWHMR"] = (repr(float(sky.fwhm)), "[rad] beam FWHM, exact")
    if isinstance(sky.meta.get("coordsys"), str):
        hdr["COORDSYS"] = (sky.meta["coordsys"], "Coordinate system")
    hdr["SS_VERS"] = (package_version(), "saddlestack version that wrote this file")
    return hdr, cols


# -- the one meta serialiser, and file output ---------------------------------------------------
_META_KEY = "SS_META"


def _meta_to_header(header: fits.Header, meta: dict, what: str) -> None:
    """Store ``meta`` in ``header["SS_META"]`` as JSON (astropy spreads it over CONTINUE cards).

    The only place meta is turned into FITS: numpy scalars and arrays become numbers and
    lists, paths strings, tuples lists. ``ensure_ascii`` writes µ, newlines and other
    control characters as JSON escapes, and ' and & (the FITS quote and CONTINUE marker)
    are escaped too, so the card is printable ASCII and ``json.loads`` returns the same dict.
    """
    try:
        text = json.dumps(meta, default=_json_default, ensure_ascii=True)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what}.meta cannot be stored as JSON: {exc}") from None
    header[_META_KEY] = text.replace("'", "\\u0027").replace("&", "\\u0026")


def _meta_from_header(header: fits.Header, path) -> dict:
    """The meta dict stored by :func:`_meta_to_header`."""
    try:
        meta = json.loads(header[_META_KEY])
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: {_META_KEY} header is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: {_META_KEY} header holds a {type(meta).__name__}, not a dict")
    return meta


def _check_output(path, overwrite: bool) -> Path:
    path = Path(path)
    if path.is_dir():
        raise InputError(f"output path {path} is a directory")
    if path.exists() and not overwrite:
        raise InputError(f"output file {path} already exists; pass overwrite=True to replace it")
    return path


def _write_hdus(hdus, path: Path) -> None:
    with atomic_path(path) as tmp:
        fits.HDUList(hdus).writeto(tmp)


#: Rows per block of :func:`_write_numeric_tables` (a block of the sky table is 24 MiB).
TABLE_BLOCK_ROWS = 1 << 20


def _write_numeric_tables(path: Path, tables, *, block: int = TABLE_BLOCK_ROWS) -> None:
    """Write, atomically, an empty primary HDU and binary tables: ``tables`` = [(header,
    [(name, FITS format, unit or None, array), ...]), ...], each array 1-d (a scalar column:
    numbers, bools for format ``L``, or strings for ``nA``) or 2-d (``kD``: k numbers a row).

    The bytes are those of ``fits.HDUList([PrimaryHDU(), BinTableHDU.from_columns(...)])
    .writeto`` (tests/test_io.py compares them): astropy builds each table's header from an
    empty table of the same columns, and the rows go out as big-endian blocks of ``block``
    rows. ``from_columns`` copies every column twice and byte-swaps it again, chunk by chunk,
    as it writes: the sky file of Nside 1024 (555 MB) took 2.8-3.4 s of CPU, beside the
    critical points, which have no core to spare. A catalogue's text column (KIND) went
    through its ASCII encoder and decoder element by element: 1.6 s for the 480k points of
    that sky, beside the stacks; 0.2 s this way.
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as out:
        out.write(fits.PrimaryHDU().header.tostring().encode("ascii"))
        for header, columns in tables:
            columns = [(name, fmt, unit, _fits_column_array(name, fmt, a)) for name, fmt, unit, a in columns]
            dtype = np.dtype([(name, a.dtype.newbyteorder(">"), a.shape[1:]) for name, _, _, a in columns])
            nrows = len(columns[0][3])
            if any(len(a) != nrows for *_, a in columns):
                raise ValueError(f"columns of different lengths: {[len(a) for *_, a in columns]}")
            hdu = fits.BinTableHDU.from_columns(
                [fits.Column(name=name, format=fmt, unit=unit, array=np.empty((0,) + a.shape[1:], a.dtype))
                 for name, fmt, unit, a in columns], header=header)
            fits_types = [hdu.data.dtype[k].newbyteorder(">") for k in range(len(hdu.data.dtype))]
            if fits_types != [dtype[k] for k in range(len(dtype))]:  # each format must be its array's type
                raise TypeError(f"FITS formats {[c[1] for c in columns]} do not hold the dtypes {dtype}")
            hdu.header["NAXIS2"] = nrows
            out.write(hdu.header.tostring().encode("ascii"))
            buf = np.empty(min(nrows, block), dtype)
            for start in range(0, nrows, block):
                rows = buf[:min(nrows - start, block)]
                for name, _, _, a in columns:
                    rows[name] = a[start:start + rows.size]
                rows.tofile(out)
                _drop_behind(out)
            out.write(bytes(-nrows * dtype.itemsize % 2880))  # FITS blocks of 2880 bytes


def _drop_behind(out) -> None:
    """Drop what ``out`` has written from the page cache, block by block, so that a large
    file's pages are recycled instead of each one being fresh memory for the kernel.

    ``POSIX_FADV_DONTNEED`` over the whole file starts the writeback of its dirty pages and
    drops those already on disk: each call frees the blocks written back since the last one,
    without waiting for the disk (an ``fdatasync`` per block did as well here, 0.47-0.52 s of
    wall for 600 MB, but would wait on a slow or network disk). The sky file of Nside 1024
    (555 MB) spent 1.6 s of CPU in the kernel's page initialisation (``perf``:
    ``init_pages_in_batches`` under ``write``, in the background writer thread, while the
    critical points needed both cores); 600 MB of 24 MB blocks took 0.29-0.41 s of wall and
    0.19-0.28 s of system CPU this way, against 1.78-2.49 s and 1.66-2.40 s through the page
    cache (Zen 5 VM, ext4; ``benchmarks/bench_write.py`` times the sky file itself). Nothing is
    done where ``posix_fadvise`` is missing (macOS).
    """
    if not hasattr(os, "posix_fadvise"):
        return
    out.flush()
    os.posix_fadvise(out.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)


def _fits_column_array(name: str, fmt: str, a) -> np.ndarray:
    """The array of one column as a FITS table stores it: logical (``L``) as the bytes 'T'/'F',
    text as ASCII bytes (NUL-padded, as astropy pads them; non-ASCII raises), others as given."""
    a = np.asarray(a)
    if fmt == "L":
        if a.dtype != bool:
            raise TypeError(f"column {name}: format L needs booleans, got {a.dtype}")
        return np.where(a, np.int8(ord("T")), np.int8(ord("F")))
    if fmt.endswith("A"):
        if a.dtype.kind not in "US":
            raise TypeError(f"column {name}: format {fmt} needs strings, got {a.dtype}")
        width = int(fmt[:-1] or 1)
        if a.dtype.kind == "U":  # code points to bytes in one pass (np.char.encode goes element by element)
            n = a.dtype.itemsize // 4
            codes = np.ascontiguousarray(a).view(np.uint32).reshape(a.size, n)
            if codes.size and codes.max() > 127:
                raise InputError(f"column {name}: FITS text must be ASCII")
            a = codes.astype(np.uint8).view(f"S{max(n, 1)}").reshape(a.shape)
        if a.dtype.itemsize > width:
            raise ValueError(f"column {name}: text of {a.dtype.itemsize} characters does not fit format {fmt}")
        return a.astype(f"S{width}")
    return a


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} {obj!r} is not JSON-serialisable")


def _alm_table(alm: np.ndarray) -> tuple:
    """HDU2 of a Sky file (:func:`_write_numeric_tables`): INDEX = l*l + l + m + 1 and the
    real/imaginary parts of T, E, B."""
    lmax = hpx.alm_getlmax(alm.shape[1])
    ell, m = hpx.alm_getlm(lmax)
    cols = [("INDEX", "K", None, ell.astype(np.int64) ** 2 + ell + m + 1)]
    for i, part in enumerate(_ALM_PARTS):
        comp = alm[i // 2]
        cols.append((part, "D", "uK_CMB", comp.imag if i % 2 else comp.real))
    hdr = fits.Header()
    hdr["EXTNAME"] = "ALM_TEB"
    hdr["LMAX"] = (lmax, "Maximum multipole")
    hdr["MMAX"] = (lmax, "Maximum m")
    hdr["COMMENT"] = "T, E, B a_lm of the maps (beam included); INDEX = l*l + l + m + 1"
    return hdr, cols


def _read_alm(hdul, path) -> np.ndarray:
    """T, E, B alm (µK, healpy order) from the ALM_TEB table, whatever order its rows are in."""
    hdu = hdul["ALM_TEB"]
    names = [n.upper() for n in hdu.columns.names]
    missing = [n for n in ("INDEX", *_ALM_PARTS) if n not in names]
    if missing:
        raise InputError(f"{path}: ALM_TEB table lacks column(s) {', '.join(missing)}")
    # Hand-written codec: healpy.write_alm/read_alm keep one of T, E, B per HDU (this table holds
    # all three) and read_alm's float sqrt has no guard against rounding at large l.
    index = _read_column(hdu, "INDEX", path, None).astype(np.int64) - 1
    ell = np.floor(np.sqrt(index)).astype(np.int64)
    ell += (ell + 1) ** 2 <= index  # guard against rounding of the square root
    ell -= ell * ell > index
    m = index - ell * ell - ell
    lmax = int(ell.max()) if ell.size else 0
    nalm = (lmax + 1) * (lmax + 2) // 2
    where = hpx.alm_getidx(lmax, ell, m) if ell.size == nalm and (m >= 0).all() else None
    if where is not None:  # nalm indices of nalm slots: complete iff every slot is hit (np.unique: 4 s at lmax 3000)
        seen = np.zeros(nalm, bool)
        seen[where] = True
        where = where if seen.all() else None
    if where is None:
        raise InputError(f"{path}: ALM_TEB does not hold a complete lmax = mmax set of coefficients")
    alm = np.zeros((3, nalm), np.complex128)
    for i in range(3):
        alm[i].real[where] = _read_column(hdu, _ALM_PARTS[2 * i], path, nalm)
        alm[i].imag[where] = _read_column(hdu, _ALM_PARTS[2 * i + 1], path, nalm)
    return alm
