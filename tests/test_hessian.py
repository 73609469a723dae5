"""Exact harmonic-space derivatives against analytic Y_lm, healpy's route and sum rules."""
import healpy as hp
import numpy as np
import pytest
from scipy.special import sph_harm_y

import saddlestack as ss
from saddlestack.hessian import derivatives, evaluate, field_alm, hessian_frame


def ylm_field(lmax, terms):
    """alm of f = sum 2 Re[c Y_lm] (m > 0) or c Y_l0, and f itself as a function."""
    alm = np.zeros(hp.Alm.getsize(lmax), complex)
    for l, m, c in terms:
        alm[hp.Alm.getidx(lmax, l, m)] = c

    def f(theta, phi):
        out = np.zeros(np.broadcast(theta, phi).shape)
        for l, m, c in terms:
            y = c * sph_harm_y(l, m, theta, phi)
            out += 2 * y.real if m > 0 else y.real
        return out

    return alm, f


def finite_difference_derivatives(f, theta, phi, h=1e-4):
    """Covariant gradient and Hessian by central differences (paper section 3.1 formulas).
    Truncation error ~ h^2 l^4 f ~ 1e-5 relative for l <= 12."""
    ft = (f(theta + h, phi) - f(theta - h, phi)) / (2 * h)
    fp = (f(theta, phi + h) - f(theta, phi - h)) / (2 * h)
    ftt = (f(theta + h, phi) - 2 * f(theta, phi) + f(theta - h, phi)) / h**2
    fpp = (f(theta, phi + h) - 2 * f(theta, phi) + f(theta, phi - h)) / h**2
    ftp = (f(theta + h, phi + h) - f(theta + h, phi - h) - f(theta - h, phi + h) + f(theta - h, phi - h)) / (4 * h**2)
    s, c = np.sin(theta), np.cos(theta)
    grad = np.array([ft, fp / s])
    hess = np.array([ftt, fpp / s**2 + c / s * ft, ftp / s - c / s**2 * fp])
    return grad, hess


def test_analytic_ylm_derivatives_with_signs():
    rng = np.random.default_rng(0)
    terms = [(7, 3, 1.0 + 0.5j), (4, 0, -0.7 + 0j), (12, 11, 0.3 - 0.8j), (2, 1, 0.5j)]
    alm, f = ylm_field(12, terms)
    theta = np.arccos(rng.uniform(-0.95, 0.95, 200))
    phi = rng.uniform(0, 2 * np.pi, 200)
    value, grad, hess = evaluate(alm, theta, phi)
    g_ref, h_ref = finite_difference_derivatives(f, theta, phi)
    np.testing.assert_allclose(value, f(theta, phi), atol=1e-10)
    # 1e-5 of the field's derivative scale: the finite-difference truncation error bound.
    np.testing.assert_allclose(grad, g_ref, atol=1e-5 * np.abs(g_ref).max())
    np.testing.assert_allclose(hess, h_ref, atol=1e-5 * np.abs(h_ref).max())
    # Laplacian eigenvalue: each term is an eigenfunction, -l(l+1).
    single, fs = ylm_field(12, [(7, 3, 1.0 + 0.5j)])
    _, _, h = evaluate(single, theta, phi)
    np.testing.assert_allclose(h[0] + h[1], -56 * fs(theta, phi), atol=1e-9)


def test_grid_derivatives_match_pointwise_evaluation():
    alm, _ = ylm_field(12, [(7, 3, 1.0 + 0.5j), (9, 2, -0.4 + 0.1j)])
    d = derivatives(alm, 16)
    theta, phi = hp.pix2ang(16, np.arange(hp.nside2npix(16)))
    value, grad, hess = evaluate(alm, theta, phi)
    # Two different ducc0 transforms of the same alm: agreement to their 1e-10 accuracy.
    np.testing.assert_allclose(d.value, value, atol=1e-10)
    np.testing.assert_allclose(d.grad, grad, atol=1e-9)
    np.testing.assert_allclose(d.hessian, hess, atol=1e-8)


def spin_route(alm, nside):
    """∇f and H from ducc0's spin-1 and spin-2 syntheses on every ring (the other route)."""
    import ducc0

    lmax = hp.Alm.getlmax(alm.size)
    ell = np.arange(lmax + 1.0)
    info = ducc0.healpix.Healpix_Base(nside, "RING").sht_info()
    common = dict(lmax=lmax, nthreads=1, **info)
    npix = hp.nside2npix(nside)
    grad, traceless, lap = np.empty((2, npix)), np.empty((2, npix)), np.empty((1, npix))
    ducc0.sht.synthesis(alm=hp.almxfl(alm, np.sqrt(ell * (ell + 1)))[None], map=grad, spin=1, mode="GRAD_ONLY",
                        **common)
    s2 = -np.sqrt(np.maximum((ell - 1) * ell * (ell + 1) * (ell + 2), 0))
    ducc0.sht.synthesis(alm=hp.almxfl(alm, s2)[None], map=traceless, spin=2, mode="GRAD_ONLY", **common)
    ducc0.sht.synthesis(alm=hp.almxfl(alm, -ell * (ell + 1))[None], map=lap, spin=0, **common)
    re, im = traceless
    return grad, np.array([0.5 * (lap[0] + re), 0.5 * (lap[0] - re), 0.5 * im])


