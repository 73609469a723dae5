"""Birefringence from stacks (ss.birefringence): Fisher bound, templates, fits, weights, CLI."""
import json
import math

import healpy as hp
import numpy as np
import pytest

import saddlestack as ss
from saddlestack import birefringence as bf
from saddlestack import stacking
from saddlestack.errors import InputError

FWHM = math.radians(10 / 60)
DEG = math.pi / 180


def _flat_spectra(lmax, tt=100.0, te=2.0, ee=1.0, bb=0.0):
    one = np.ones(lmax + 1)
    return ss.Spectra(ell=np.arange(lmax + 1), tt=tt * one, ee=ee * one, bb=bb * one, te=te * one)


# -- Fisher bound ----------------------------------------------------------------------------------
def test_tb_signal_to_noise_matches_closed_form():
    # Constant spectra, no beam: (S/N)² = Σ_{ℓ=2}^{L} (2ℓ+1) TE² sin²2α / (TT N) = ((L+1)² − 4) TE² sin²2α/(TT N).
    lmax, noise, alpha = 500, 20.0, 0.01
    spec = _flat_spectra(lmax)
    n_ell = (noise * bf.ARCMIN) ** 2
    expected = math.sqrt(((lmax + 1) ** 2 - 4) * 4.0 * math.sin(2 * alpha) ** 2 / (100.0 * n_ell))
    got = bf.cl_signal_to_noise(spec, alpha, pol_noise=noise, fwhm=0.0, lmax=lmax)
    assert got == pytest.approx(expected, rel=1e-12)  # the same sum in closed form: rounding only
    half = bf.cl_signal_to_noise(spec, alpha, pol_noise=noise, fwhm=0.0, lmax=lmax, fsky=0.25)
    assert half == pytest.approx(0.5 * expected, rel=1e-12)  # S/N ∝ √f_sky exactly


def test_tb_eb_signal_to_noise_is_the_full_gaussian_fisher(scalar_spectra):
    # Independent route: F = Σ (2ℓ+1)/2 Tr[C⁻¹ ∂C C⁻¹ ∂C] of the 3x3 T,E,B covariance with noise,
    # ∂C/∂α by a central difference of Spectra.rotated; S/N = α √F for small α.
    lmax, noise, alpha = 700, 10.0, 1e-4
    sn = bf.cl_signal_to_noise(scalar_spectra, alpha, pol_noise=noise, fwhm=FWHM, lmax=lmax, include_eb=True)
    _, bp = hp.gauss_beam(FWHM, lmax=lmax, pol=True)[:, :2].T
    n_ell = (noise * bf.ARCMIN) ** 2 / bp**2

    def cov(spec):
        c = np.zeros((lmax + 1, 3, 3))
        for (i, j), name in {(0, 0): "tt", (1, 1): "ee", (2, 2): "bb", (0, 1): "te", (0, 2): "tb",
                             (1, 2): "eb"}.items():
            c[:, i, j] = c[:, j, i] = getattr(spec, name)[: lmax + 1]
        return c

    h = 1e-3
    dc = (cov(scalar_spectra.rotated(h)) - cov(scalar_spectra.rotated(-h))) / (2 * h)
    c = cov(scalar_spectra)
    c[:, 1, 1] += n_ell
    c[:, 2, 2] += n_ell
    ell = np.arange(2, lmax + 1)
    m = np.linalg.solve(c[2:], dc[2:])
    fisher = np.sum((2 * ell + 1) / 2 * np.einsum("lij,lji->l", m, m))
    # O(h²) difference error ~1e-6, O(α²) nonlinearity 1e-8: 1e-5 leaves room for both
    assert sn == pytest.approx(alpha * math.sqrt(fisher), rel=1e-5)
    tb_only = bf.cl_signal_to_noise(scalar_spectra, alpha, pol_noise=noise, fwhm=FWHM, lmax=lmax)
    assert tb_only < sn


