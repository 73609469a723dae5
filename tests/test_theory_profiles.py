"""Tests of saddlestack.theory.profiles: mean T/Q/U profiles around critical points.

Each numerical check is against something independent of the Hankel / Wigner-d kernels:
a 2-D Cartesian integral over the ℓ plane, healpy syntheses of the conditional-mean maps,
finite differences of the model (its own Hessian at the point), the paper's P_ℓ^± formulas
and a Monte Carlo of the point weights.
"""
import math

import healpy as hp
import numpy as np
import pytest
from scipy.special import gammaln, lpmv

from saddlestack.errors import InputError
from saddlestack.spectra import Spectra, beam_window
from saddlestack.theory.points import point_counts
from saddlestack.theory.profiles import (
    ProfileBiases, _nu_integrals, extremum_profile, model_stack, profile_biases, saddle_profile,
)

ARCMIN = math.pi / 180 / 60
DEG = math.pi / 180


# -- helpers -----------------------------------------------------------------------
def smooth_functions():
    """C(u) in µK² as smooth functions of u = ℓ(ℓ+1) (so the ℓ-plane integrand is smooth)."""
    def g(u):
        return np.exp(-u / 150.0**2)
    return {
        "tt": lambda u: 2e3 * (u / 1e4) * g(u),
        "ee": lambda u: 40.0 * (u / 1e4) ** 2 * g(u),
        "bb": lambda u: 8.0 * (u / 1e4) ** 2 * g(u),
        "te": lambda u: 150.0 * (u / 1e4) * (1 - u / 90.0**2) * g(u),
        "tb": lambda u: 30.0 * (u / 1e4) * (1 - u / 60.0**2) * g(u),
        "eb": lambda u: 5.0 * (u / 1e4) ** 2 * g(u),
    }


def smooth_spectra(lmax=600):
    u = np.arange(lmax + 1) * np.arange(1.0, lmax + 2)
    return Spectra(ell=np.arange(lmax + 1), mode="test",
                   **{name: f(u) for name, f in smooth_functions().items()})


def ylm(ell, m, theta, phi):
    """Y_ℓm(θ, φ) with the Condon–Shortley phase (healpy's), from scipy's lpmv (small m)."""
    log_ratio = gammaln(ell - m + 1) - gammaln(ell + m + 1)
    norm = np.sqrt((2 * ell + 1) / (4 * np.pi) * np.exp(log_ratio))
    return norm * lpmv(m, ell, np.cos(theta)) * np.exp(1j * m * phi)


def pole_pixels(nside, radius):
    pix = np.arange(hp.nside2npix(nside))
    theta, phi = hp.pix2ang(nside, pix)
    keep = (theta < radius) & (theta > 0)
    return pix[keep], theta[keep], phi[keep]


def synthesize(spectra, lmax, nside, alm_f, fwhm, field):
    """healpy T, Q, U maps of Σ_ℓm C^{Xf}_ℓ b^X b^f alm_f(ℓ, m) Y^X_ℓm for X = T, E, B."""
    bt, bp = beam_window(fwhm, lmax)
    beam = {"T": bt, "E": bp, "B": bp}
    names = {"T": {"T": "tt", "E": "te", "B": "tb"}, "E": {"T": "te", "E": "ee", "B": "eb"}}[field]
    alms = [hp.almxfl(alm_f, getattr(spectra, names[x])[: lmax + 1] * beam[x] * beam[field])
            for x in ("T", "E", "B")]
    return hp.alm2map(np.array(alms), nside, lmax=lmax)


def hessian_fd(func, h):
    """f(0), ∇²f(0), (∂xx − ∂yy) f(0) of func(x, y) by central differences."""
    f0 = func(0.0, 0.0)
    fx = func(h, 0.0) + func(-h, 0.0)
    fy = func(0.0, h) + func(0.0, -h)
    return f0, (fx + fy - 4 * f0) / h**2, (fx - fy) / h**2


