"""Tests for saddlestack.io: Sky FITS round trips and Planck PR3 map reading."""
from __future__ import annotations

import os

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits

import saddlestack as ss
from saddlestack.errors import InputError
from saddlestack.io import (PLANCK_NATIVE_FWHM, read_planck, read_planck_halfdiff, read_points,
                            read_sky, read_stack, write_points, write_sky, write_stack)
from saddlestack.sky import Sky

NSIDE = 64
LMAX = 2 * NSIDE  # band-limited well below 2.5 nside, where the analysis is exact to its tolerance
NPIX = 12 * NSIDE**2
ARCMIN = np.radians(1 / 60)


# -- synthetic data ----------------------------------------------------------------------
def gauss_alm(rng, lmax=LMAX):
    """Correlated Gaussian T, E, B a_lm in µK (power-law spectra; TE correlation 0.5).

    Drawn here from a numpy Generator because healpy.synalm only uses the global
    np.random state.
    """
    ell, m = hp.Alm.getlm(lmax)
    g = (rng.standard_normal((3, ell.size)) + 1j * rng.standard_normal((3, ell.size))) / np.sqrt(2)
    g[:, m == 0] = g[:, m == 0].real * np.sqrt(2)
    tt = np.zeros(lmax + 1)
    L = np.arange(2, lmax + 1)
    tt[2:] = 2 * np.pi * 1e3 / (L * (L + 1))
    ee, bb, rho = 0.05 * tt, 0.01 * tt, 0.5
    alm = np.empty((3, ell.size), complex)
    alm[0] = np.sqrt(tt[ell]) * g[0]
    alm[1] = np.sqrt(ee[ell]) * (rho * g[0] + np.sqrt(1 - rho**2) * g[1])
    alm[2] = np.sqrt(bb[ell]) * g[2]
    return alm


def beamed(alm, fwhm, lmax=LMAX):
    b = hp.gauss_beam(fwhm, lmax=lmax, pol=True)
    return np.array([hp.almxfl(alm[i], b[:, i]) for i in range(3)])


def write_pr3(path, maps_k_nest, tmask, pmask, *, unit="K_CMB", ordering="NESTED", nside=NSIDE,
              drop=(), extra=(), polcconv="COSMO"):
    """Write maps (K_CMB, NESTED, float32) in the Planck PR3 COM_CMB_IQU layout.

    ``polcconv`` is only the header card (None leaves it out): the caller negates U for IAU.
    """
    cols = [fits.Column(name=n, format="E", unit=unit, array=m) for n, m in
            zip(("I_STOKES", "Q_STOKES", "U_STOKES"), maps_k_nest)]
    cols += [fits.Column(name="TMASK", format="E", array=tmask.astype(np.float32)),
             fits.Column(name="PMASK", format="E", array=pmask.astype(np.float32))]
    cols += [fits.Column(name=f"{s}_STOKES_INP", format="E", unit=unit, array=maps_k_nest[i])
             for i, s in enumerate("IQU")]
    cols = [c for c in cols if c.name not in drop]
    hdr = fits.Header([("EXTNAME", "COMP-MAP"), ("PIXTYPE", "HEALPIX"), ("COORDSYS", "GALACTIC"),
                       ("POLCCONV", "COSMO"), ("ORDERING", ordering), ("NSIDE", nside),
                       ("FIRSTPIX", 0), ("LASTPIX", 12 * nside**2 - 1), ("INDXSCHM", "IMPLICIT"),
                       ("BAD_DATA", hp.UNSEEN), *extra])
    if ordering is None:
        del hdr["ORDERING"]
    if polcconv is None:
        del hdr["POLCCONV"]
    else:
        hdr["POLCCONV"] = polcconv
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(cols, header=hdr)]).writeto(path)
    return path


@pytest.fixture(scope="module")
def pr3(tmp_path_factory):
    """A band-limited 5'-beam sky written as a PR3 SMICA file, with its ingredients."""
    rng = np.random.default_rng(20240601)
    alm = gauss_alm(rng)
    maps_uk = hp.alm2map(beamed(alm, PLANCK_NATIVE_FWHM), NSIDE, lmax=LMAX, pol=True)
    maps_k_nest = hp.reorder(maps_uk * 1e-6, r2n=True).astype(np.float32)
    theta, _ = hp.pix2ang(NSIDE, np.arange(NPIX), nest=True)
    tmask = np.abs(np.degrees(theta) - 90) > 15  # a galactic cut, in NESTED order
    pmask = rng.random(NPIX) > 0.1
    path = write_pr3(tmp_path_factory.mktemp("pr3") / "COM_CMB_IQU-smica_64_R3.00_full.fits",
                     maps_k_nest, tmask, pmask)
    return dict(path=path, alm=alm, maps_k_nest=maps_k_nest, tmask=tmask, pmask=pmask)


def expected_ring_uk(maps_k_nest):
    return hp.reorder(maps_k_nest, n2r=True).astype(np.float64) * 1e6


def ring_mask(pr3):
    return hp.reorder((pr3["tmask"] & pr3["pmask"]).astype(float), n2r=True) > 0.5