def test_tb_signal_to_noise_matches_monte_carlo(scalar_spectra):
    # Draw rotated, noisy T, E, B alm, estimate α from TB with the optimal linear weights:
    # the spread must be α / (S/N) (Fisher) and the mean α. 400 draws: the std of a std is
    # 1/√(2·400) = 3.5 %, so 4σ = 14 %; the mean is tested to 4 standard errors.
    lmax, noise, alpha, n = 120, 30.0, 2 * DEG, 400
    spec = scalar_spectra.truncated(lmax)
    rot = spec.rotated(alpha)
    n_ell = np.full(lmax + 1, (noise * bf.ARCMIN) ** 2)
    cls = [rot.tt, rot.ee + n_ell, rot.bb + n_ell, rot.te, rot.eb, rot.tb]
    ell = np.arange(lmax + 1)
    w = np.zeros(lmax + 1)
    w[2:] = (2 * ell[2:] + 1) * 2 * spec.te[2:] / (spec.tt[2:] * (spec.bb[2:] + n_ell[2:]))
    norm = np.sum(w * 2 * spec.te)
    rng = np.random.default_rng(7)
    estimates = []
    for _ in range(n):
        np.random.seed(int(rng.integers(2**31)))  # healpy's synalm draws from the global stream
        alm = hp.synalm(cls, lmax=lmax, new=True)
        estimates.append(np.sum(w * hp.alm2cl(alm[0], alm[2])) / norm)
    estimates = np.array(estimates)
    sigma = alpha / bf.cl_signal_to_noise(spec, alpha, pol_noise=noise, fwhm=0.0, lmax=lmax)
    assert estimates.std(ddof=1) == pytest.approx(sigma, rel=0.14)
    assert abs(estimates.mean() - alpha) < 4 * sigma / math.sqrt(n)


def test_one_noise_level_gives_the_papers_two_spectrum_numbers(spectra_cache):
    # The paper: S/N 9 at 0.2° and 23 at 0.5°. S/N ∝ sin 2α at fixed noise, so the two solved
    # levels must agree to within the rounding of the quoted S/N (±0.5 in 9: ±6 %).
    spec = ss.camb_spectra("scalar", lmax=3000, cache_path=spectra_cache)
    n1 = bf.noise_for_signal_to_noise(spec, 0.2 * DEG, 9, fwhm=FWHM, lmax=3000)
    n2 = bf.noise_for_signal_to_noise(spec, 0.5 * DEG, 23, fwhm=FWHM, lmax=3000)
    assert n1 == pytest.approx(n2, rel=0.06)
    back = bf.cl_signal_to_noise(spec, 0.2 * DEG, pol_noise=n1, fwhm=FWHM, lmax=3000)
    assert back == pytest.approx(9, rel=1e-8)  # brentq to xtol 1e-10 in log noise


def test_signal_to_noise_bad_input(scalar_spectra):
    with pytest.raises(InputError, match="pol_noise"):
        bf.cl_signal_to_noise(scalar_spectra, 0.01, pol_noise=-1, fwhm=FWHM, lmax=500)
    with pytest.raises(InputError, match="lmax"):
        bf.cl_signal_to_noise(scalar_spectra, 0.01, pol_noise=1, fwhm=FWHM, lmax=10_000)
    with pytest.raises(InputError, match="fsky"):
        bf.cl_signal_to_noise(scalar_spectra, 0.01, pol_noise=1, fwhm=FWHM, lmax=500, fsky=0)
    with pytest.raises(InputError, match="infinite"):
        bf.cl_signal_to_noise(_flat_spectra(100), 0.01, pol_noise=0, fwhm=0.0, lmax=100)


# -- templates and synthetic fits -------------------------------------------------------------------
def _fake_stack(images, *, kind="saddle", orientation="hessian", nside=256, npix=24, size=4 * DEG, hits=400,
                **meta):
    x = -0.5 * size + size / npix * (np.arange(npix) + 0.5)
    base = {"kind": kind, "orientation": orientation, "fwhm": FWHM, "radial_sign": 1, "nside": nside,
            "catalogue_field": "T", "size": size}
    base.update(meta)
    if images is None:
        images = {"Qr": np.zeros((npix, npix)), "Ur": np.zeros((npix, npix))}
    return ss.Stack(images=images, x=x, y=x.copy(), hits=np.full((npix, npix), hits), n_points=1000, meta=base)