# -- 1. flat sky against a 2-D integral over the ℓ plane ------------------------------
def test_flat_profiles_match_2d_fourier_integral():
    fwhm = 20 * ARCMIN
    spectra = smooth_spectra()
    # An oriented maximum above ν = 0.5 has all three terms (b_ν, b_κ, b_ε) non-zero.
    kw = dict(fwhm=fwhm, kind="max", nu_min=0.5, flat=True)
    a_f, a_k, a_e = profile_biases(spectra, **kw).coefficients
    r = np.array([0.3, 0.7, 1.2, 2.0, 3.0]) * DEG
    psi = np.array([0.2, 1.0, 2.5, -0.7, 4.0])
    model = saddle_profile(spectra, r, psi, fields=("T", "Q", "U", "Qr", "Ur", "E", "B"), **kw)

    # Z̄(x) = ∫ d²ℓ/(2π)² C^{Zf}(ℓ) b b [A_f − A_κ ℓ² − A_ε ℓ² cos 2φ] e^{iℓ·x}, and
    # Q + iU = ∫ d²ℓ/(2π)² (E + iB)(ℓ) e^{2iφ} e^{iℓ·x} (healpy sign): trapezoid on a unit grid.
    f = smooth_functions()
    lx = np.arange(-600.0, 601.0)
    gx, gy = np.meshgrid(lx, lx)
    u = gx**2 + gy**2
    phi = np.arctan2(gy, gx)
    sig2 = (fwhm / math.sqrt(8 * math.log(2))) ** 2
    bt = np.exp(-0.5 * u * sig2)
    bp = bt * math.exp(2 * sig2)  # healpy's polarisation beam exp(−(ℓ(ℓ+1) − 4)σ²/2)
    bracket = a_f - a_k * u - a_e * u * np.cos(2 * phi)
    fourier = {"T": f["tt"](u) * bt * bt * bracket, "E": f["te"](u) * bp * bt * bracket,
               "B": f["tb"](u) * bp * bt * bracket,
               "P": (f["te"](u) + 1j * f["tb"](u)) * bp * bt * bracket * np.exp(2j * phi)}
    for i in range(r.size):
        x, y = r[i] * math.cos(psi[i]), r[i] * math.sin(psi[i])
        ex, ey = np.exp(1j * lx * x), np.exp(1j * lx * y)
        val = {k: ey @ v @ ex / (2 * np.pi) ** 2 for k, v in fourier.items()}
        pol = val["P"]
        pol_r = pol * np.exp(-2j * psi[i])
        direct = {"T": val["T"].real, "E": val["E"].real, "B": val["B"].real, "Q": pol.real,
                  "U": pol.imag, "Qr": pol_r.real, "Ur": pol_r.imag}
        for name, value in direct.items():
            scale = np.abs(saddle_profile(spectra, r, psi, fields=(name,), **kw)[name]).max()
            # The Hankel route is the Riemann sum Σ (2ℓ+1)/4π over annuli ℓ ≤ |ℓ| < ℓ+1 of the
            # same smooth integrand; its quadrature error is O(1/ℓ_c²) ~ 1e-5 of the peak for a
            # spectrum that peaks at ℓ_c ~ 100 (measured <= 1.5e-5, for U).
            assert abs(model[name][i] - value) < 5e-5 * scale, (name, i)


# -- 2. flat versus curved sky ---------------------------------------------------------
def test_curved_tends_to_flat_at_small_radius(scalar_spectra):
    fwhm = 10 * ARCMIN
    r = np.linspace(0.01, 1.0, 60) * DEG
    psi = np.full_like(r, 0.4)
    fields = ("T", "Qr", "Ur", "Q", "U")
    flat = saddle_profile(scalar_spectra, r, psi, fwhm=fwhm, fields=fields, flat=True)
    curved = saddle_profile(scalar_spectra, r, psi, fwhm=fwhm, fields=fields, flat=False)
    for name in fields:
        scale = np.abs(curved[name]).max()
        # d^ℓ_{m'm}(r) = J_{m−m'}(√(ℓ(ℓ+1)) r) [1 + O(r²)] and σε²/σκ² = 1 − O(1/ℓ²): at r <= 1°
        # the difference is ~ r²/12 ~ 1e-4 of the local value at most (measured <= 6e-5 of the
    # peak, for Q and Q_r).
        assert np.abs(flat[name] - curved[name]).max() < 2e-4 * scale, name