# -- write_sky / read_sky ----------------------------------------------------------------
def make_sky(seed=3, *, mask=True, alm=True):
    rng = np.random.default_rng(seed)
    a = beamed(gauss_alm(rng, 40), np.radians(1.3), 40)
    maps = hp.alm2map(a, 16, lmax=40, pol=True)
    meta = {"seed": seed, "mode": "gaussian", "alpha": 0.1 + 0.2, "unit": "µK",
            "quote": "it's  two  spaces ", "nested": {"x": [1, 2.5e-300, None, True]}, "long": "a'b&c  " * 60}
    return Sky(maps=maps, fwhm=np.radians(1.3) * (1 + 2**-50),
               mask=rng.random(maps.shape[1]) > 0.3 if mask else None, alm=a if alm else None, meta=meta)


def test_write_read_sky_roundtrip_is_exact(tmp_path):
    sky = make_sky()
    path = tmp_path / "sky.fits"
    write_sky(sky, path)
    back = read_sky(path)
    np.testing.assert_array_equal(back.maps, sky.maps)
    np.testing.assert_array_equal(back.alm, sky.alm)
    np.testing.assert_array_equal(back.mask, sky.mask)
    assert back.fwhm == sky.fwhm
    assert back.meta == sky.meta
    # healpy reads the same file: maps, and the T alm from HDU2
    np.testing.assert_array_equal(hp.read_map(path, field=(0, 1, 2)), sky.maps)
    np.testing.assert_array_equal(hp.read_alm(path, hdu=2), sky.alm[0])
    with fits.open(path) as hdul:
        hdr = hdul[1].header
        assert hdul[1].columns.names == ["I_STOKES", "Q_STOKES", "U_STOKES", "MASK"]
        assert [hdr[k] for k in ("PIXTYPE", "ORDERING", "NSIDE", "INDXSCHM", "POLCCONV")] == \
            ["HEALPIX", "RING", 16, "IMPLICIT", "COSMO"]
        assert hdr["TUNIT1"] == "uK_CMB" and hdr["LASTPIX"] == sky.npix - 1
        assert hdr["FWHM"] == pytest.approx(1.3, rel=1e-12) and hdr["SS_VERS"]
        assert hdul["ALM_TEB"].header["LMAX"] == 40


def test_incomplete_alm_table_is_refused(tmp_path):
    """An ALM_TEB table whose INDEX repeats one (ℓ, m) and so misses another is a named error,
    not a sky with one coefficient silently zero."""
    path = tmp_path / "sky.fits"
    write_sky(make_sky(), path)
    with fits.open(path, mode="update") as hdul:
        index = hdul["ALM_TEB"].data["INDEX"]
        index[5] = index[6]
    with pytest.raises(ss.InputError, match="complete lmax = mmax set"):
        read_sky(path)


def test_write_sky_without_mask_or_alm(tmp_path):
    sky = make_sky(mask=False, alm=False)
    path = tmp_path / "sub" / "plain.fits"
    ss.write_sky(sky, path)
    back = read_sky(path)
    assert back.mask is None and back.alm is None and back.meta == sky.meta
    np.testing.assert_array_equal(back.maps, sky.maps)
    with fits.open(path) as hdul:
        assert len(hdul) == 2 and "MASK" not in hdul[1].columns.names


def test_read_sky_plain_healpy_file(tmp_path):
    sky = make_sky(mask=False, alm=False)
    path = tmp_path / "healpy.fits"
    hp.write_map(path, hp.reorder(sky.maps, r2n=True), nest=True, column_units="uK_CMB")
    back = read_sky(path)
    np.testing.assert_array_equal(back.maps, sky.maps)
    # reordered from NESTED, yet C order like every Sky's maps: the stacking kernel is compiled
    # for that one layout (Fortran-order maps cost a second 50 s compilation on a cold cache)
    assert back.maps.flags.c_contiguous
    assert back.fwhm == 0 and back.alm is None and back.mask is None
    # healpy writes no POLCCONV: COSMO is assumed, and meta says so
    assert back.meta == {"source": str(path), "polcconv_in": "COSMO (assumed)", "polcconv": "COSMO"}


def test_write_overwrite_false_refuses(tmp_path):
    path = tmp_path / "sky.fits"
    write_sky(make_sky(1), path)
    before = path.read_bytes()
    with pytest.raises(InputError, match="already exists.*overwrite=True"):
        write_sky(make_sky(2), path, overwrite=False)
    assert path.read_bytes() == before
    write_sky(make_sky(2), path)  # the default replaces it
    assert read_sky(path).meta["seed"] == 2


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    path = tmp_path / "sky.fits"
    headers = []

    def header_then_crash(self, *args, **kwargs):
        headers.append(self)
        if len(headers) == 2:  # the primary header is in the (temporary) file ...
            raise RuntimeError("disk full")  # ... and the write fails at the table's
        return real_tostring(self, *args, **kwargs)

    real_tostring = fits.Header.tostring
    monkeypatch.setattr(fits.Header, "tostring", header_then_crash)
    with pytest.raises(RuntimeError, match="disk full"):
        write_sky(make_sky(), path)
    assert len(headers) == 2 and os.listdir(tmp_path) == []


@pytest.mark.parametrize("mask, alm, block", [(True, True, 1000), (False, True, 100), (True, False, 3072),
                                              (False, False, 1 << 20)])