@pytest.mark.parametrize("kind,orientation", [("saddle", "hessian"), ("max", "random"), ("min", "hessian")])
def test_templates_are_the_rotated_model(scalar_spectra, kind, orientation):
    # The direct model of spectra.rotated(α) against cos 2α M(0) + sin 2α M(π/4): the model is
    # linear in C^TE + iC^TB exactly, so only rounding (1e-12 of the peak) separates them.
    st = _fake_stack(None, kind=kind, orientation=orientation)
    t = bf.alpha_templates(st, scalar_spectra)
    alpha = 0.3
    direct = ss.theory.model_stack(scalar_spectra.rotated(alpha), st.x, st.y, kind=kind,
                                   oriented=orientation == "hessian", fields=("Qr", "Ur"), fwhm=FWHM, lmax=767)
    combo = math.cos(2 * alpha) * t[0] + math.sin(2 * alpha) * t[1]
    scale = np.abs(t).max()
    assert scale > 0
    np.testing.assert_allclose(combo[0], direct["Qr"], atol=1e-12 * scale)
    np.testing.assert_allclose(combo[1], direct["Ur"], atol=1e-12 * scale)
    flipped = bf.alpha_templates(_fake_stack(None, kind=kind, orientation=orientation, radial_sign=-1),
                                 scalar_spectra)
    np.testing.assert_array_equal(flipped, -t)  # the tangential-positive sign flips Q_r and U_r


def test_fit_alpha_synthetic_ensemble(scalar_spectra):
    # Data = model(α) + Gaussian noise drawn with exactly the diagonal covariance σ²_pix/hits:
    # the posterior must be calibrated. 300 draws: mean within 4 standard errors, the spread
    # within 4/√(2·300) = 16 % of the reported σ, 68 % coverage within 4 binomial σ (0.108).
    noise, alpha, n = 100.0, 0.4 * DEG, 300
    st = _fake_stack(None)
    t = bf.alpha_templates(st, scalar_spectra)
    model = math.cos(2 * alpha) * t[0] + math.sin(2 * alpha) * t[1]
    sigma_pix = noise / math.sqrt(hp.nside2pixarea(256) / bf.ARCMIN**2)
    rng = np.random.default_rng(3)
    means, stds, covered = [], [], 0
    for _ in range(n):
        d = model + rng.normal(size=model.shape) * sigma_pix / np.sqrt(st.hits)
        post = bf.fit_alpha(_fake_stack({"Qr": d[0], "Ur": d[1]}), scalar_spectra, noise=noise)
        means.append(post.mean)
        stds.append(post.std)
        lo, hi = post.interval(0.68)
        covered += lo <= alpha <= hi
    means, sigma = np.array(means), float(np.mean(stds))
    assert abs(means.mean() - alpha) < 4 * sigma / math.sqrt(n)
    assert means.std(ddof=1) == pytest.approx(sigma, rel=4 / math.sqrt(2 * n))
    assert abs(covered / n - 0.68) < 4 * math.sqrt(0.68 * 0.32 / n)
    assert post.grid[0] >= -math.pi / 4 and post.grid[-1] <= math.pi / 4
    assert post.chi2_min == pytest.approx(post.dof, abs=6 * math.sqrt(2 * post.dof))  # χ² law, 6σ