def test_curved_differs_from_flat_on_tensor_scales(tensor_spectra):
    """On 10-20° patches (tensor modes, ℓ < 100) the sphere's geometry shows: the flat model,
    with k = √(ℓ(ℓ+1)), errs by O(r²) (d^ℓ_{m0}(r) ≈ √(r/sin r) J_m((ℓ+½)r), Hilb)."""
    r = np.array([5.0, 10.0, 20.0]) * DEG
    psi = np.full_like(r, 0.4)
    flat = saddle_profile(tensor_spectra, r, psi, fields=("T",), flat=True)["T"]
    curved = saddle_profile(tensor_spectra, r, psi, fields=("T",), flat=False)["T"]
    rel = np.abs(flat - curved) / np.abs(curved)
    # Measured 0.11 %, 0.48 %, 2.0 % of the local T: > 1 % at 20°, growing ~4x per doubling.
    assert rel[2] > 0.01
    assert 3.0 < rel[1] / rel[0] < 6.0 and 3.0 < rel[2] / rel[1] < 6.0


# -- 3. signs and the spin-2 kernels on the sphere, against healpy -------------------------
def test_e_mode_sign_convention_matches_healpy(scalar_spectra):
    """A hot E spot at the pole is ringed by tangential polarisation (Q_r < 0) in healpy."""
    lmax, nside, fwhm = 600, 512, 30 * ARCMIN
    biases = profile_biases(scalar_spectra, kind="max", field="E", nu_min=1.0, fwhm=fwhm,
                            flat=False, lmax=lmax)
    ell = np.arange(lmax + 1)
    # The m = 0 conditional-mean map: Σ_ℓ C^{XE} b b (b_ν + b_κ ℓ(ℓ+1)) Y_ℓ0(n) Y_ℓ0(pole).
    alm = np.zeros(hp.Alm.getsize(lmax), complex)
    alm[hp.Alm.getidx(lmax, ell, 0)] = (np.sqrt((2 * ell + 1) / (4 * np.pi))
                                        * (biases.b_nu + biases.b_kappa * ell * (ell + 1)))
    t_map, q_map, u_map = synthesize(scalar_spectra, lmax, nside, alm, fwhm, "E")
    e_map = hp.alm2map(hp.almxfl(alm, scalar_spectra.ee[: lmax + 1]
                                 * beam_window(fwhm, lmax)[1] ** 2), nside, lmax=lmax)
    pix, theta, phi = pole_pixels(nside, 3 * DEG)
    near = theta < 0.4 * DEG  # the mean E of these spots stays positive out to 0.45°
    assert e_map[pix][near].min() > 0  # a positive E spot
    assert np.all(q_map[pix][near] < 0)  # healpy: Q in (e_θ, e_φ) at the pole is Q_r: tangential
    prof = extremum_profile(scalar_spectra, theta, kind="max", point_field="E", nu_min=1.0, fwhm=fwhm,
                            flat=False, lmax=lmax, fields=("T", "E", "Qr", "Ur"))
    assert np.all(prof["Qr"][near] < 0)
    # Both sides are exact sums over the same multipoles (healpy's synthesis at the pixel
    # centres, the d-function recursion here): agreement to rounding, 1e-9 of the peak.
    for name, ref in (("T", t_map), ("E", e_map), ("Qr", q_map)):
        assert np.abs(prof[name] - ref[pix]).max() < 1e-9 * np.abs(ref[pix]).max(), name
    assert np.abs(prof["Ur"]).max() == 0 and np.abs(u_map[pix]).max() < 1e-9 * np.abs(q_map).max()