def test_sky_file_is_the_bytes_astropy_writes(tmp_path, mask, alm, block):
    """write_sky writes its tables itself, in big-endian blocks of rows (astropy's from_columns
    copies each column twice and byte-swaps it again as it writes: 2.8-3.4 s for a sky of
    Nside 1024, ~1 s this way). The file must be, byte for byte, the one astropy writes from the same columns:
    blocks that divide the rows and blocks that do not (3,072 sky rows, 861 alm rows)."""
    from saddlestack.io import _alm_table, _sky_table, _write_numeric_tables

    sky = make_sky(mask=mask, alm=alm)

    def tables():
        return [_sky_table(sky)] + ([_alm_table(sky.alm)] if alm else [])

    ours, ref = tmp_path / "ours.fits", tmp_path / "astropy.fits"
    _write_numeric_tables(ours, tables(), block=block)
    hdus = [fits.BinTableHDU.from_columns([fits.Column(name=n, format=f, unit=u, array=a) for n, f, u, a in cols],
                                          header=hdr) for hdr, cols in tables()]
    fits.HDUList([fits.PrimaryHDU(), *hdus]).writeto(ref)
    assert ours.read_bytes() == ref.read_bytes()
    write_sky(sky, tmp_path / "sky.fits")
    assert (tmp_path / "sky.fits").read_bytes() == ref.read_bytes()
    with pytest.raises(TypeError, match="do not hold the dtypes"):  # a format that is not the array's
        _write_numeric_tables(tmp_path / "bad.fits", [(fits.Header(), [("X", "K", None, np.zeros(3))])])
    with pytest.raises(ValueError, match="columns of different lengths"):  # rows would be misaligned
        _write_numeric_tables(tmp_path / "bad.fits", [(fits.Header(), [("X", "D", None, np.zeros(3)),
                                                                       ("Y", "D", None, np.zeros(4))])])
    assert not (tmp_path / "bad.fits").exists()


def test_unserialisable_meta_raises_before_writing(tmp_path):
    sky = Sky(maps=np.zeros((3, 12 * 4**2)), meta={"bad": object()})
    with pytest.raises(InputError, match="meta cannot be stored as JSON"):
        write_sky(sky, tmp_path / "x.fits")
    assert os.listdir(tmp_path) == []


# -- polarisation convention of input files ---------------------------------------------
def iau_copy(src, dst, *, polcconv="IAU", negate_u=True):
    """A copy of the FITS file ``src`` with U negated in HDU1 and POLCCONV set (None: removed)."""
    with fits.open(src) as hdul:
        hdu = hdul[1]
        name = next(n for n in hdu.columns.names if n.upper() in ("U_STOKES", "U_POLARISATION"))
        if negate_u:
            u = hdu.data[name]
            hdu.data[name] = np.where(u == hp.UNSEEN, u, -u)  # a bad pixel stays UNSEEN
        if polcconv is None:
            del hdu.header["POLCCONV"]
        else:
            hdu.header["POLCCONV"] = polcconv
        hdul.writeto(dst)
    return dst


def test_iau_sky_file_reads_as_the_cosmo_one(tmp_path):
    rng = np.random.default_rng(11)
    nside, lmax = 32, 40  # lmax < 2 nside: healpy's map2alm (iter=3) recovers the alm to ~1e-7
    alm = beamed(gauss_alm(rng, lmax), np.radians(2.0), lmax)
    maps = hp.alm2map(alm, nside, lmax=lmax, pol=True)
    maps[:, 7] = hp.UNSEEN  # a masked bad pixel must stay bad through the conversion
    mask = np.ones(maps.shape[1], bool)
    mask[7] = False
    sky = Sky(maps=maps, fwhm=np.radians(2.0), mask=mask, alm=alm, meta={"seed": 11})
    cosmo = tmp_path / "cosmo.fits"
    write_sky(sky, cosmo)
    iau = iau_copy(cosmo, tmp_path / "iau.fits")
    np.testing.assert_array_equal(hp.read_map(iau, field=2)[8:], -maps[2, 8:])  # U really is flipped
    a, b = read_sky(cosmo), read_sky(iau)
    np.testing.assert_array_equal(b.maps, a.maps)
    np.testing.assert_array_equal(b.alm, a.alm)
    np.testing.assert_array_equal(b.mask, a.mask)
    assert b.fwhm == a.fwhm and b.maps[2, 7] == hp.UNSEEN
    assert a.meta == {"seed": 11}  # a COSMO saddlestack file comes back exactly as written
    assert b.meta == {"seed": 11, "polcconv_in": "IAU", "polcconv": "COSMO"}
    # The kept E/B a_lm belong to the converted maps: healpy's own analysis of them gives the
    # same coefficients (max error 1e-7 of the largest; 1e-5 allows for the quadrature), while
    # analysing the IAU maps as they are stored gives O(1) errors (measured 1.4), so a missing
    # or doubled flip cannot pass.
    good = np.where(b.maps == hp.UNSEEN, 0.0, b.maps)
    good[:, 7] = hp.alm2map(alm, nside, lmax=lmax, pol=True)[:, 7]
    err = np.abs(hp.map2alm(good, lmax=lmax, iter=3, pol=True) - b.alm).max(axis=1) / np.abs(b.alm).max(axis=1)
    assert np.all(err < 1e-5), err
    as_stored = good * np.array([[1], [1], [-1]])
    wrong = np.abs(hp.map2alm(as_stored, lmax=lmax, iter=3, pol=True) - b.alm)[1:].max() / np.abs(b.alm[1:]).max()
    assert wrong > 0.1