def test_simulated_covariance_fit_synthetic(scalar_spectra):
    # Compressed vectors drawn from N(model(α), C) with a known C: fits with the Hartlap-corrected
    # sample covariance of 400 draws must be unbiased and their spread match σ; the spread grows
    # over the exact-C Fisher error by ~(1 + p/(n−p)) for a noisy covariance, so 20 % is allowed.
    st = _fake_stack(None)
    n_bins, n_sims, alpha = 6, 400, 1.0 * DEG
    t = bf.alpha_templates(st, scalar_spectra)
    tc = np.array([bf.compress(st, images=t[k], n_bins=n_bins) for k in range(2)])
    p = tc.shape[1]
    rng = np.random.default_rng(11)
    a = rng.normal(size=(p, p)) * 0.1
    cov = (np.diag(np.linspace(1, 3, p)) + a @ a.T) * (0.05 * np.abs(tc).max()) ** 2
    chol = np.linalg.cholesky(cov)
    sims = (chol @ rng.normal(size=(p, n_sims))).T
    simcov = bf.SimulatedCovariance(vectors=sims, layout=(("saddle", True),), n_bins=n_bins, r_max=0.5 * st.size)
    mean_vec = math.cos(2 * alpha) * tc[0] + math.sin(2 * alpha) * tc[1]
    mat = bf._compression_matrix(st, True, n_bins, 0.5 * st.size)
    fits = []
    for _ in range(100):
        d = mean_vec + chol @ rng.normal(size=p)
        # images whose compression is d: the minimum-norm pre-image under the compression map
        img = np.linalg.lstsq(mat, d, rcond=None)[0].reshape(2, st.y.size, st.x.size)
        fits.append(bf.fit_alpha(_fake_stack({"Qr": img[0], "Ur": img[1]}), scalar_spectra, covariance=simcov))
    est = np.array([f.mean for f in fits])
    sigma = np.mean([f.std for f in fits])
    assert abs(est.mean() - alpha) < 4 * sigma / 10
    assert est.std(ddof=1) == pytest.approx(sigma, rel=0.2 + 4 / math.sqrt(200))
    with pytest.raises(InputError, match="too few simulations"):
        few = bf.SimulatedCovariance(vectors=sims[: p + 2], layout=(("saddle", True),), n_bins=n_bins,
                                     r_max=0.5 * st.size)
        bf.fit_alpha(_fake_stack({"Qr": img[0], "Ur": img[1]}), scalar_spectra, covariance=few)


def test_fit_bad_input(scalar_spectra):
    good = _fake_stack(None)
    with pytest.raises(InputError, match="no Qr"):
        bf.fit_alpha(ss.Stack(images={"T": np.zeros((24, 24))}, x=good.x, y=good.y, hits=good.hits, n_points=5,
                              meta=good.meta), scalar_spectra, noise=10)
    with pytest.raises(InputError, match="beam"):
        bf.fit_alpha(good, scalar_spectra.with_beam(math.radians(5 / 60)), noise=10)
    with pytest.raises(InputError, match="outside the prior"):
        bf.fit_alpha(good, scalar_spectra, noise=10, grid=np.linspace(-1, 1, 11))
    with pytest.raises(InputError, match="wider than π"):
        bf.fit_alpha(good, scalar_spectra, noise=10, alpha_range=(-2, 2))
    with pytest.raises(InputError, match="zero points"):
        bf.fit_alpha(ss.Stack(images=good.images, x=good.x, y=good.y, hits=good.hits, n_points=0, meta=good.meta),
                     scalar_spectra, noise=10)
    with pytest.raises(InputError, match="noise"):
        bf.fit_alpha(good, scalar_spectra, noise=0)
    with pytest.raises(InputError, match="kind 'extrema'"):
        bf.fit_alpha(_fake_stack(None, kind="extrema"), scalar_spectra, noise=10)
    with pytest.raises(InputError, match="un-oriented saddle"):
        bf.fit_alpha(_fake_stack(None, orientation="random"), scalar_spectra, noise=10)
    with pytest.raises(InputError, match="weighted_stack"):
        bf.fit_alpha(good, scalar_spectra, noise=10, weights=np.ones(3))
    vecs = np.zeros((50, 4 * 6))
    cov = bf.SimulatedCovariance(vectors=vecs, layout=(("saddle", True),), n_bins=6, r_max=0.05)
    with pytest.raises(InputError, match="estimated for stacks"):
        bf.fit_alpha_joint([good, _fake_stack(None, kind="max", orientation="random")], scalar_spectra,
                           covariance=cov)
    with pytest.raises(InputError, match="entries"):  # a covariance of the wrong size
        bf.SimulatedCovariance(vectors=np.zeros((50, 7)), layout=(("saddle", True),), n_bins=6, r_max=0.05)


# -- real skies ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sky_points(scalar_spectra):
    """A 256 sky's T critical points; T does not change with α, so they serve every rotation.
    The grid catalogue (``refine=False``): the test needs saddles whose T is fixed, not the
    complete catalogue, whose search for a 10′ beam at Nside 256 (0.73 pixels) took 63 s of the
    suite against 3.6 s. Its margins with these 46,897 saddles: shift errors 0.005 and 0.012 σ
    (allowed 0.25), the sign at 10.0 σ (needed 5), α = 0 at 0.5 σ (allowed 8)."""
    sky = ss.simulate_sky(scalar_spectra, 256, fwhm=FWHM, rng=5, pol_noise=13.4)
    return sky, ss.find_critical_points(sky, refine=False)


