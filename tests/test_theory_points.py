"""Kac–Rice critical-point statistics (saddlestack.theory.points) against independent results.

Independent references: Morse theory (Euler characteristic 2 of the sphere, exact point
counts of a dipole and a quadrupole), the Gaussian kinematic formula for the Euler
characteristic of excursion sets, the Longuet-Higgins / Bond–Efstathiou flat-sky densities,
the paper's closed forms (1/2, 1/√3, its arccot formula) and a Monte Carlo of the joint
Gaussian law of (ν, κ, ε) that shares none of the quadrature's closed-form pieces.
"""
import math

import numpy as np
import pytest
from scipy.stats import norm

import saddlestack as ss
from saddlestack.theory import KINDS, HessianMoments, hessian_moments, point_counts

ARCMIN = math.pi / 180 / 60


def toy_spectra(cl_tt, lmax):
    """Spectra with the given TT (ℓ = 0..lmax) and EE = 0.7 TT, BB = TE = 0."""
    cl_tt = np.asarray(cl_tt, float)
    zero = np.zeros(lmax + 1)
    return ss.Spectra(ell=np.arange(lmax + 1), tt=cl_tt, ee=0.7 * cl_tt, bb=zero, te=zero)


def power_law(lmax=40, index=-2.0, lmin=2):
    ell = np.arange(lmax + 1, dtype=float)
    cl = np.zeros(lmax + 1)
    cl[lmin:] = 1e3 * ell[lmin:] ** index
    return toy_spectra(cl, lmax)


def single_multipole(ell, lmax=10):
    cl = np.zeros(lmax + 1)
    cl[ell] = 1.0
    return toy_spectra(cl, lmax)


def euler_excursion(m: HessianMoments, u: float, flat: bool = False) -> float:
    """Gaussian kinematic formula: expected Euler characteristic of {f > u σ0} on S²,
    L0(S²)=2 times Pr(ν > u) plus L2(S²)=4π times the λ/(2π)^{3/2} u e^{−u²/2} term, with
    λ = σ1²/(2σ0²) the per-direction second spectral moment (flat: only the L2 term)."""
    lam = m.sigma1**2 / (2 * m.sigma0**2)
    chi = 4 * math.pi * lam * u * math.exp(-u * u / 2) / (2 * math.pi) ** 1.5
    return chi if flat else chi + 2 * norm.sf(u)


# -- (1) Euler characteristic and exact counts -------------------------------------
@pytest.mark.parametrize("field", ["T", "E"])
def test_euler_characteristic_is_two_on_the_sphere(scalar_spectra, field):
    stats = point_counts(scalar_spectra, 30 * ARCMIN, field=field)
    # Each count (~2e4-4e4) is integrated to relative 1e-13, so the combination is good
    # to ~1e-9 absolute; 1e-8 leaves room without hiding any modelling error (which would
    # be O(1)).
    assert stats.n_saddle > 1e4
    assert stats.euler == pytest.approx(2.0, abs=1e-8)
    flat = point_counts(scalar_spectra, 30 * ARCMIN, field=field, flat=True)
    assert flat.euler == pytest.approx(0.0, abs=1e-8)  # same budget; flat: E[det H] = 0


@pytest.mark.parametrize("lmax, index", [(40, -1.0), (40, -3.0), (6, -2.0)])
def test_euler_characteristic_power_law(lmax, index):
    # Toy skies up to lmax=6, where σε²/σκ² ~ 0.9 and the sphere correction is large;
    # counts ~10-600 at relative 1e-13: 1e-10 absolute is ample.
    stats = point_counts(power_law(lmax, index))
    assert stats.euler == pytest.approx(2.0, abs=1e-10)
    assert point_counts(power_law(lmax, index), flat=True).euler == pytest.approx(0.0, abs=1e-10)


@pytest.mark.parametrize("ell, expected", [(1, (0, 1, 1)), (2, (2, 2, 2))])
def test_dipole_and_quadrupole_counts_are_exact(ell, expected):
    # A dipole a·n has one maximum and one minimum; a quadrupole n·A·n (A symmetric
    # traceless) has critical points at ±(each eigenvector of A): 2 maxima, 2 minima and
    # 2 saddles, for every realisation, so the expectations are these integers. Rounding
    # only: 1e-12.
    stats = point_counts(single_multipole(ell))
    got = (stats.n_saddle, stats.n_max, stats.n_min)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    # The maxima of a quadrupole lie at its largest eigenvalue, which is positive because
    # A is traceless: every maximum has ν > 0 (and every minimum ν < 0).
    above = point_counts(single_multipole(ell), nu_min=0.0)
    assert above.n_max == pytest.approx(expected[1], abs=1e-12)
    assert above.n_min == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("spec", ["camb", "power_law"])
