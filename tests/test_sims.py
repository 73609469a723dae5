"""Simulated skies: spectra within cosmic variance, B modes, birefringence, noise, seeds."""
import healpy as hp
import numpy as np
import pytest

import saddlestack as ss
from conftest import amplitude_fit, band_chi2, chi2_ok

NSIDE = 128
LMAX = 2 * NSIDE  # map2alm with iterations is accurate to ~1e-6 here, far below cosmic variance
FWHM = np.radians(30 / 60)


def measured_cls(sky):
    """All six spectra of the *maps* (not the stored alm), from an independent analysis."""
    alm = hp.map2alm(sky.maps, lmax=LMAX, iter=3, pol=True)
    return hp.alm2cl(alm)  # TT, EE, BB, TE, EB, TB


def check_spectrum(measured, cxx, cyy, cxy, lmin=2):
    """Band χ² of a measured cross-spectrum against theory with Gaussian cosmic variance
    var(Ĉ^XY_l) = (C^XX C^YY + (C^XY)^2) / (2l+1) on the full sky."""
    ell = np.arange(LMAX + 1)
    var = (cxx * cyy + cxy**2) / (2 * ell + 1)
    chi2, dof = band_chi2(measured, cxy, var, lmin, LMAX - 7)
    assert chi2_ok(chi2, dof), (chi2, dof)
    if np.any(cxy[lmin:] != 0):
        # Overall amplitude within 5 sigma (~0.55% for TT at lmax=256): catches a few-per-cent
        # normalisation error that the band chi2 alone would let through.
        amp, err = amplitude_fit(measured, cxy, var, lmin, LMAX)
        assert abs(amp - 1) < 5 * err, (amp, err)


def beamed(spec):
    return spec.with_beam(FWHM).truncated(LMAX)


def test_scalar_sky_matches_input_spectra(scalar_spectra):
    sky = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=1, lmax=LMAX)
    th = beamed(scalar_spectra)
    tt, ee, bb, te, eb, tb = measured_cls(sky)
    check_spectrum(tt, th.tt, th.tt, th.tt)
    check_spectrum(ee, th.ee, th.ee, th.ee)
    check_spectrum(te, th.tt, th.ee, th.te)
    check_spectrum(bb, th.bb, th.bb, th.bb)
    # Parity-even sky: TB and EB consistent with zero.
    check_spectrum(tb, th.tt, th.bb, np.zeros(LMAX + 1))
    assert sky.maps.shape == (3, 12 * NSIDE**2) and sky.fwhm == FWHM
    assert sky.lmax == LMAX and sky.meta["seed"] == 1


def test_stored_alm_are_the_maps(scalar_spectra):
    sky = ss.simulate_sky(scalar_spectra, 64, fwhm=FWHM, rng=3, lmax=128)
    # healpy's own synthesis of the stored alm reproduces the maps to round-off (1e-9 µK).
    np.testing.assert_allclose(hp.alm2map(sky.alm, 64, pol=True), sky.maps, atol=1e-9)


def test_t_map_is_the_derivatives_value_bit_for_bit(scalar_spectra):
    """The pipelines take a simulated sky's T map from its derivative transforms (one spin-0
    synthesis fewer): that is only honest if both are the same numbers. They are the same
    ducc0 calls on the same ring blocks, so the comparison is exact, not to a tolerance; the
    combined route must also give every map, coefficient and derivative of the separate one."""
    from saddlestack.pipeline import simulate_with_derivatives
    from saddlestack.sky import sky_fingerprint

    kw = dict(fwhm=FWHM, rng=8, lmax=150, alpha=0.01, pol_noise=2.0)
    sky = ss.simulate_sky(scalar_spectra, 64, **kw)
    d = ss.derivatives(sky)
    np.testing.assert_array_equal(sky.maps[0], d.value)
    both, d2 = simulate_with_derivatives(scalar_spectra, 64, **kw)
    np.testing.assert_array_equal(both.maps, sky.maps)
    np.testing.assert_array_equal(both.alm, sky.alm)
    for name in ("value", "grad", "hessian"):
        np.testing.assert_array_equal(getattr(d2, name), getattr(d, name))
    assert d2.field == "T" and d2.lmax == d.lmax and np.shares_memory(d2.value, both.maps)
    assert sky_fingerprint(both) == sky_fingerprint(sky)