@pytest.mark.parametrize("kind, alpha", [("saddle", 0.0), ("max", 0.3)])
def test_curved_profile_matches_healpy_constraint_map(scalar_spectra, kind, alpha):
    """Z̄(n) = A_f cov(Z, f(0)) + A_κ cov(Z, ∇²f(0)) + A_ε cov(Z, ε₁(0)) built as a healpy map:
    the constraints are finite differences of the point functional f(n') at the pole, whose
    covariance with Z has a_ℓm = C^{Zf}_ℓ Y*_ℓm(n'); healpy makes T, Q, U (its convention)."""
    lmax, nside, fwhm = 800, 256, 20 * ARCMIN
    spectra = scalar_spectra.rotated(alpha)
    kw = dict(kind=kind, fwhm=fwhm, flat=False, nu_min=1.0 if kind == "max" else None)
    a_f, a_k, a_e = profile_biases(spectra, **kw).coefficients
    h = 5e-5  # radians: FD error (ℓh)²/12 < 1e-6 at the beam scale, rounding ~1e-16/(ℓh)²
    stencil = [(0.0, 0.0, a_f - 4 * a_k / h**2)]
    for x, y, sign in ((h, 0, 1), (-h, 0, 1), (0, h, -1), (0, -h, -1)):
        stencil.append((x, y, (a_k + sign * a_e) / h**2))
    alm = np.zeros(hp.Alm.getsize(lmax), complex)
    for x, y, weight in stencil:
        theta, phi = math.hypot(x, y), math.atan2(y, x)  # normal coordinates at the pole
        for m in range(9):  # Y_ℓm(θ ~ h) ∝ (ℓh)^m: m > 8 is below 1e-20
            ell = np.arange(m, lmax + 1)
            alm[hp.Alm.getidx(lmax, ell, m)] += weight * np.conj(ylm(ell, m, theta, phi))
    t_map, q_map, u_map = synthesize(spectra, lmax, nside, alm, fwhm, "T")
    pix, theta, phi = pole_pixels(nside, 6 * DEG)
    prof = saddle_profile(spectra, theta, phi, fields=("T", "Qr", "Ur"), **kw)
    for name, ref in (("T", t_map), ("Qr", q_map), ("Ur", u_map)):
        # Second differences of the constraint carry (ℓh)²/12 ~ 1e-5 truncation error at the
        # beam scale (measured <= 3e-5 of the peak), and cancel a_k/h² terms to ~1e-10.
        assert np.abs(prof[name] - ref[pix]).max() < 1e-4 * np.abs(ref[pix]).max(), name


def test_paper_curved_formulas(scalar_spectra):
    """Eqs. (t2), (qr2), (ur2) with (pl+_pl-) of the paper, in healpy's convention, with b_ε."""
    spectra = scalar_spectra.rotated(0.25)
    lmax, fwhm = 800, 10 * ARCMIN
    theta = np.array([1.0, 2.5, 5.0]) * DEG
    biases = profile_biases(spectra, fwhm=fwhm, flat=False)
    modes = saddle_profile(spectra, theta, fwhm=fwhm, flat=False, fields=("T", "Qr", "Ur"))
    ell = np.arange(2, lmax + 1)[:, None]
    x = np.cos(theta)[None, :]
    s2 = 1 - x**2
    p2, p2m = lpmv(2, ell, x), lpmv(2, ell - 1, x)
    p_plus = -((ell - 4) / s2 + 0.5 * ell * (ell - 1)) * p2 + (ell + 2) * x / s2 * p2m
    p_minus = -2 * ((ell - 1) * x / s2 * p2 - (ell + 2) / s2 * p2m)
    bt, bp = (b[2:, None] for b in beam_window(fwhm, lmax))
    norm = (2 * ell + 1) / (4 * np.pi)
    w = norm * np.sqrt(np.exp(gammaln(ell - 1) - gammaln(ell + 3))) * bt * bp  # √((ℓ−2)!/(ℓ+2)!)
    te, tb = spectra.te[2:, None], spectra.tb[2:, None]
    b_eps = biases.b_eps
    t2 = b_eps * np.sum(norm * spectra.tt[2:, None] * bt**2 * p2, 0)
    qr2 = -2 * b_eps * np.sum(w * (te * p_plus + 1j * tb * p_minus), 0)
    ur2 = 2j * b_eps * np.sum(w * (te * p_minus + 1j * tb * p_plus), 0)
    # (1 − x²)⁻¹ at θ = 1° amplifies rounding by ~3e3 in the paper's form: 1e-9 relative.
    for name, ref in (("T", t2), ("Qr", qr2), ("Ur", ur2)):
        assert np.abs(modes[name][2] - ref).max() < 1e-9 * np.abs(ref).max(), name