def test_unthresholded_counts_match_closed_form(scalar_spectra, spec):
    # Without thresholds the κ integral is analytic: E[e^{−κ²/σε²}] = 1/√(1 + 2σκ²/σε²), so
    # N_saddle = (σε²/σ1²)/√(1 + 2σκ²/σε²) and N_max = N_min = (2 + N_saddle)/2. The library
    # integrates numerically with epsrel 1e-13; 1e-11 allows for accumulated rounding.
    spectra = scalar_spectra if spec == "camb" else power_law()
    stats = point_counts(spectra, 10 * ARCMIN)
    m = stats.moments
    se2, sk2, s12 = m.sigma_eps**2, m.sigma_kappa**2, m.sigma1**2
    n_saddle = se2 / s12 / math.sqrt(1 + 2 * sk2 / se2)
    assert stats.n_saddle == pytest.approx(n_saddle, rel=1e-11)
    assert stats.n_max == pytest.approx(1 + n_saddle / 2, rel=1e-11)
    assert stats.n_min == pytest.approx(1 + n_saddle / 2, rel=1e-11)
    # Naive (unweighted) fraction: the same analytic Gaussian average.
    assert stats.saddle_fraction_naive == pytest.approx(1 / math.sqrt(1 + 2 * sk2 / se2), rel=1e-11)
    # The saddles of an unthresholded sky are symmetric: ⟨λ+⟩ = −⟨λ−⟩ = ⟨|ε|⟩/2.
    lp, lm = stats.mean_eigenvalues["saddle"]
    assert lp == pytest.approx(-lm, rel=1e-11)
    assert stats.mean_half_splitting["saddle"] == pytest.approx(lp, rel=1e-11)


# -- (2) flat-sky fractions and the paper's eigenvalues ------------------------------
def test_flat_saddle_fractions_and_eigenvalues(scalar_spectra):
    stats = point_counts(scalar_spectra, 30 * ARCMIN, flat=True)
    # Paper App. B closed forms; the integrals are accurate to ~1e-13.
    assert stats.saddle_fraction == pytest.approx(0.5, abs=1e-8)
    assert stats.saddle_fraction_naive == pytest.approx(1 / math.sqrt(3), abs=1e-8)
    # The paper's arccot expression, (10 + 3√2 arccot√2)/(4√(3π)) = 1.02698, is ⟨λ+⟩ in
    # units where var(h0) = 2 (its App. B), i.e. σ/a² = σκ/√2. In the unit of its eq. XX,
    # σ/a² = σκ/√8, the same closed form is twice that: 2.05396.
    paper = (10 + 3 * math.sqrt(2) * math.atan(1 / math.sqrt(2))) / (4 * math.sqrt(3 * math.pi))
    assert paper == pytest.approx(1.027, abs=5e-4)
    lp, lm = stats.mean_eigenvalues_flat_units["saddle"]
    assert lp == pytest.approx(2 * paper, rel=1e-10)
    assert lm == pytest.approx(-2 * paper, rel=1e-10)
    sk = stats.moments.sigma_kappa
    assert stats.mean_eigenvalues["saddle"][0] / (sk / math.sqrt(2)) == pytest.approx(paper, rel=1e-10)
    # Sphere and flat agree to O(1/ℓ²) for this small-scale-dominated sky.
    sphere = point_counts(scalar_spectra, 30 * ARCMIN)
    assert sphere.saddle_fraction == pytest.approx(0.5, abs=1e-4)
    assert sphere.mean_eigenvalues_flat_units["saddle"][0] == pytest.approx(lp, rel=1e-4)


# -- (3) Monte Carlo of the joint Gaussian law ----------------------------------------
def weighted_ratio(weight, value):
    """Ratio estimate Σwv/Σw and its delta-method standard error."""
    total = weight.sum()
    r = (weight * value).sum() / total
    return r, math.sqrt((weight**2 * (value - r) ** 2).sum()) / total