def test_iau_planck_file_reads_as_the_cosmo_one(pr3, tmp_path):
    iau = iau_copy(pr3["path"], tmp_path / "COM_CMB_IQU-smica_64_R3.00_full.fits")
    a, b = read_planck(pr3["path"]), read_planck(iau)
    np.testing.assert_array_equal(b.maps, a.maps)
    np.testing.assert_array_equal(b.mask, a.mask)
    assert b.meta["polcconv_in"] == "IAU" and b.meta["polcconv"] == "COSMO"
    assert {k: v for k, v in b.meta.items() if k not in ("polcconv_in", "source")} == \
        {k: v for k, v in a.meta.items() if k not in ("polcconv_in", "source")}
    # U is flipped before the harmonic transform: the re-smoothed a_lm are identical
    smooth = [read_planck(p, fwhm=30 * ARCMIN, lmax=LMAX) for p in (pr3["path"], iau)]
    np.testing.assert_array_equal(smooth[1].alm, smooth[0].alm)
    # a half-difference of a COSMO and an IAU half is that of two COSMO halves
    both = read_planck_halfdiff(pr3["path"], pr3["path"])
    mixed = read_planck_halfdiff(pr3["path"], iau)
    np.testing.assert_array_equal(mixed.maps, both.maps)
    assert mixed.meta["polcconv_in"] == ["COSMO", "IAU"] and both.meta["polcconv_in"] == "COSMO"


def test_missing_polcconv_is_assumed_cosmo(pr3, tmp_path):
    plain = iau_copy(pr3["path"], tmp_path / "nopolcconv.fits", polcconv=None, negate_u=False)
    sky = read_planck(plain)
    np.testing.assert_array_equal(sky.maps, read_planck(pr3["path"]).maps)
    assert sky.meta["polcconv_in"] == "COSMO (assumed)" and sky.meta["polcconv"] == "COSMO"


@pytest.mark.parametrize("reader", [read_sky, read_planck])
def test_unknown_polcconv_is_an_error(pr3, tmp_path, reader):
    odd = iau_copy(pr3["path"], tmp_path / "odd.fits", polcconv="HEALPIX", negate_u=False)
    with pytest.raises(InputError, match="odd.fits: unknown POLCCONV 'HEALPIX' .expected COSMO or IAU"):
        reader(odd)


# -- persistence of catalogues and stacks: one meta serialiser ------------------------------
AWKWARD_META = {
    "unit": "µK", "greek": "ν ≥ 2σ, ψ ∈ [0, π)", "lines": "first line\nsecond\ttabbed\r\x00end",
    "quote": "it's a&b  ", "ends_with_amp": "a&", "backslash": "C:\\dir\\'x'",
    "long": "µ'&\n" * 400 + "tail", "nested": {"a": {"b": [1, None, True, 2.5e-300, "x&y"]}, "empty": {}},
    "none": None, "np_float": np.float64(0.1) + np.float64(0.2), "np_f32": np.float32(0.1),
    "np_int": np.int64(-7), "np_bool": np.bool_(True), "list": [np.int32(3), np.float64(-0.0)],
}


def assert_meta_round_trip(back: dict):
    assert back == AWKWARD_META
    # numpy scalars come back as the Python numbers they equal
    assert type(back["np_float"]) is float and back["np_float"] == 0.30000000000000004
    assert type(back["np_f32"]) is float and type(back["np_int"]) is int and back["np_bool"] is True
    assert back["long"] == AWKWARD_META["long"] and back["nested"]["a"]["b"][1] is None


def assert_printable_cards(path):
    """Every header card of the file is printable ASCII, and the meta card has no ' or &."""
    with fits.open(path) as hdul:
        for hdu in hdul:
            text = hdu.header.tostring()
            assert all(32 <= ord(c) < 127 for c in text)
            if "SS_META" in hdu.header:
                assert not set("'&µ\n") & set(hdu.header["SS_META"])


def small_points(meta, *, converged=True):
    rng = np.random.default_rng(5)
    n = 7
    return ss.CriticalPoints(
        theta=rng.uniform(0, np.pi, n), phi=rng.uniform(0, 2 * np.pi, n),
        kind=np.array(["saddle", "max", "min", "saddle", "max", "min", "saddle"]), pix=rng.integers(0, 3072, n),
        value=rng.normal(size=n), nu=rng.normal(size=n), grad2=rng.random(n), hessian=rng.normal(size=(n, 3)),
        eigenvalues=rng.normal(size=(n, 2)), angle=rng.uniform(0, np.pi, n), laplacian=rng.normal(size=n),
        converged=rng.random(n) > 0.5 if converged else None, meta=meta)


def small_stack(meta):
    rng = np.random.default_rng(6)
    size, npix = np.radians(3.0), 6
    centres = -0.5 * size + size / npix * (np.arange(npix) + 0.5)  # bin centres of a patch of side size
    images = {f: rng.normal(size=(npix, npix)) for f in ("T", "Qr", "Ur")}
    return ss.Stack(images=images, x=centres, y=centres.copy(), hits=rng.integers(0, 50, (npix, npix)),
                    n_points=12, meta=dict(meta, size=size))