def test_qr_ur_symmetry_of_saddles(scalar_spectra):
    """TB = 0: Q_r = q(r) cos 2ψ and U_r = u(r) sin 2ψ, with u ≠ ±q; U_r's m = 2 is imaginary."""
    r = np.linspace(0.05, 2.0, 40) * DEG
    fwhm = 10 * ARCMIN
    modes = saddle_profile(scalar_spectra, r, fwhm=fwhm, fields=("T", "Qr", "Ur", "Q", "U"))
    assert set(modes["Q"]) == {0, 2, 4} and set(modes["Qr"]) == {0, 2}
    q2, u2 = modes["Qr"][2], modes["Ur"][2]
    assert np.all(modes["Qr"][0] == 0) and np.all(modes["Ur"][0] == 0)  # b_ν = b_κ = 0 exactly
    assert np.all(q2.imag == 0) and np.all(u2.real == 0) and np.all(modes["T"][2].imag == 0)
    assert np.abs(u2.imag).max() > 0.1 * np.abs(q2).max()  # U_r's m = 2 does not vanish
    assert np.abs(np.abs(u2.imag) - np.abs(q2.real)).max() > 0.1 * np.abs(q2).max()
    # U (patch basis) is a pure m = 4 pattern (the paper's Fig. 3 and §3.2): Q_4 = i U_4.
    assert np.all(modes["U"][0] == 0) and np.all(modes["U"][2] == 0)
    assert np.allclose(modes["Q"][4], 1j * modes["U"][4], rtol=0, atol=1e-15)
    # 2-D values agree with the modes.
    for psi0 in (0.0, math.pi / 4, 1.1):
        psi = np.full_like(r, psi0)
        vals = saddle_profile(scalar_spectra, r, psi, fwhm=fwhm, fields=("Qr", "Ur"))
        assert np.allclose(vals["Qr"], 2 * q2.real * np.cos(2 * psi), rtol=0, atol=1e-14)
        assert np.allclose(vals["Ur"], -2 * u2.imag * np.sin(2 * psi), rtol=0, atol=1e-14)
    # TB ≠ 0 puts cos 2ψ into U_r (a rotated pattern).
    rot = saddle_profile(scalar_spectra.rotated(0.2), r, np.zeros_like(r), fwhm=fwhm,
                         fields=("Ur",))
    assert np.abs(rot["Ur"]).max() > 0.1 * np.abs(q2).max()


# -- 4. birefringence -----------------------------------------------------------------------
@pytest.mark.parametrize("flat", [True, False])
def test_birefringence_rotates_polarisation_profiles(scalar_spectra, tensor_spectra, flat):
    r = np.linspace(0.0, 3.0, 50) * DEG
    psi = np.linspace(0, 2 * np.pi, 50)
    alpha = 0.35
    fields = ("T", "Q", "U", "Qr", "Ur")
    # T points: P̄ is linear in C^TE + i C^TB, which rotation multiplies by e^{2iα}: exact for
    # any BB (here lensing and tensor B modes) and any starting TB (rotate twice).
    base = (scalar_spectra + tensor_spectra).rotated(0.1)
    for kind, extra in (("saddle", {}), ("max", {"nu_min": 1.0})):
        kw = dict(kind=kind, fwhm=10 * ARCMIN, flat=flat, fields=fields, **extra)
        ref = saddle_profile(base, r, psi, **kw)
        new = saddle_profile(base.rotated(alpha), r, psi, **kw)
        scale = max(np.abs(ref["Qr"]).max(), np.abs(ref["Ur"]).max())
        assert np.array_equal(new["T"], ref["T"])
        for pair in (("Qr", "Ur"), ("Q", "U")):
            want = (ref[pair[0]] + 1j * ref[pair[1]]) * np.exp(2j * alpha)
            got = new[pair[0]] + 1j * new[pair[1]]
            assert np.abs(got - want).max() < 1e-12 * scale  # rounding only
    # E points: exact only if BB = EB = 0 (then E' = E cos 2α has the same critical points).
    no_b = Spectra(ell=scalar_spectra.ell, tt=scalar_spectra.tt, ee=scalar_spectra.ee,
                   bb=np.zeros_like(scalar_spectra.bb), te=scalar_spectra.te)
    kw = dict(kind="saddle", point_field="E", fwhm=10 * ARCMIN, flat=flat, fields=("Qr", "Ur"))
    ref = saddle_profile(no_b, r, psi, **kw)
    new = saddle_profile(no_b.rotated(alpha), r, psi, **kw)
    want = (ref["Qr"] + 1j * ref["Ur"]) * np.exp(2j * alpha)
    # Moments rescale by cos 2α and ρ, σε/σκ are unchanged, so the quadratures repeat: rounding.
    assert np.abs(new["Qr"] + 1j * new["Ur"] - want).max() < 1e-12 * np.abs(want).max()