@pytest.mark.parametrize("block, polar_sin, chunk", [(256, 0.05, None), (37, 0.05, 7), (37, 0.0, None)])
def test_legendre_route_matches_spin_syntheses(scalar_spectra, monkeypatch, block, polar_sin, chunk):
    """The grid derivatives' Legendre route (sin θ ∂_θ recursion in ℓ, ring factors 1/sin²θ)
    against the spin-weighted syntheses, on every pixel of an Nside 64 simulation.

    Block 37 cuts the rings into uneven blocks (one ends next to the equator ring); polar_sin 0
    takes the Legendre route on the polar rings too. Both routes are exact to rounding: they
    differ by at most 4e-13 of each map's maximum here, with or without the spin rings (at
    Nside 1024 the division by sin²θ costs 2e-11 on the first ring, hence POLAR_SIN), so 1e-12
    bounds rounding; a wrong sign or factor in any term would be O(1). Chunk 7: the in-place
    Hessian assembly of the polar rings' 48 pixels over several chunks and a partial one."""
    if chunk is not None:
        monkeypatch.setattr(ss.hessian, "_ASSEMBLY_CHUNK", chunk)
    monkeypatch.setattr("saddlestack._legendre.RING_BLOCK", block)
    monkeypatch.setattr(ss.hessian, "POLAR_SIN", polar_sin)
    nside = 64
    sky = ss.simulate_sky(scalar_spectra, nside, fwhm=np.radians(1.0), rng=5, lmax=3 * nside - 1)
    d = derivatives(sky)
    grad, hess = spin_route(sky.alm[0], nside)
    tol = 1e-12
    np.testing.assert_allclose(d.value, hp.alm2map(sky.alm[0], nside), atol=1e-12 * np.abs(d.value).max())
    for k in range(2):
        np.testing.assert_allclose(d.grad[k], grad[k], atol=tol * np.abs(grad[k]).max())
    for k in range(3):
        np.testing.assert_allclose(d.hessian[k], hess[k], atol=tol * np.abs(hess[k]).max())


def test_agrees_with_healpy_successive_derivatives(scalar_spectra):
    """healpy's route (alm2map_der1, re-analyse, alm2map_der1 again) on a smooth map.

    That route is approximate: d_theta f and d_phi f / sin(theta) are components of a spin-1
    field, not band-limited spin-0 maps, so re-analysing them is inexact, worst near the
    poles. Away from the polar caps (|cos theta| < 0.8) it agrees with the exact route to
    ~1e-3 of the rms for H_tt (its worst component); we allow 5e-3."""
    nside, lmax = 64, 64
    sky = ss.simulate_sky(scalar_spectra, nside, fwhm=np.radians(2.0), rng=4, lmax=lmax)
    d = derivatives(sky)
    _, gt, gp = hp.alm2map_der1(sky.alm[0], nside, lmax=lmax)
    big = 3 * nside - 1
    _, gtt, gtp = hp.alm2map_der1(hp.map2alm(gt, lmax=big, iter=10), nside, lmax=big)
    _, gpt, gpp = hp.alm2map_der1(hp.map2alm(gp, lmax=big, iter=10), nside, lmax=big)
    theta, _ = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)))
    cot = np.cos(theta) / np.sin(theta)
    band = np.abs(np.cos(theta)) < 0.8
    refs = {"g_theta": (d.grad[0], gt), "g_phi": (d.grad[1], gp), "H_tt": (d.hessian[0], gtt),
            "H_pp": (d.hessian[1], gpp + cot * gt), "H_tp": (d.hessian[2], gpt),
            "H_tp (other order)": (d.hessian[2], gtp - cot * gp)}
    for name, (ours, ref) in refs.items():
        rel = np.sqrt(np.mean((ours - ref)[band] ** 2) / np.mean(ref[band] ** 2))
        assert rel < 5e-3, (name, rel)
    # First derivatives are a single exact transform in both routes: round-off only.
    np.testing.assert_allclose(d.grad, np.array([gt, gp]), atol=1e-10 * np.abs(gt).max())


def test_sum_rules_on_a_simulation(scalar_spectra):
    nside, lmax = 128, 256
    sky = ss.simulate_sky(scalar_spectra, nside, fwhm=np.radians(0.5), rng=8, lmax=lmax)
    d = derivatives(sky)
    cl = hp.alm2cl(sky.alm[0])
    ell = np.arange(lmax + 1)
    w = (2 * ell + 1) / (4 * np.pi)
    # Exact for this realisation (Parseval on the sphere); the residual is HEALPix quadrature
    # error of a band-2*lmax integrand, < 1e-3 here.
    assert d.grad2.mean() == pytest.approx(np.sum(w * ell * (ell + 1) * cl), rel=1e-3)
    assert np.mean(d.laplacian**2) == pytest.approx(np.sum(w * (ell * (ell + 1)) ** 2 * cl), rel=1e-3)
    eps2 = (d.hessian[0] - d.hessian[1]) ** 2 + 4 * d.hessian[2] ** 2
    assert eps2.mean() == pytest.approx(np.sum(w * (ell - 1) * ell * (ell + 1) * (ell + 2) * cl), rel=1e-3)
    # Against the input spectrum: cosmic variance of the l(l+1)-weighted sum, ~2/sqrt(N_modes
    # near the peak) ~ 1%; allow 5%.
    th = scalar_spectra.with_beam(np.radians(0.5)).truncated(lmax)
    assert d.grad2.mean() == pytest.approx(np.sum(w * ell * (ell + 1) * th.tt), rel=0.05)