def test_sky_meta_round_trip(tmp_path):
    sky = Sky(maps=np.zeros((3, 12 * 4**2)), meta=AWKWARD_META)
    write_sky(sky, tmp_path / "s.fits")
    assert_meta_round_trip(read_sky(tmp_path / "s.fits").meta)
    assert_printable_cards(tmp_path / "s.fits")


@pytest.mark.parametrize("converged", [True, False])
def test_points_round_trip(tmp_path, converged):
    pts = small_points(AWKWARD_META, converged=converged)
    write_points(pts, tmp_path / "p.fits")
    back = ss.CriticalPoints(**read_points(tmp_path / "p.fits"))
    pts.save(tmp_path / "m.fits")  # the method is the same writer
    via_method = ss.CriticalPoints.load(tmp_path / "m.fits")
    for got in (back, via_method):
        for name in ("theta", "phi", "kind", "pix", "value", "nu", "grad2", "hessian", "eigenvalues", "angle",
                     "laplacian", "converged"):
            want = getattr(pts, name)
            if want is None:
                assert getattr(got, name) is None
            else:
                np.testing.assert_array_equal(getattr(got, name), want)  # float64 in FITS: bit-exact
        assert_meta_round_trip(got.meta)
    assert_printable_cards(tmp_path / "p.fits")
    empty = pts[np.zeros(len(pts), bool)]
    empty.save(tmp_path / "e.fits")
    assert len(ss.CriticalPoints.load(tmp_path / "e.fits")) == 0


@pytest.mark.parametrize("converged, n", [(True, 7), (False, 7), (True, 0)])
def test_points_file_is_the_bytes_astropy_writes(tmp_path, converged, n):
    """write_points streams its rows itself (astropy encoded the KIND text column element by
    element: 1.6 s for 480k points, 0.14 s now). The file must be, byte for byte, the one
    astropy's from_columns writes from the same columns: text, logical and vector columns,
    with and without CONVERGED, and an empty catalogue."""
    from saddlestack.io import _POINT_COLUMNS, _meta_to_header

    pts = small_points(AWKWARD_META, converged=converged)[np.arange(7) < n]
    write_points(pts, tmp_path / "ours.fits")
    hdr = fits.Header()
    _meta_to_header(hdr, pts.meta, "points")
    hdr["NPOINTS"] = (len(pts), "critical points in the catalogue")
    cols = [fits.Column(name, fmt, unit=unit or None, array=getattr(pts, name.lower()))
            for name, fmt, unit in _POINT_COLUMNS]
    if converged:
        cols.append(fits.Column("CONVERGED", "L", array=pts.converged))
    hdu = fits.BinTableHDU.from_columns(cols, header=hdr, name="POINTS")
    fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(tmp_path / "astropy.fits")
    assert (tmp_path / "ours.fits").read_bytes() == (tmp_path / "astropy.fits").read_bytes()


def test_table_writer_rejects_what_fits_cannot_hold(tmp_path):
    """Text must be ASCII and fit its width, logical columns must be booleans: each a clear
    error, and no file left behind."""
    from saddlestack.io import _write_numeric_tables

    bad = tmp_path / "bad.fits"
    with pytest.raises(InputError, match="column KIND: FITS text must be ASCII"):
        _write_numeric_tables(bad, [(fits.Header(), [("KIND", "6A", None, np.array(["saddle", "máx"]))])])
    with pytest.raises(ValueError, match="does not fit format 3A"):
        _write_numeric_tables(bad, [(fits.Header(), [("KIND", "3A", None, np.array(["saddle"]))])])
    with pytest.raises(TypeError, match="format L needs booleans"):
        _write_numeric_tables(bad, [(fits.Header(), [("OK", "L", None, np.array([1, 0]))])])
    assert not bad.exists()


def test_stack_round_trip(tmp_path):
    st = small_stack(AWKWARD_META)
    write_stack(st, tmp_path / "s.fits")
    raw = read_stack(tmp_path / "s.fits")
    assert list(raw["images"]) == ["T", "Qr", "Ur"] and raw["npix"] == 6 and raw["size"] == st.meta["size"]
    st.save(tmp_path / "m.fits")
    back = ss.Stack.load(tmp_path / "m.fits")
    assert back.fields == st.fields and back.n_points == st.n_points
    for f in st.fields:
        np.testing.assert_array_equal(back[f], st[f])
    np.testing.assert_array_equal(back.hits, st.hits)
    np.testing.assert_array_equal(back.x, st.x)
    assert_meta_round_trip({k: v for k, v in back.meta.items() if k != "size"})
    assert_printable_cards(tmp_path / "m.fits")
    with fits.open(tmp_path / "m.fits") as hdul:  # the grid in degrees, for FITS viewers
        assert hdul["QR"].header["FIELD"] == "Qr" and hdul["QR"].header["CDELT1"] == pytest.approx(0.5, rel=1e-12)


@pytest.mark.parametrize("write, make", [(write_sky, lambda m: Sky(maps=np.zeros((3, 192)), meta=m)),
                                         (write_points, small_points), (write_stack, small_stack)])