def test_polarization_later_fills_the_same_maps(scalar_spectra):
    """The main job synthesises Q, U beside the search in T (simulate_with_derivatives with
    defer_polarization): the sky it returns has Q, U zero until fill() has run, and then every
    map, coefficient and derivative of the direct route, bit for bit."""
    from saddlestack.pipeline import simulate_with_derivatives

    kw = dict(fwhm=FWHM, rng=8, lmax=150, alpha=0.01, pol_noise=2.0)
    sky, d = simulate_with_derivatives(scalar_spectra, 64, **kw)
    later, d2, fill = simulate_with_derivatives(scalar_spectra, 64, defer_polarization=True, **kw)
    assert not later.maps[1:].any()
    np.testing.assert_array_equal(later.maps[0], sky.maps[0])
    fill()
    np.testing.assert_array_equal(later.maps, sky.maps)
    np.testing.assert_array_equal(later.alm, sky.alm)
    for name in ("value", "grad", "hessian"):
        np.testing.assert_array_equal(getattr(d2, name), getattr(d, name))
    assert np.shares_memory(d2.value, later.maps)
    with pytest.raises(ss.InputError, match=r"t_map has shape \(3072,\), not \(49152,\)"):
        ss.sims.polarization_later(sky.alm, 64, fwhm=FWHM, meta={}, t_map=np.zeros(3072))


def test_polarization_chunks_shared_by_threads(scalar_spectra, monkeypatch):
    """The Q, U synthesis in ring chunks (from Nside 2048 the main thread joins the background
    one when the search ends): the chunks cover every ring once; two threads calling it at once
    share them and give the maps of the same chunks done in turn bit for bit, each returning only
    when every chunk is done; a chunk's error reaches both callers."""
    import threading

    import ducc0

    from saddlestack._legendre import ring_info
    from saddlestack.sims import POL_CHUNKS, _pol_chunk_count, _pol_chunk_rings, _PolarizationChunks

    assert _pol_chunk_count(1024) == 1 and _pol_chunk_count(2048) == POL_CHUNKS
    for nside in (1, 2, 64, 256):
        chunks = _pol_chunk_rings(nside, POL_CHUNKS)
        rings = np.concatenate(chunks)
        assert np.array_equal(np.sort(rings), np.arange(4 * nside - 1)), nside
        assert len(chunks) == min(POL_CHUNKS, 2 * nside)
    sizes = [ring_info(256)["nphi"][c].sum() for c in _pol_chunk_rings(256, POL_CHUNKS)]
    assert max(sizes) < 1.3 * 12 * 256**2 / POL_CHUNKS  # about equal pixel counts

    kw = dict(fwhm=FWHM, rng=5, lmax=150)
    sky = ss.simulate_sky(scalar_spectra, 64, **kw)
    # the reference: the same 16 chunks, one after the other in this thread (one call over all
    # rings differs in the last bits, ~1e-15 of the rms: ducc0 groups the rings it is given)
    ref = sky.maps.copy()
    ref[1:] = 0
    _PolarizationChunks(sky.alm, 64, ref, 1, POL_CHUNKS)()
    np.testing.assert_allclose(ref, sky.maps, rtol=0, atol=1e-12 * np.abs(sky.maps[1:]).max())
    later, _ = ss.sims.polarization_later(sky.alm, 64, fwhm=FWHM, meta={}, t_map=sky.maps[0], nthreads=1)
    fill = _PolarizationChunks(sky.alm, 64, later.maps, 1, POL_CHUNKS)
    who, returned = [], []
    real = ducc0.sht.synthesis

    def spy(**kwargs):
        who.append(threading.current_thread().name)
        threading.Event().wait(0.002)  # (so that both threads get chunks)
        return real(**kwargs)

    monkeypatch.setattr(ducc0.sht, "synthesis", spy)

    def call():
        fill()
        returned.append(later.maps[1:].copy())

    threads = [threading.Thread(target=call, name=f"t{i}") for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(set(who)) == ["t0", "t1"] and len(who) == POL_CHUNKS
    np.testing.assert_array_equal(later.maps, ref)
    for maps in returned:  # each caller saw the finished maps
        np.testing.assert_array_equal(maps, ref[1:])

    def boom(**kwargs):
        raise RuntimeError("chunk failed")

    monkeypatch.setattr(ducc0.sht, "synthesis", boom)
    fill = _PolarizationChunks(sky.alm, 64, later.maps.copy(), 1, POL_CHUNKS)
    errors = []

    def failing():
        try:
            fill()
        except RuntimeError as exc:
            errors.append(str(exc))

    threads = [threading.Thread(target=failing) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == ["chunk failed"] * 2


def test_t_map_with_uneven_ring_blocks(scalar_spectra, monkeypatch):
    """The same with blocks of 37 rings (one ends next to the equator ring)."""
    monkeypatch.setattr("saddlestack._legendre.RING_BLOCK", 37)
    sky = ss.simulate_sky(scalar_spectra, 64, fwhm=FWHM, rng=8, lmax=150)
    np.testing.assert_array_equal(sky.maps[0], ss.derivatives(sky).value)
    # and it is the synthesis: healpy's of the same alm to round-off (1e-9 µK, as above)
    np.testing.assert_allclose(sky.maps[0], hp.alm2map(sky.alm[0], 64), atol=1e-9)


def test_sky_from_alm_refuses_a_t_map_of_another_grid(scalar_spectra):
    alm, meta = ss.sims.simulate_alm(scalar_spectra, 32, fwhm=FWHM, rng=1, lmax=64)
    with pytest.raises(ss.InputError, match=r"t_map has shape \(3072,\), not \(12288,\)"):
        ss.sims.sky_from_alm(alm, 32, fwhm=FWHM, meta=meta, t_map=np.zeros(12 * 16**2))
    with pytest.raises(ss.InputError, match="alm must be"):
        ss.sims.sky_from_alm(alm[:1], 32, fwhm=FWHM, meta=meta)


@pytest.mark.parametrize("which", ["vector", "tensor"])
def test_vector_tensor_b_modes(which, vector_spectra, tensor_spectra):
    spec = vector_spectra if which == "vector" else tensor_spectra
    sky = ss.simulate_sky(spec, NSIDE, fwhm=FWHM, rng=11, lmax=LMAX)
    th = beamed(spec)
    tt, ee, bb, te, eb, tb = measured_cls(sky)
    check_spectrum(bb, th.bb, th.bb, th.bb)
    check_spectrum(tt, th.tt, th.tt, th.tt)
    # The B-mode power is really there: several times its cosmic-variance error at l < 150.
    sl = slice(2, 150)
    assert bb[sl].sum() > 0.5 * th.bb[sl].sum()


def test_birefringence_tb_eb(scalar_spectra):
    alpha = np.radians(10.0)
    sky = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=5, lmax=LMAX, alpha=alpha)
    th = beamed(scalar_spectra)
    tt, ee, bb, te, eb, tb = measured_cls(sky)
    expected_tb = th.te * np.sin(2 * alpha)
    expected_eb = 0.5 * (th.ee - th.bb) * np.sin(4 * alpha)
    rot = beamed(scalar_spectra.rotated(alpha))
    check_spectrum(tb, rot.tt, rot.bb, expected_tb)
    check_spectrum(eb, rot.ee, rot.bb, expected_eb)
    check_spectrum(te, rot.tt, rot.ee, th.te * np.cos(2 * alpha))
    # The same seed without rotation gives the same temperature: rotation acts on E, B only.
    plain = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=5, lmax=LMAX)
    np.testing.assert_array_equal(plain.maps[0], sky.maps[0])
    # And Q + iU is the unrotated one times e^{2i alpha} (1e-9: synthesis round-off).
    p0 = plain.maps[1] + 1j * plain.maps[2]
    np.testing.assert_allclose(sky.maps[1] + 1j * sky.maps[2], p0 * np.exp(2j * alpha), atol=1e-9)