# -- 5. shapes and axes (timings: benchmarks/bench_profiles.py) -------------------------------
def test_model_stack_shapes_and_axes(scalar_spectra):
    x = np.linspace(-2, 2, 80) * DEG
    y = np.linspace(-1.5, 1.5, 80) * DEG
    stack = model_stack(scalar_spectra, x, y, fwhm=10 * ARCMIN)
    assert set(stack) == {"T", "Q", "U", "Qr", "Ur"}
    assert all(v.shape == (80, 80) for v in stack.values())
    # x along axis 1, y along axis 0: the mean T rises from the saddle along the λ+ axis (x)
    # and falls along y.
    j, i = np.argmin(np.abs(x - 0.5 * DEG)), np.argmin(np.abs(y))
    assert stack["T"][i, j] > 0 > stack["T"][np.argmin(np.abs(y - 0.5 * DEG)), np.argmin(np.abs(x))]
    hot = model_stack(scalar_spectra, x, y, kind="max", fwhm=10 * ARCMIN, fields=("T", "Qr"))
    centre = np.unravel_index(np.argmin(np.hypot(*np.meshgrid(x, y))), hot["T"].shape)
    assert hot["T"][centre] == hot["T"].max()


# -- 6. normalisation: the model's own Hessian at the point ---------------------------------
@pytest.mark.parametrize("flat", [True, False])
@pytest.mark.parametrize("kind, nu_min", [("saddle", None), ("saddle", 0.5), ("max", 1.0),
                                          ("min", None)])
def test_model_hessian_reproduces_point_means(scalar_spectra, flat, kind, nu_min):
    fwhm = 10 * ARCMIN
    kw = dict(kind=kind, fwhm=fwhm, flat=flat, nu_min=nu_min)
    biases = profile_biases(scalar_spectra, **kw)
    stats = point_counts(scalar_spectra, fwhm, nu_min=nu_min, flat=flat)
    lam_plus, lam_minus = stats.mean_eigenvalues[kind]

    def t_model(x, y):
        r, psi = np.array([math.hypot(x, y)]), np.array([math.atan2(y, x)])
        return saddle_profile(scalar_spectra, r, psi, fields=("T",), **kw)["T"][0]

    h = 2e-5  # (ℓh)² ~ 1e-4 at the 10' beam scale; rounding 1e-16 T/(σκ h²) ~ 1e-9
    value, laplacian, eps1 = hessian_fd(t_model, h)
    sk = biases.moments.sigma_kappa
    # Central differences: O((ℓ_b h)²/12) ~ 1e-5 relative to σκ for ℓ_b ~ 1000 (beam scale).
    assert abs(eps1 - (lam_plus - lam_minus)) < 1e-4 * sk
    assert abs(laplacian - (lam_plus + lam_minus)) < 1e-4 * sk
    assert abs(value - biases.mean_nu * biases.moments.sigma0) < 1e-6 * biases.moments.sigma0
    if kind == "saddle" and nu_min is None:
        assert biases.b_nu == 0 and biases.b_kappa == 0 and value == 0 and biases.mean_kappa == 0


def test_paper_prefactor_is_twice_the_published_one(scalar_spectra):
    biases = profile_biases(scalar_spectra, fwhm=10 * ARCMIN, flat=True)
    closed = (10 + 3 * math.sqrt(2) * math.atan(1 / math.sqrt(2))) / (4 * math.sqrt(3 * math.pi))
    assert biases.paper_prefactor == pytest.approx(closed, rel=1e-10)  # 1.027, not 0.513
    assert isinstance(biases, ProfileBiases) and biases.as_dict()["paper_prefactor"] > 1.02