def test_bad_meta_and_existing_output(tmp_path, write, make):
    with pytest.raises(InputError, match="meta cannot be stored as JSON"):
        write(make({"bad": object()}), tmp_path / "x.fits")
    assert os.listdir(tmp_path) == []
    write(make({}), tmp_path / "x.fits")
    with pytest.raises(InputError, match="already exists; pass overwrite=True"):
        write(make({}), tmp_path / "x.fits", overwrite=False)


def test_reading_the_wrong_kind_of_file(tmp_path):
    write_sky(Sky(maps=np.zeros((3, 192))), tmp_path / "sky.fits")
    with pytest.raises(InputError, match="not a saddlestack catalogue"):
        read_points(tmp_path / "sky.fits")
    with pytest.raises(InputError, match="not a saddlestack stack"):
        read_stack(tmp_path / "sky.fits")
    with pytest.raises(InputError, match="missing.fits does not exist"):
        ss.Stack.load(tmp_path / "missing.fits")


# -- read_planck -------------------------------------------------------------------------
def test_read_planck_native_is_exact(pr3):
    sky = read_planck(pr3["path"])
    np.testing.assert_array_equal(sky.maps, expected_ring_uk(pr3["maps_k_nest"]))
    np.testing.assert_array_equal(sky.mask, ring_mask(pr3))
    assert sky.fwhm == PLANCK_NATIVE_FWHM and sky.alm is None
    meta = sky.meta
    assert (meta["method"], meta["split"], meta["release"], meta["nside"]) == ("smica", "full", "3.00", NSIDE)
    assert meta["ordering_in"] == "NESTED" and meta["coordsys"] == "GALACTIC" and meta["has_pol"]
    assert meta["polcconv_in"] == "COSMO" and meta["polcconv"] == "COSMO"
    assert meta["units"]["I_STOKES"] == "K_CMB -> uK_CMB" and meta["masks"] == ["TMASK&PMASK"]
    assert meta["fwhm_arcmin"] == pytest.approx(5.0) and meta["smoothed"] is False
    assert read_planck(pr3["path"], field_mask=False).mask is None


def test_read_planck_resmooth_matches_direct_synthesis(pr3):
    fwhm = 30 * ARCMIN
    sky = read_planck(pr3["path"], fwhm=fwhm, lmax=LMAX)
    target = beamed(pr3["alm"], fwhm)
    ref = hp.alm2map(target, NSIDE, lmax=LMAX, pol=True)
    # Measured with this seed (sims.analyse to 1e-10: 7 iterations; ducc0's LSMR took 12, same errors):
    # max|alm - target| / max|target| = 2.1e-9 (T), 9.5e-10 (E), 2.3e-9 (B) and max|map - ref| /
    # rms(ref) = 1.0e-7 (T), 1.3e-7 (Q, U): the float32 storage of the file (its pixel residual is
    # 2e-8 rms). healpy map2alm (iter=3) gave 3.6e-7..1.5e-6 and 3e-5..2.4e-4 here. Tolerances sit
    # ~5x above (1e-8, 1e-6) and fail for real mistakes: forgetting to divide by the native beam
    # (1.6e-4 on alm, 3e-3 on maps), the T beam applied to E/B (2.7e-5 on alm), a 31' target
    # (3.8e-4), a 4.9' native beam (6.2e-6).
    alm_err = np.abs(sky.alm - target).max(axis=1) / np.abs(target).max(axis=1)
    assert np.all(alm_err < 1e-8), alm_err
    map_err = np.abs(sky.maps - ref).max(axis=1) / ref.std(axis=1)
    assert np.all(map_err < 1e-6), map_err
    analysis = sky.meta["analysis"]
    assert analysis["converged"] and max(analysis["residual"].values()) < 1e-6  # float32 rounding, 2e-8
    assert sky.fwhm == fwhm and sky.lmax == LMAX
    assert sky.meta["fwhm_arcmin"] == pytest.approx(30) and sky.meta["smoothed"] is True
    assert sky.meta["native_fwhm_arcmin"] == pytest.approx(5) and sky.meta["lmax"] == LMAX
    np.testing.assert_array_equal(sky.mask, ring_mask(pr3))
    # to 1e-7, the precision of the float32 file: 5 iterations instead of 7 (measured), a_lm within
    # 1.4e-9 of the 1e-10 analysis', and the same errors against the target (2.1e-9, 9.5e-10,
    # 2.3e-9): the file's rounding, not the analysis, limits them, so the strict tolerance holds
    loose = read_planck(pr3["path"], fwhm=fwhm, lmax=LMAX, epsilon=1e-7)
    assert max(loose.meta["analysis"]["iterations"]) < min(analysis["iterations"])
    assert np.all(np.linalg.norm(loose.alm - sky.alm, axis=1) < 1e-7 * np.linalg.norm(sky.alm, axis=1))
    assert np.all(np.abs(loose.alm - target).max(axis=1) / np.abs(target).max(axis=1) < 1e-8)


def test_read_planck_default_lmax(pr3):
    # 2.5 nside: the highest band limit at which the least-squares analysis is well conditioned
    sky = read_planck(pr3["path"], fwhm=PLANCK_NATIVE_FWHM)
    assert sky.lmax == int(2.5 * NSIDE)