def _saddle_alpha(spectra, points, alpha, noise=13.4, seed=5):
    sky = ss.simulate_sky(spectra, 256, fwhm=FWHM, rng=seed, pol_noise=noise, alpha=alpha)
    pts = ss.CriticalPoints(**{k: getattr(points, k) for k in ("theta", "phi", "kind", "pix", "value", "nu", "grad2",
                                                                "hessian", "eigenvalues", "angle", "laplacian",
                                                                "converged")},
                            meta=dict(points.meta, sky=None)).select("saddle")
    st = ss.stack(sky, pts, size=4 * DEG, npix=40, fields=("Qr", "Ur"))
    return sky, st, bf.fit_alpha(st, spectra, noise=noise)


def test_recovery_and_sign_nside256(scalar_spectra, sky_points):
    # The same CMB and noise realisation at α = 0, 0.2°, 0.5°, −0.5° (T and its points do not
    # change): α̂(α) − α̂(0) − α is the rotation's own error only, far below σ; we allow 0.25 σ.
    # The α = 0 estimate itself is one draw: within 4 σ_true, σ_true < 2 σ_diag (the diagonal
    # covariance ignores the CMB scatter; 1.15-1.35x measured in a 30-sky Nside-256 ensemble, README).
    sky, points = sky_points
    base = _saddle_alpha(scalar_spectra, points, 0.0)[2]
    assert abs(base.mean) < 4 * 2 * base.std
    for alpha in (0.2 * DEG, 0.5 * DEG):
        rotated_sky, st, post = _saddle_alpha(scalar_spectra, points, alpha)
        assert abs(post.mean - base.mean - alpha) < 0.25 * post.std, alpha
        assert post.n_points == st.n_points and post.kind == "saddle"
    # Sign: +0.5° gives α̂ > 0 at > 5 σ, and the TB spectrum of that very sky agrees in sign
    # (Σ (2ℓ+1) Ĉ^TB C^TE > 0 is the linear TB estimator of α).
    assert post.mean > 5 * post.std
    cl = hp.anafast(rotated_sky.maps, lmax=700)
    ell = np.arange(701)
    assert np.sum((2 * ell + 1) * cl[5] * scalar_spectra.te[:701]) > 0  # anafast order: TT EE BB TE EB TB


@pytest.mark.parametrize("method", ["pixel", "exact"])
def test_weighted_stack_is_the_exact_weighted_mean(scalar_spectra, method):
    # Brute force: stack every point alone and combine Σ w_i hits_i img_i / Σ w_i hits_i.
    sky = ss.simulate_sky(scalar_spectra, 64, fwhm=math.radians(1.0), rng=2, pol_noise=1.0)
    pts = ss.find_critical_points(sky).select("saddle")[:12]
    w = np.random.default_rng(4).uniform(0.2, 3.0, len(pts))  # any weights, not only groups
    w[3] = 0.0  # a zero weight: counted in hits, adds nothing to the images
    kw = dict(size=20 * DEG, npix=16, fields=("Qr", "Ur"), method=method)
    ws = bf.weighted_stack(sky, pts, w, **kw)
    num = {f: 0.0 for f in ("Qr", "Ur")}
    den = 0.0
    hits = 0
    for i in range(len(pts)):
        one = ss.stack(sky, pts[[i]], **kw)
        for f in num:
            num[f] = num[f] + w[i] * one.hits * one[f]
        den = den + w[i] * one.hits
        hits = hits + one.hits
    for f in num:
        np.testing.assert_allclose(ws[f], np.where(den > 0, num[f] / np.where(den > 0, den, 1), 0),
                                   rtol=1e-10, atol=1e-12)  # the same sums in another order
    np.testing.assert_array_equal(ws.hits, hits)
    assert ws.meta["weighted"] is True and ws.n_points == len(pts)
    assert ws.meta["n_eff"] == pytest.approx(w.sum() ** 2 / np.sum(w**2))
    eps = bf.matched_weights(pts)
    assert ws.meta["model_scale"] == pytest.approx(np.sum(w * eps) / w.sum() / eps.mean())
    # Unit weights give the plain stack to the last bit (x·1.0 is exact).
    plain = ss.stack(sky, pts, **kw)
    equal = ss.stack(sky, pts, weights=np.ones(len(pts)), **kw)
    np.testing.assert_array_equal(equal["Qr"], plain["Qr"])
    with pytest.raises(InputError, match="one entry per point"):
        bf.weighted_stack(sky, pts, np.ones(3), **kw)
    with pytest.raises(InputError, match="non-negative"):
        bf.weighted_stack(sky, pts, -np.ones(len(pts)), **kw)
    with pytest.raises(InputError, match="combine"):
        stacking.combine([ws, plain])