def test_noise_level(scalar_spectra):
    noise = 40.0  # µK arcmin
    clean = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=9, lmax=LMAX)
    noisy = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=9, lmax=LMAX, pol_noise=noise)
    # The signal realisation does not depend on the noise: T is identical.
    np.testing.assert_array_equal(clean.maps[0], noisy.maps[0])
    diff = noisy.maps - clean.maps
    n_ell = np.radians(noise / 60) ** 2
    cl = hp.alm2cl(hp.map2alm(diff, lmax=LMAX, iter=3, pol=True))
    ell = np.arange(2, LMAX + 1)
    nmodes = (2 * ell + 1).sum()
    # Mean white-noise power over l = 2..lmax: relative error sqrt(2/nmodes) ~ 0.6%; allow 5 sigma.
    for spec in (cl[1], cl[2]):
        measured = np.sum((2 * ell + 1) * spec[2:]) / nmodes
        assert measured == pytest.approx(n_ell, rel=5 * np.sqrt(2 / nmodes))
    # Pixel variance of band-limited white noise: sum_l (2l+1)/(4 pi) N_l.
    var = n_ell * nmodes / (4 * np.pi)
    assert diff[1].var() == pytest.approx(var, rel=5 * np.sqrt(2 / nmodes))
    assert np.all(diff[0] == 0)