def test_halfdiff_is_half_the_difference(pr3, tmp_path):
    rng = np.random.default_rng(7)
    noise = (rng.standard_normal((3, NPIX)) * 1e-5).astype(np.float32)
    a = pr3["maps_k_nest"] + noise
    b = pr3["maps_k_nest"] - noise
    tm, pm = pr3["tmask"], pr3["pmask"]
    pa = write_pr3(tmp_path / "COM_CMB_IQU-smica_64_R3.00_hm1.fits", a, tm, pm)
    pb = write_pr3(tmp_path / "COM_CMB_IQU-smica_64_R3.00_hm2.fits", b, tm, pm & (rng.random(NPIX) > 0.5))
    half = read_planck_halfdiff(pa, pb)
    expected = (expected_ring_uk(a) - expected_ring_uk(b)) / 2
    np.testing.assert_array_equal(half.maps, expected)
    np.testing.assert_array_equal(half.mask, read_planck(pa).mask & read_planck(pb).mask)
    assert "half-difference" in half.meta["halfdiff"] and half.meta["product"][1].endswith("hm2")
    smooth = read_planck_halfdiff(pa, pb, fwhm=20 * ARCMIN, lmax=LMAX)
    each = [read_planck(p, fwhm=20 * ARCMIN, lmax=LMAX) for p in (pa, pb)]
    # smoothing is linear, but the iterative analysis behind it is not: each one stops when its a_lm
    # change by less than ANALYSIS_EPSILON (1e-10) of their norm, so the two orders differ by about
    # that fraction of the maps (measured: 2.6e-9 µK on maps of 285 µK). The smoothing itself (beams,
    # lmax) is checked by test_read_planck_resmooth_matches_direct_synthesis.
    scale = np.abs(each[0].maps).max()
    np.testing.assert_allclose(smooth.maps, (each[0].maps - each[1].maps) / 2, rtol=0,
                               atol=ss.sims.ANALYSIS_EPSILON * scale)


def test_halfdiff_nside_mismatch(pr3, tmp_path):
    small = hp.ud_grade(pr3["maps_k_nest"], 32, order_in="NESTED", order_out="NESTED")
    ones = np.ones(12 * 32**2, bool)
    other = write_pr3(tmp_path / "hm2.fits", small.astype(np.float32), ones, ones, nside=32)
    with pytest.raises(InputError, match="differ in Nside.*64.*32"):
        read_planck_halfdiff(pr3["path"], other)


def test_mask_file_nested_is_converted(pr3, tmp_path):
    theta, phi = hp.pix2ang(NSIDE, np.arange(NPIX), nest=True)
    common = (phi > 1.0).astype(np.float32)  # NESTED, like COM_Mask_CMB-common-Mask-Int
    path = tmp_path / "common.fits"
    hp.write_map(path, common, nest=True, column_names=["TMASK"])
    sky = read_planck(pr3["path"], mask=path)
    np.testing.assert_array_equal(sky.mask, ring_mask(pr3) & (hp.reorder(common, n2r=True) > 0.5))
    assert sky.meta["masks"] == ["TMASK&PMASK", f"file:{path}"]
    ring = hp.reorder(common, n2r=True) > 0.5
    np.testing.assert_array_equal(read_planck(pr3["path"], mask=ring, field_mask=False).mask, ring)


def test_temperature_only_healpy_file(tmp_path):
    t = hp.alm2map(gauss_alm(np.random.default_rng(5))[0], NSIDE, lmax=LMAX)
    path = tmp_path / "t.fits"
    hp.write_map(path, t * 1e-3, column_units="mK_CMB")
    sky = read_planck(path)
    np.testing.assert_array_equal(sky.T, t * 1e-3 * 1e3)
    assert np.all(sky.Q == 0) and np.all(sky.U == 0)
    assert sky.meta["has_pol"] is False and sky.mask is None and sky.meta["ordering_in"] == "RING"


def test_unit_keyword_fills_missing_tunit(pr3, tmp_path):
    path = write_pr3(tmp_path / "nounit.fits", pr3["maps_k_nest"], pr3["tmask"], pr3["pmask"], unit=None)
    np.testing.assert_array_equal(read_planck(path, unit="K_CMB").maps, expected_ring_uk(pr3["maps_k_nest"]))
    with pytest.raises(InputError, match="contradicts TUNIT"):
        read_planck(pr3["path"], unit="uK_CMB")


# -- bad input ---------------------------------------------------------------------------
@pytest.fixture
def bad_pixel_file(pr3, tmp_path):
    """The PR3 sky with UNSEEN and NaN pixels at known (RING) places; file masks all ones."""
    maps = pr3["maps_k_nest"].copy()
    ring_bad = np.array([10, 500, 20000])
    nest_bad = hp.ring2nest(NSIDE, ring_bad)
    maps[0, nest_bad[:2]] = hp.UNSEEN
    maps[1, nest_bad[2]] = np.nan
    ones = np.ones(NPIX, bool)
    return write_pr3(tmp_path / "bad.fits", maps, ones, ones), ring_bad