def _post(mean, kind="saddle", n=10):
    grid = np.linspace(-0.1, 0.1, 5)
    return bf.AlphaPosterior(mean=mean, std=0.01, map=mean, grid=grid, log_posterior=np.zeros(5), chi2_min=0.0,
                             dof=1, n_points=n, kind=kind)


def test_combine_alpha_is_the_minimum_variance_combination():
    # Monte Carlo, independent of the formula: draws of three correlated estimates with a known
    # covariance, combined with weights from that covariance (n_sims huge: Hartlap ≈ 1). The
    # combination's empirical scatter matches the predicted σ (20,000 draws: 0.5% standard
    # error of a standard deviation; bound 3%) and no fixed reweighting does better.
    rng = np.random.default_rng(3)
    cov = np.array([[1.0, 0.5, 0.4], [0.5, 2.0, 0.9], [0.4, 0.9, 2.5]]) * 1e-6
    draws = rng.multivariate_normal(np.full(3, 0.01), cov, 20000)
    posts = [[_post(d[0]), _post(d[1], "max"), _post(d[2], "min")] for d in draws[:3]]
    comb = bf.combine_alpha(posts[0], cov, n_sims=10**9)
    w = np.array(comb.meta["weights"])
    assert w.sum() == pytest.approx(1.0, abs=1e-12) and comb.kind == "saddle+max+min" and comb.n_points == 30
    est = draws @ w
    assert np.std(est) == pytest.approx(comb.std, rel=0.03)
    assert np.std(est) < np.std(draws[:, 0]) and np.std(est) < np.std(draws.mean(1))
    assert comb.mean == pytest.approx(draws[0] @ w, abs=1e-15)
    # Uncorrelated equal variances: the plain mean, σ/√3, and the Hartlap factor (N−K−2)/(N−1)
    # widens σ by √((N−1)/(N−K−2)).
    eq = bf.combine_alpha([_post(0.1), _post(0.2), _post(0.3)], np.eye(3) * 4e-4, n_sims=21)
    assert eq.mean == pytest.approx(0.2) and eq.std == pytest.approx(0.02 / math.sqrt(3) * math.sqrt(20 / 16))
    with pytest.raises(InputError, match="more than 5 simulations"):
        bf.combine_alpha(posts[0], cov, n_sims=5)
    with pytest.raises(InputError, match="3 x 3"):
        bf.combine_alpha(posts[0], cov[:2, :2], n_sims=100)
    with pytest.raises(InputError, match="positive definite"):
        bf.combine_alpha(posts[0], -cov, n_sims=100)