@pytest.mark.parametrize("case", ["flat-camb", "sphere-toy", "sphere-toy-band"])
def test_monte_carlo_reproduces_quadrature(scalar_spectra, case):
    if case == "flat-camb":
        kw, spectra = {"flat": True}, scalar_spectra
    elif case == "sphere-toy":
        kw, spectra = {}, power_law(6, -2.0)
    else:
        kw, spectra = {"nu_min": 0.5, "nu_max": 2.0}, power_law(6, -2.0)
    stats = point_counts(spectra, 30 * ARCMIN, **kw)
    m = stats.moments
    q = 1.0 if stats.flat else (m.sigma_eps / m.sigma_kappa) ** 2
    # The toy sky (ℓ <= 6) is far from flat: its saddle fraction (0.464) and ⟨λ+⟩ differ
    # from the flat values by ~40-50 Monte Carlo standard errors, so the sphere terms are
    # really tested.
    assert stats.flat or q < 0.95
    lo, hi = stats.nu_min, stats.nu_max

    # Draw (x = κ/σκ, ν) with correlation −ρ and ε circular with E|ε|² = q (σκ = 1),
    # then weight by the Kac–Rice |det H| and the threshold.
    rng = np.random.default_rng(20240611)
    n = 1_000_000
    x = rng.standard_normal(n)
    nu = -m.rho * x + math.sqrt(1 - m.rho**2) * rng.standard_normal(n)
    eps = np.abs(rng.standard_normal(n) + 1j * rng.standard_normal(n)) * math.sqrt(q / 2)
    det = (x * x - eps * eps) / 4
    weight = np.abs(det) * ((nu > lo) & (nu < hi))
    kind = {"saddle": det < 0, "max": (det > 0) & (x < 0), "min": (det > 0) & (x > 0)}

    # Every comparison at 5 standard errors (Pr ~6e-7 each): a correct code fails one of
    # these 16 checks per case (48 in all) with probability ~3e-5, and the seed is fixed.
    nsig = 5.0
    # Absolute counts: N = 4 σκ²/σ1² E[w 1(kind)] (Kac–Rice prefactor, σκ = 1 units).
    pref = 4 * m.sigma_kappa**2 / m.sigma1**2
    counts = {"saddle": stats.n_saddle, "max": stats.n_max, "min": stats.n_min}
    for name, sel in kind.items():
        w = weight * sel
        est, se = pref * w.mean(), pref * w.std() / math.sqrt(n)
        assert abs(est - counts[name]) < nsig * se, (name, est, counts[name], se)
        frac, se = weighted_ratio(weight, sel.astype(float))
        assert abs(frac - counts[name] / stats.n_critical) < nsig * se, (name, frac, se)
        for j, sign in enumerate((1, -1)):
            lam = (x + sign * eps) / 2
            est, se = weighted_ratio(w, lam)
            want = stats.mean_eigenvalues[name][j] / m.sigma_kappa
            assert abs(est - want) < nsig * se, (name, j, est, want, se)
        est, se = weighted_ratio(w, eps)
        assert abs(est - stats.mean_abs_eps[name] / m.sigma_kappa) < nsig * se
    # Naive (unweighted) saddle fraction among points inside the threshold.
    inside = (nu > lo) & (nu < hi)
    est, se = weighted_ratio(inside.astype(float), (eps * eps > x * x).astype(float))
    assert abs(est - stats.saddle_fraction_naive) < nsig * se


# -- (4) flat-sky densities ------------------------------------------------------
@pytest.mark.parametrize("fwhm_arcmin", [10.0, 30.0, 60.0])
def test_flat_counts_match_longuet_higgins_bond_efstathiou(scalar_spectra, fwhm_arcmin):
    # 2-D isotropic Gaussian field (Longuet-Higgins 1957): n_max = n_min = σκ²/(8√3 π σ1²)
    # per steradian, n_saddle = 2 n_max; with Bond & Efstathiou's θ* = √2 σ1/σκ,
    # n_max = 1/(4√3 π θ*²). Closed forms, so only integration rounding: 1e-11.
    stats = point_counts(scalar_spectra, fwhm_arcmin * ARCMIN, flat=True)
    m = stats.moments
    theta_star = math.sqrt(2) * m.sigma1 / m.sigma_kappa
    n_max = 1 / (4 * math.sqrt(3) * math.pi * theta_star**2)
    assert n_max == pytest.approx(m.sigma_kappa**2 / (8 * math.sqrt(3) * math.pi * m.sigma1**2))
    assert stats.n_max / (4 * math.pi) == pytest.approx(n_max, rel=1e-11)
    assert stats.n_min / (4 * math.pi) == pytest.approx(n_max, rel=1e-11)
    assert stats.n_saddle / (4 * math.pi) == pytest.approx(2 * n_max, rel=1e-11)