# -- thresholds: ⟨ν⟩ by quadrature ---------------------------------------------------------------
@pytest.mark.parametrize("kind, lo, hi", [("max", 0.5, math.inf), ("min", -math.inf, -1.0),
                                          ("saddle", 0.3, 2.0), ("max", -math.inf, 0.0)])
def test_mean_nu_quadrature(scalar_spectra, kind, lo, hi):
    fwhm = 10 * ARCMIN
    stats = point_counts(scalar_spectra, fwhm, nu_min=lo, nu_max=hi)
    mom = stats.moments
    q, rho = (mom.sigma_eps / mom.sigma_kappa) ** 2, mom.rho
    num, den = _nu_integrals(q, rho, lo, hi, kind)
    # The denominator is points.py's count integral (same weights, separate quadrature).
    assert den * 4 * mom.sigma_kappa**2 / mom.sigma1**2 == pytest.approx(
        getattr(stats, f"n_{kind}"), rel=1e-9)
    # Monte Carlo of the |det H|-weighted mean with 4e6 draws (statistical error ~ 1e-3).
    rng = np.random.default_rng(7)
    n = 4_000_000
    x = rng.standard_normal(n)
    nu = -rho * x + math.sqrt(1 - rho * rho) * rng.standard_normal(n)
    eps2 = q * rng.exponential(size=n)
    w = np.abs(x * x - eps2)
    sel = (nu > lo) & (nu < hi)
    sel &= {"saddle": eps2 > x * x, "max": (eps2 < x * x) & (x < 0),
            "min": (eps2 < x * x) & (x > 0)}[kind]
    ww, vv = w[sel], nu[sel]
    mean = np.sum(ww * vv) / ww.sum()
    err = math.sqrt(np.sum(ww**2 * (vv - mean) ** 2)) / ww.sum()
    assert abs(num / den - mean) < 5 * err
    assert profile_biases(scalar_spectra, kind=kind, fwhm=fwhm, flat=False,
                          nu_min=None if lo == -math.inf else lo,
                          nu_max=None if hi == math.inf else hi).mean_nu == pytest.approx(num / den)


def test_hot_and_cold_spots_are_mirror_images(scalar_spectra):
    r = np.linspace(0, 2, 30) * DEG
    kw = dict(fwhm=10 * ARCMIN, fields=("T", "Qr", "Ur"))
    hot = extremum_profile(scalar_spectra, r, kind="max", nu_min=1.0, **kw)
    cold = extremum_profile(scalar_spectra, r, kind="min", nu_max=-1.0, **kw)
    for name in ("T", "Qr"):
        assert np.allclose(hot[name], -cold[name], rtol=1e-9, atol=0)
    assert np.all(hot["Ur"] == 0) and hot["T"][0] > 0
    assert hot["T"][0] == pytest.approx(
        profile_biases(scalar_spectra, kind="max", nu_min=1.0, fwhm=10 * ARCMIN).mean_nu
        * profile_biases(scalar_spectra, kind="max", nu_min=1.0, fwhm=10 * ARCMIN).moments.sigma0,
        rel=1e-12)


# -- input errors ------------------------------------------------------------------------------
def test_input_errors(scalar_spectra):
    r = np.array([0.01, 0.02])
    with pytest.raises(InputError, match="psi must have the shape of r"):
        saddle_profile(scalar_spectra, r, np.zeros(3))
    with pytest.raises(InputError, match="r must be a non-empty array"):
        saddle_profile(scalar_spectra, -r)
    with pytest.raises(InputError, match="r must be <= pi"):
        saddle_profile(scalar_spectra, np.array([4.0]), flat=False)
    with pytest.raises(InputError, match="unknown field in fields 'V'"):
        saddle_profile(scalar_spectra, r, fields=("T", "V"))
    with pytest.raises(InputError, match="unknown kind"):
        saddle_profile(scalar_spectra, r, kind="peak")
    with pytest.raises(InputError, match="Q and U of an un-oriented stack"):
        extremum_profile(scalar_spectra, r, fields=("Q",))
    with pytest.raises(InputError, match="no max points"):
        extremum_profile(scalar_spectra, r, nu_min=60.0)
    with pytest.raises(InputError, match="x must be a non-empty 1-D array"):
        model_stack(scalar_spectra, np.zeros((2, 2)), r)
    with pytest.raises(InputError, match="nu_min"):
        saddle_profile(scalar_spectra, r, nu_min="high")