def test_cli_birefringence(tmp_path, capsys):
    from saddlestack.cli import main

    out = tmp_path / "bir"
    assert main(["birefringence", "--alpha-deg", "3", "--pol-noise", "5", "--nside", "64", "--fwhm-arcmin", "60",
                 "--size-deg", "16", "--npix", "16", "--n-bins", "4", "--seed", "1", "--out", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    for row in ("saddles, uniform", "saddles, weighted", "hot spots", "cold spots", "hot + cold",
                "neighbour-method extrema", "joint", "Fisher TB", "Fisher TB+EB"):
        assert row in text
    summary = json.loads((out / "birefringence.json").read_text())
    assert summary["fits"]["saddles, uniform"]["n_points"] > 0
    assert (out / "birefringence.png").stat().st_size > 0
    assert main(["birefringence", "--alpha-deg", "60", "--pol-noise", "5", "--out", str(tmp_path / "x")]) == 2
    assert main(["birefringence", "--alpha-deg", "0.2", "--pol-noise", "0", "--out", str(tmp_path / "x")]) == 2
    assert main(["birefringence", "--alpha-deg", "0.2", "--pol-noise", "5", "--nsims", "5",
                 "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()  # refused before any output


def test_cli_birefringence_neighbour_stacks_beside_the_refinement(tmp_path, monkeypatch):
    """The neighbour-method stacks run in a side thread while the refinement runs (when numba's
    threading layer allows it) or after the other stacks: the same fits either way, to 1e-9
    (one thread instead of two sums the same pixels in other chunks: rounding only)."""
    import saddlestack.threads
    from saddlestack.cli import main

    fits = {}
    for overlap in (True, False):
        monkeypatch.setattr(saddlestack.threads, "can_overlap", lambda: overlap)
        out = tmp_path / f"bir-{overlap}"
        assert main(["birefringence", "--alpha-deg", "3", "--pol-noise", "5", "--nside", "64", "--fwhm-arcmin",
                     "60", "--size-deg", "16", "--npix", "16", "--n-bins", "4", "--seed", "1", "--out", str(out),
                     "-q"]) == 0
        summary = json.loads((out / "birefringence.json").read_text())
        assert ("neighbour_stacks_beside_points" in summary["timings_s"]) == overlap
        fits[overlap] = summary["fits"]
    assert fits[True].keys() == fits[False].keys()
    for label in fits[True]:
        a, b = fits[True][label], fits[False][label]
        assert a["n_points"] == b["n_points"], label
        assert a["mean_deg"] == pytest.approx(b["mean_deg"], rel=1e-9, abs=1e-12), label
        assert a["std_deg"] == pytest.approx(b["std_deg"], rel=1e-9), label
        assert a["chi2_min"] == pytest.approx(b["chi2_min"], rel=1e-9), label


def test_cli_birefringence_with_simulations(tmp_path, capsys):
    from saddlestack.cli import main

    out = tmp_path / "bir"
    argv = ["birefringence", "--alpha-deg", "3", "--pol-noise", "5", "--nside", "32", "--fwhm-arcmin", "240",
            "--size-deg", "12", "--npix", "12", "--n-bins", "2", "--seed", "1", "--nsims", "8", "--out", str(out),
            "-q"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "joint (α̂ covariance, 8 sims)" in text and "hot + cold (α̂ covariance, 8 sims)" in text
    assert "saddles (compressed covariance)" in text  # 8 entries would need 11 sims: skipped, with a note
    assert "joint (compressed covariance) skipped" in text
    assert len(list((out / "sims").glob("sim-*.npz"))) == 8
    first = json.loads((out / "birefringence.json").read_text())["fits"]["joint (α̂ covariance, 8 sims)"]
    # a second run resumes from the files and gives the same joint fit
    assert main(argv) == 0
    again = json.loads((out / "birefringence.json").read_text())["fits"]["joint (α̂ covariance, 8 sims)"]
    assert again["mean_deg"] == first["mean_deg"] and again["std_deg"] == first["std_deg"]


@pytest.mark.slow
def test_recovery_ensemble_nside1024(scalar_spectra):
    pytest.importorskip("scipy")
    spec = ss.camb_spectra("scalar", lmax=3071)
    noise, n = 13.4, 6
    pulls = []
    for seed in np.random.SeedSequence(99).spawn(n):
        rng = np.random.default_rng(seed)
        sky = ss.simulate_sky(spec, 1024, fwhm=FWHM, rng=rng, pol_noise=noise, alpha=0.2 * DEG)
        st = ss.stack(sky, ss.find_critical_points(sky, refine=True).select("saddle"), size=4 * DEG, npix=40,
                      fields=("Qr", "Ur"))
        post = bf.fit_alpha(st, spec, noise=noise)
        pulls.append((post.mean - 0.2 * DEG) / post.std)
    # σ_true ≈ 1.15 σ_diag for saddles (Nside-256 ensemble, README); pulls in units of σ_diag:
    # their mean within 4·1.4/√n of 0 (1.4 leaves room for a larger ratio at Nside 1024)
    assert abs(np.mean(pulls)) < 4 * 1.4 / math.sqrt(n)