# -- (5) thresholds ---------------------------------------------------------------
def test_infinite_or_wide_thresholds_equal_none(scalar_spectra):
    base = point_counts(scalar_spectra, 30 * ARCMIN)
    for lo, hi in ((-math.inf, math.inf), (-40.0, 40.0)):
        # ±40σ excludes a Gaussian mass of e^{−800}: identical to rounding (1e-12).
        other = point_counts(scalar_spectra, 30 * ARCMIN, nu_min=lo, nu_max=hi)
        for kind in KINDS:
            a, b = base.as_dict(), other.as_dict()
            for key in (f"n_{kind}" if kind != "saddle" else "n_saddle",
                        f"lambda_plus_{kind}", f"lambda_minus_{kind}", f"abs_eps_{kind}"):
                assert b[key] == pytest.approx(a[key], rel=1e-12, abs=1e-6), key


def test_threshold_bands_add_up(scalar_spectra):
    # Counts are additive over disjoint ν bands: each band is integrated to 1e-13.
    edges = [-math.inf, -1.5, 0.0, 0.7, 2.5, math.inf]
    total = point_counts(scalar_spectra, 30 * ARCMIN)
    parts = [point_counts(scalar_spectra, 30 * ARCMIN, nu_min=a, nu_max=b)
             for a, b in zip(edges[:-1], edges[1:])]
    for kind in ("n_saddle", "n_max", "n_min"):
        assert sum(getattr(p, kind) for p in parts) == pytest.approx(getattr(total, kind), rel=1e-11)


@pytest.mark.parametrize("flat", [False, True])
@pytest.mark.parametrize("spec", ["camb", "power_law", "two_multipoles"])
def test_euler_characteristic_of_excursion_sets(scalar_spectra, spec, flat):
    spectra = {"camb": scalar_spectra, "power_law": power_law(),
               "two_multipoles": toy_spectra([0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 2], 10)}[spec]
    for u in (-2.0, -0.5, 0.0, 1.0, 2.5, 4.0):
        stats = point_counts(spectra, 30 * ARCMIN, nu_min=u, flat=flat)
        expected = euler_excursion(stats.moments, u, flat=flat)
        # Exact identity (Gaussian kinematic formula). 1e-6 of the expectation as asked,
        # with an absolute floor of 1e-9 for the flat u=0 case where it vanishes.
        assert stats.euler == pytest.approx(expected, rel=1e-6, abs=1e-9), u


def test_high_threshold_maxima_approach_euler_characteristic(scalar_spectra):
    # For u ≫ 1 the excursion set is a union of small discs, one per maximum, so
    # N_max(ν > u) → E χ(u); the difference (saddles and minima above u) is exponentially
    # smaller. Measured: 1.6% at u=4, 0.4% at u=5, 0.07% at u=6; assert the trend and 1e-3.
    rel = []
    for u in (3.0, 4.0, 5.0, 6.0):
        stats = point_counts(scalar_spectra, 30 * ARCMIN, nu_min=u)
        chi = euler_excursion(stats.moments, u)
        rel.append(stats.n_max / chi - 1)
        assert stats.n_min < 1e-3 * stats.n_max
    assert all(a > b > 0 for a, b in zip(rel[:-1], rel[1:]))
    assert rel[-1] < 1e-3