def test_e_field_from_polarisation(scalar_spectra):
    sky = ss.simulate_sky(scalar_spectra, 32, fwhm=np.radians(2.0), rng=1, lmax=64)
    e = derivatives(sky, field="E")
    direct = derivatives(sky.alm[1], 32)
    np.testing.assert_array_equal(e.hessian, direct.hessian)
    assert e.field == "E"
    # Without stored alm, E and B are re-derived from the Q, U maps alone (sims.analyse, to 1e-10;
    # the sky is band-limited at 2 nside). Measured: rms 1.4e-13 (E), 1.8e-12 (B) of the field's,
    # Hessians within 1.4e-12 and 1.3e-11 of their largest; 1e-9 leaves room for thread orders and
    # is far below healpy's map2alm (iter=3) here: rms 3.8e-6 (E), 5.9e-5 (B).
    bare = ss.Sky(maps=sky.maps, fwhm=sky.fwhm)
    for field, row in (("E", 1), ("B", 2)):
        exact = derivatives(sky.alm[row], 32)
        again = derivatives(bare, field=field, lmax=64)
        assert np.sqrt(np.mean((again.value - exact.value) ** 2)) < 1e-9 * exact.value.std(), field
        assert np.abs(again.hessian - exact.hessian).max() < 1e-9 * np.abs(exact.hessian).max(), field


def test_hessian_frame_orientation_rule():
    rng = np.random.default_rng(2)
    psi = rng.uniform(-np.pi / 2, np.pi / 2, 500)
    lam = np.sort(rng.normal(size=(500, 2)), axis=1)[:, ::-1]  # lam+ >= lam-
    c, s = np.cos(psi), np.sin(psi)
    # H = R(psi) diag(lam+, lam-) R(psi)^T, R rotating e_theta towards e_phi.
    h = np.stack([lam[:, 0] * c * c + lam[:, 1] * s * s, lam[:, 0] * s * s + lam[:, 1] * c * c,
                  (lam[:, 0] - lam[:, 1]) * c * s], axis=1)
    eig, angle = hessian_frame(h)
    # 1e-12: closed-form eigenvalues of O(1) entries, rounding only. 1e-9 for the angle:
    # arctan2 of differences, ill-conditioned where the sampled λ₊ ≈ λ₋.
    np.testing.assert_allclose(eig, lam, atol=1e-12)
    np.testing.assert_allclose(angle, psi, atol=1e-9)
    # Rotating the frame by the angle diagonalises H with H_xx - H_yy >= 0.
    hxx = h[:, 0] * c * c + 2 * h[:, 2] * c * s + h[:, 1] * s * s
    hyy = h[:, 0] * s * s - 2 * h[:, 2] * c * s + h[:, 1] * c * c
    hxy = (h[:, 1] - h[:, 0]) * c * s + h[:, 2] * (c * c - s * s)
    assert np.all(hxx - hyy >= -1e-12)  # rounding of O(1) products
    np.testing.assert_allclose(hxy, 0, atol=1e-12)


def test_truncation_matches_healpy_resize_alm():
    rng = np.random.default_rng(3)
    have, lmax = 40, 17
    alm = rng.normal(size=hp.Alm.getsize(have)) + 1j * rng.normal(size=hp.Alm.getsize(have))
    # A copy of coefficients: bit-identical.
    np.testing.assert_array_equal(field_alm(alm, lmax=lmax), hp.resize_alm(alm, have, have, lmax, lmax))
    np.testing.assert_array_equal(field_alm(alm, lmax=have), alm)


def test_bad_input(scalar_spectra):
    sky = ss.simulate_sky(scalar_spectra, 16, fwhm=np.radians(3.0), rng=1, lmax=32)
    with pytest.raises(ss.InputError, match="unknown field"):
        derivatives(sky, field="X")
    with pytest.raises(ss.InputError, match="nside is required"):
        derivatives(sky.alm[0])
    with pytest.raises(ss.InputError, match="lmax"):
        derivatives(sky, lmax=100)
    t_only = ss.Sky(maps=np.stack([sky.maps[0], 0 * sky.maps[0], 0 * sky.maps[0]]), meta={"has_pol": False})
    with pytest.raises(ss.InputError, match="temperature-only"):
        derivatives(t_only, field="E")
    nan = sky.maps.copy()
    nan[0, 5] = np.nan
    with pytest.raises(ss.InputError, match="UNSEEN/NaN"):
        derivatives(ss.Sky(maps=nan))