def test_seeds_are_reproducible(scalar_spectra):
    a = ss.simulate_sky(scalar_spectra, 32, fwhm=FWHM, rng=123, lmax=64)
    b = ss.simulate_sky(scalar_spectra, 32, fwhm=FWHM, rng=np.random.default_rng(123), lmax=64)
    c = ss.simulate_sky(scalar_spectra, 32, fwhm=FWHM, rng=124, lmax=64)
    np.testing.assert_array_equal(a.maps, b.maps)
    assert not np.allclose(a.maps, c.maps)


def test_pixwin_applied(scalar_spectra, monkeypatch):
    # healpy fetches pixel windows over the network; a stand-in window checks the plumbing:
    # T alm scale by w_T(l), E/B by w_P(l).
    ell = np.arange(65.0)
    fake_t, fake_p = 1 - ell / 200, 1 - ell / 300
    monkeypatch.setattr(hp, "pixwin", lambda nside, pol, lmax, datapath=None: (fake_t[: lmax + 1], fake_p[: lmax + 1]))
    a = ss.simulate_sky(scalar_spectra, 32, fwhm=FWHM, rng=2, lmax=64)
    b = ss.simulate_sky(scalar_spectra, 32, fwhm=FWHM, rng=2, lmax=64, pixwin=True)
    idx = hp.Alm.getidx(64, 50, 3)
    assert (b.alm[0, idx] / a.alm[0, idx]).real == pytest.approx(fake_t[50], rel=1e-12)
    assert (b.alm[1, idx] / a.alm[1, idx]).real == pytest.approx(fake_p[50], rel=1e-12)
    assert b.meta["pixwin"] is True


def test_pixwin_unavailable_is_a_named_error(scalar_spectra, monkeypatch):
    def offline(*args, **kwargs):
        raise OSError("no network")

    monkeypatch.setattr(hp, "pixwin", offline)
    with pytest.raises(ss.InputError, match="pixel window"):
        ss.simulate_sky(scalar_spectra, 32, fwhm=FWHM, rng=2, lmax=64, pixwin=True)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"nside": 100}, "power of two"),
        ({"nside": 0}, "power of two"),
        ({"pol_noise": -1.0}, "pol_noise"),
        ({"fwhm": -0.01}, "fwhm"),
        ({"fwhm": 10.0}, "absurd"),
        ({"lmax": 5000}, "lmax"),
        ({"alpha": 3.0}, "alpha"),
    ],
)
def test_bad_simulation_input(kwargs, match, scalar_spectra):
    args = {"nside": 32, "fwhm": FWHM, "rng": 0}
    args.update(kwargs)
    nside = args.pop("nside")
    with pytest.raises(ss.InputError, match=match):
        ss.simulate_sky(scalar_spectra, nside, **args)


def test_bad_spectra_type():
    with pytest.raises(ss.InputError, match="Spectra"):
        ss.simulate_sky(np.ones((4, 100)), 32, fwhm=FWHM)


def test_analyse_recovers_band_limited_alm(scalar_spectra, caplog):
    """sims.analyse inverts synthesize: a sky band-limited at 2.5 nside, whose a_lm are known,
    comes back to the analysis tolerance; healpy map2alm (iter=3), the old path, is compared."""
    nside = 32
    lmax = int(ss.sims.ANALYSIS_LMAX_PER_NSIDE * nside)  # 80
    sky = ss.simulate_sky(scalar_spectra, nside, fwhm=np.radians(1.0), rng=7, lmax=lmax)
    alm, info = ss.sims.analyse(sky.maps, lmax)
    err = np.abs(alm - sky.alm).max(axis=1) / np.abs(sky.alm).max(axis=1)
    # Measured: 6e-12, 6e-13, 2e-11 (T, E, B) for epsilon 1e-10 (ducc0's LSMR, used before: 5e-11,
    # 5e-12, 2e-10); healpy's map2alm (iter=3) gives 8e-5, 1.4e-4, 9.5e-4 here. 1e-8 leaves room
    # for other thread orders and is 1e4x below healpy.
    assert np.all(err < 1e-8), err
    assert info["converged"] and max(info["residual"].values()) < 1e-8, info
    healpy_err = np.abs(hp.map2alm(sky.maps, lmax=lmax, iter=3, pol=True) - sky.alm).max(axis=1)
    assert np.all(healpy_err / np.abs(sky.alm).max(axis=1) > 10 * err)
    t_alm, t_info = ss.sims.analyse(sky.maps[0], lmax)  # one spin-0 map
    np.testing.assert_allclose(t_alm, alm[0], rtol=0, atol=1e-8 * np.abs(alm[0]).max())
    assert set(t_info["residual"]) == {"T"}
    eb_alm, eb_info = ss.sims.analyse(sky.maps[1:], lmax)  # Q, U alone: the spin-2 transform
    np.testing.assert_allclose(eb_alm, alm[1:], rtol=0, atol=1e-8 * np.abs(alm[1:]).max())
    assert set(eb_info["residual"]) == {"Q", "U"} and len(eb_info["iterations"]) == 1
    with caplog.at_level("WARNING", logger="saddlestack.sims"):
        ss.sims.analyse(sky.maps[0], 3 * nside - 1, maxiter=5)
    assert "ill determined" in caplog.text and "did not reach" in caplog.text
    with pytest.raises(ss.InputError, match="lmax must be an integer in 0..95"):
        ss.sims.analyse(sky.maps, 96)