@pytest.mark.parametrize("flat", [True, False])
def test_chunked_kernels_match_cached(scalar_spectra, monkeypatch, flat):
    """Radius sets too large for the kernel cache go through uncached chunks: same numbers."""
    from saddlestack.theory import profiles

    r = np.linspace(0.0, 2.0, 301) * DEG
    psi = np.linspace(0.0, 6.0, 301)
    kw = dict(kind="max", nu_min=0.5, fwhm=10 * ARCMIN, flat=flat,
              fields=("T", "E", "Q", "U", "Qr", "Ur"))
    cached = saddle_profile(scalar_spectra, r, psi, **kw)
    monkeypatch.setattr(profiles, "_CACHE_BYTES", 10_000)
    monkeypatch.setattr(profiles, "_CHUNK_ELEMENTS", 30_000)  # 37 radii per chunk
    chunked = saddle_profile(scalar_spectra, r, psi, **kw)
    for name in cached:
        # Identical sums, possibly in another BLAS order: rounding only.
        assert np.allclose(chunked[name], cached[name], rtol=0,
                           atol=1e-12 * np.abs(cached[name]).max()), name


@pytest.mark.parametrize("flat", [True, False])
def test_interpolated_kernels_match_direct_sums(scalar_spectra, monkeypatch, flat):
    """A model stack's sub-bin grid (many radii) takes the kernel sums from a Chebyshev
    interpolant in r; forcing the sums at every radius gives the same images."""
    from saddlestack.theory import profiles

    x = (np.arange(24) - 11.5) * (4 * DEG / 24)
    kw = dict(kind="max", nu_min=0.0, oriented=True, fwhm=10 * ARCMIN, flat=flat, bin_average=3,
              fields=("T", "E", "Q", "U", "Qr", "Ur"))
    used = []
    chebyshev = profiles._Kernels._chebyshev
    monkeypatch.setattr(profiles._Kernels, "_chebyshev",
                        lambda self, *a: used.append(chebyshev(self, *a)) or used[-1])
    interpolated = model_stack(scalar_spectra, x, x, **kw)
    assert used and used[0] is not None  # the interpolated path was taken
    monkeypatch.setattr(profiles, "_CHEB_GAIN", 10**9)  # never interpolate
    direct = model_stack(scalar_spectra, x, x, **kw)
    for name in direct:
        # Rounding of the node sums (flat: ~1e-15; sphere: the d-function recursion loses
        # ~ℓ·eps, measured 1e-11 at lmax 3000), well below any model tolerance (1e-4).
        assert np.allclose(interpolated[name], direct[name], rtol=0,
                           atol=(1e-13 if flat else 1e-10) * np.abs(direct[name]).max()), name


def test_model_bin_average(scalar_spectra):
    """bin_average=b is the mean over b×b sub-bin centres (checked against explicit sub-grids,
    one per sub-bin offset, so a reshape/ordering slip shows), and 1 is the bin-centre model."""
    x = (np.arange(12) - 5.5) * 0.25 * DEG
    y = x[:10] + 0.1 * DEG
    b = 3
    avg = model_stack(scalar_spectra, x, y, fwhm=30 * ARCMIN, bin_average=b)
    offsets = ((np.arange(b) + 0.5) / b - 0.5) * 0.25 * DEG
    manual = sum(model_stack(scalar_spectra, x + ox, y + oy, fwhm=30 * ARCMIN)["T"]
                 for ox in offsets for oy in offsets) / b**2
    # the same numbers summed in another order: rounding only
    np.testing.assert_allclose(avg["T"], manual, rtol=1e-12, atol=1e-12 * np.abs(manual).max())
    centre = model_stack(scalar_spectra, x, y, fwhm=30 * ARCMIN, bin_average=1)
    np.testing.assert_array_equal(centre["T"], model_stack(scalar_spectra, x, y, fwhm=30 * ARCMIN)["T"])
    with pytest.raises(InputError, match="bin_average"):
        model_stack(scalar_spectra, x, y, bin_average=0)
    with pytest.raises(InputError, match="uniform"):
        model_stack(scalar_spectra, np.r_[x, 10 * DEG], y, bin_average=2)