def test_bad_pixels_need_a_mask(bad_pixel_file):
    path, ring_bad = bad_pixel_file
    with pytest.raises(InputError, match="3 unmasked UNSEEN/NaN pixels.*Pass a mask"):
        read_planck(path, fwhm=30 * ARCMIN, lmax=LMAX)
    with pytest.raises(InputError, match="3 UNSEEN/NaN pixels"):
        read_planck(path, fwhm=30 * ARCMIN, lmax=LMAX, field_mask=False)
    mask = np.ones(NPIX, bool)
    mask[ring_bad[:2]] = False
    with pytest.raises(InputError, match="1 unmasked UNSEEN/NaN"):
        read_planck(path, fwhm=30 * ARCMIN, lmax=LMAX, mask=mask)
    mask[ring_bad] = False
    sky = read_planck(path, fwhm=30 * ARCMIN, lmax=LMAX, mask=mask)
    assert np.all(np.isfinite(sky.maps)) and sky.meta["n_bad_pixels_filled"] == 3
    native = read_planck(path, mask=mask)
    assert np.all(native.maps[:, ring_bad] == 0)


def test_missing_column(pr3, tmp_path):
    args = (pr3["maps_k_nest"], pr3["tmask"], pr3["pmask"])
    path = write_pr3(tmp_path / "nou.fits", *args, drop=("U_STOKES",))
    with pytest.raises(InputError, match="no U_STOKES column.*columns present: I_STOKES, Q_STOKES, TMASK"):
        read_planck(path)
    path = write_pr3(tmp_path / "noi.fits", *args, drop=("I_STOKES",))
    with pytest.raises(InputError, match="no I_STOKES column"):
        read_planck(path)


def test_nest_contradicting_header(pr3):
    with pytest.raises(InputError, match="NESTED vs RING"):
        read_planck(pr3["path"], nest=False)


def test_missing_ordering_needs_nest(pr3, tmp_path):
    path = write_pr3(tmp_path / "noord.fits", pr3["maps_k_nest"], pr3["tmask"], pr3["pmask"], ordering=None)
    with pytest.raises(InputError, match="no ORDERING.*nest=True or nest=False"):
        read_planck(path)
    np.testing.assert_array_equal(read_planck(path, nest=True).maps, expected_ring_uk(pr3["maps_k_nest"]))


def test_mask_of_another_nside(pr3, tmp_path):
    path = tmp_path / "mask32.fits"
    hp.write_map(path, np.ones(12 * 32**2), nest=True)
    with pytest.raises(InputError, match="Nside 32 but the maps have Nside 64"):
        read_planck(pr3["path"], mask=path)
    with pytest.raises(InputError, match=r"\(Nside 32\) but the maps have Nside 64"):
        read_planck(pr3["path"], mask=np.ones(12 * 32**2, bool))


def test_fwhm_smaller_than_native(pr3):
    with pytest.raises(InputError, match="fwhm=3 arcmin is smaller than the native 5.0 arcmin beam"):
        read_planck(pr3["path"], fwhm=3 * ARCMIN)
    with pytest.raises(InputError, match="lmax only applies"):
        read_planck(pr3["path"], lmax=100)
    with pytest.raises(InputError, match="epsilon only applies"):
        read_planck(pr3["path"], epsilon=1e-7)


def test_truncated_and_non_fits_files(pr3, tmp_path):
    data = pr3["path"].read_bytes()
    half = tmp_path / "half.fits"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="half.fits is truncated"):
        read_planck(half)
    header_cut = tmp_path / "cut.fits"
    header_cut.write_bytes(data[:4000])  # ends inside the table header
    with pytest.raises(InputError, match="cut.fits"):
        read_planck(header_cut)
    text = tmp_path / "notes.fits"
    text.write_text("not a FITS file\n" * 20)
    with pytest.raises(InputError, match="notes.fits is not a readable FITS file"):
        read_sky(text)
    with pytest.raises(InputError, match="missing.fits does not exist"):
        read_planck(tmp_path / "missing.fits")


def test_nside_not_power_of_two(tmp_path):
    nside = 48
    maps = np.zeros((3, 12 * nside**2), np.float32)
    ones = np.ones(12 * nside**2, bool)
    path = write_pr3(tmp_path / "n48.fits", maps, ones, ones, ordering="RING", nside=nside)
    with pytest.raises(InputError, match="NSIDE in the header of .*n48.fits must be a positive power of two"):
        read_planck(path)


def test_unknown_unit(pr3, tmp_path):
    path = write_pr3(tmp_path / "rj.fits", pr3["maps_k_nest"], pr3["tmask"], pr3["pmask"], unit="K_RJ")
    with pytest.raises(InputError, match="unknown unit 'K_RJ' for column I_STOKES"):
        read_planck(path)


def test_bad_pixels_is_healpys_mask_bad_or_not_finite():
    """bad_pixels against healpy.mask_bad (its definition of UNSEEN) on values at and beside
    its tolerance, NaN and inf."""
    from saddlestack.errors import bad_pixels

    u = hp.UNSEEN
    values = np.array([0.0, 1e30, u, u * (1 + 0.99e-5), u * (1 - 0.99e-5), u * (1 + 1.01e-5), u * (1 - 1.01e-5),
                       np.nan, np.inf, -np.inf, -1.6e30])
    maps = np.stack([values, values[::-1]])
    np.testing.assert_array_equal(bad_pixels(maps), hp.mask_bad(maps) | ~np.isfinite(maps))