# -- moments -----------------------------------------------------------------------
def test_moments_follow_beam_and_field(scalar_spectra):
    # Independent route: the beam applied by Spectra.with_beam, then sums by hand.
    fwhm = 20 * ARCMIN
    smoothed = scalar_spectra.with_beam(fwhm)
    ell = np.arange(scalar_spectra.lmax + 1.0)
    for field, cl in (("T", smoothed.tt), ("E", smoothed.ee), ("B", smoothed.bb)):
        m = hessian_moments(scalar_spectra, fwhm, field=field)
        w = (2 * ell + 1) / (4 * np.pi) * cl
        # Same sums in a different order: rounding only.
        assert m.sigma0**2 == pytest.approx(w.sum(), rel=1e-12)
        assert m.sigma1**2 == pytest.approx((w * ell * (ell + 1)).sum(), rel=1e-12)
        assert m.sigma_kappa**2 == pytest.approx((w * (ell * (ell + 1)) ** 2).sum(), rel=1e-12)
        eps2 = (w * (ell - 1) * ell * (ell + 1) * (ell + 2)).sum()
        assert m.sigma_eps**2 == pytest.approx(eps2, rel=1e-12)
        # σκ² − σε² = 2σ1² exactly; the subtraction loses ~5 digits of 16.
        assert m.sigma_kappa**2 - m.sigma_eps**2 == pytest.approx(2 * m.sigma1**2, rel=1e-8)
        assert m.rho == pytest.approx(m.sigma1**2 / (m.sigma0 * m.sigma_kappa), rel=1e-12)
        assert m.field == field and m.lmax == scalar_spectra.lmax
    assert hessian_moments(scalar_spectra, lmax=300).lmax == 300
    assert hessian_moments(single_multipole(4)).rho == 1.0


def test_as_dict_and_flat_units(scalar_spectra):
    stats = point_counts(scalar_spectra, 30 * ARCMIN, nu_min=1.0)
    d = stats.as_dict()
    assert d["n_extrema"] == stats.n_max + stats.n_min
    assert d["saddle_fraction"] == stats.n_saddle / stats.n_critical
    unit = stats.moments.sigma_kappa / math.sqrt(8)
    assert d["lambda_plus_max_flat_units"] == pytest.approx(stats.mean_eigenvalues["max"][0] / unit)
    # Maxima above ν = 1 have both eigenvalues negative, minima there are rare but have both
    # positive, and saddles above threshold lean negative (κ anticorrelated with ν).
    assert stats.mean_eigenvalues["max"][0] < 0 and stats.mean_eigenvalues["min"][1] > 0
    lp, lm = stats.mean_eigenvalues["saddle"]
    assert lp > 0 > lm and lp + lm < 0
    assert d["moments_sigma_kappa"] == stats.moments.sigma_kappa


def test_dipole_has_no_saddles():
    stats = point_counts(single_multipole(1))
    assert stats.n_saddle == 0
    assert all(math.isnan(v) for v in stats.mean_eigenvalues["saddle"])
    assert stats.saddle_fraction == 0


# -- (6) bad input ------------------------------------------------------------------
def test_bad_inputs(scalar_spectra):
    with pytest.raises(ss.InputError, match="unknown field 'Q'"):
        point_counts(scalar_spectra, field="Q")
    with pytest.raises(ss.InputError, match="nu_min=1.0 must be smaller than nu_max=1.0"):
        point_counts(scalar_spectra, nu_min=1.0, nu_max=1.0)
    with pytest.raises(ss.InputError, match="nu_min=2 must be smaller than nu_max=-1"):
        point_counts(scalar_spectra, nu_min=2, nu_max=-1)
    with pytest.raises(ss.InputError, match="nu_min must not be NaN"):
        point_counts(scalar_spectra, nu_min=float("nan"))
    with pytest.raises(ss.InputError, match="nu_max must be a number"):
        point_counts(scalar_spectra, nu_max="high")
    with pytest.raises(ss.InputError, match="spectra must be a saddlestack Spectra, got ndarray"):
        point_counts(scalar_spectra.tt)
    with pytest.raises(ss.InputError, match="lmax=801 outside 2..800"):
        point_counts(scalar_spectra, lmax=801)
    with pytest.raises(ss.InputError, match="lmax must be an integer"):
        hessian_moments(scalar_spectra, lmax=300.5)
    with pytest.raises(ss.InputError, match="fwhm"):
        point_counts(scalar_spectra, fwhm=-1e-3)
    with pytest.raises(ss.InputError, match="pixwin_nside"):
        point_counts(scalar_spectra, pixwin_nside=100)
    with pytest.raises(ss.InputError, match=r"spectra.tt has no power at ell >= 1"):
        point_counts(toy_spectra(np.r_[1.0, np.zeros(10)], 10))