def test_analyse_stops_at_its_accuracy_on_a_map_that_is_not_band_limited(scalar_spectra):
    """A sky with power to 3 nside - 1 analysed to 2.5 nside: the residual never vanishes, so the
    stopping rule is the a_lm's own change. Against a 1e-13 analysis, epsilon 1e-6 and 1e-9 land
    within that fraction of the a_lm (measured: at most 8.5e-8 in 7-8 iterations and 1.0e-10 in
    10-11, against 14-15 for 1e-13; the rule stops when the change is below epsilon, and the
    error left is a fraction of the last change)."""
    nside = 32
    sky = ss.simulate_sky(scalar_spectra, nside, fwhm=np.radians(1.0), rng=3, lmax=3 * nside - 1)
    best, info = ss.sims.analyse(sky.maps, 80, epsilon=1e-13)
    assert info["converged"] and info["residual"]["T"] > 1e-4  # the power above 80 stays
    # the residual the iterations keep is the one a synthesis gives (measured: equal to 1e-15 here;
    # on a band-limited map, whose residual is 1e-11, within 3e-7 of it, rounding of the synthesis);
    # 1e-9 allows for other thread orders
    back = ss.sims.synthesize(best, nside)
    true = np.sqrt(np.mean((sky.maps - back) ** 2, axis=1) / np.mean(sky.maps ** 2, axis=1))
    np.testing.assert_allclose([info["residual"][k] for k in "TQU"], true, rtol=1e-9)
    for eps in (1e-6, 1e-9):
        alm, loose = ss.sims.analyse(sky.maps, 80, epsilon=eps)
        err = np.linalg.norm(alm - best, axis=1) / np.linalg.norm(best, axis=1)
        assert np.all(err < eps), (eps, err)
        assert loose["converged"] and max(loose["iterations"]) < min(info["iterations"])
    for bad in (0, 1.5, "1e-6"):
        with pytest.raises(ss.InputError, match="epsilon must be"):
            ss.sims.analyse(sky.maps, 80, epsilon=bad)
    with pytest.raises(ss.InputError, match="maxiter must be"):
        ss.sims.analyse(sky.maps, 80, maxiter=0)


def test_correlated_alm_kernel_is_the_per_ell_formula():
    """The simulation's mixing kernel against the formula written with healpy's (ℓ, m) index
    lists: out = b_ℓ L_ℓ z per coefficient, in numpy's order of operations, so bit for bit."""
    from saddlestack._alm_kernels import correlated_alm

    lmax = 37
    rng = np.random.default_rng(4)
    nalm = (lmax + 1) * (lmax + 2) // 2
    chol = rng.normal(size=(6, lmax + 1))
    z = [rng.normal(size=nalm) + 1j * rng.normal(size=nalm) for _ in range(3)]
    bt, bp = rng.uniform(size=lmax + 1), rng.uniform(size=lmax + 1)
    out = np.empty((3, nalm), complex)
    correlated_alm(chol, z[0], z[1], z[2], bt, bp, out)
    ell = hp.Alm.getlm(lmax)[0]
    np.testing.assert_array_equal(out[0], chol[0][ell] * z[0] * bt[ell])
    np.testing.assert_array_equal(out[1], (chol[1][ell] * z[0] + chol[2][ell] * z[1]) * bp[ell])
    np.testing.assert_array_equal(out[2], (chol[3][ell] * z[0] + chol[4][ell] * z[1] + chol[5][ell] * z[2]) * bp[ell])
