"""Tests of saddlestack.fourier_bessel against analytic results (paper section 3.2).

Every reference here is independent of the module's quadrature: Ψ_nm is written out
again from eqs. (FB_efunc)/(FB_norm) with |m| and an explicit (−1)^m, orthonormality is
checked with scipy.integrate.quad, disc integrals of test functions use a separate fine
polar quadrature of the analytic function, and the mode content of the saddle-like
stacks follows from their closed forms.
"""
import math

import numpy as np
import pytest
from scipy import integrate, ndimage, special

from saddlestack.errors import InputError
from saddlestack.fourier_bessel import (
    FBCoefficients,
    azimuthal_mode_operator,
    azimuthal_modes,
    fb_basis,
    fb_transform,
    m_filter,
    radial_profile,
)

S = 1.0  # disc radius for the unit tests (radians; the method is scale free)
#: (n, m) pairs for the single-mode tests: m = 0, both signs, up to |m| = m_max = 8,
#: and x_mn from 2.4 to 14.9 (features down to ~8 pixels per half wavelength at 80 px).
MODES = [(1, 0), (5, 0), (1, 2), (3, -2), (2, -3), (4, 1), (2, 5), (1, -8)]


def grid(npix, side=2.1 * S):
    """Bin centres of ``npix`` bins over a square of side ``side`` centred on 0."""
    h = side / npix
    return (np.arange(npix) - (npix - 1) / 2) * h


def polar(x, y):
    return np.hypot(x[None, :], y[:, None]), np.arctan2(y[:, None], x[None, :])


def psi(n, m, x, y, s=S):
    """Ψ_nm written out independently: (−1)^m J_|m| for m < 0, N with J_{|m|+1}."""
    r, phi = polar(x, y)
    z = special.jn_zeros(abs(m), n)[-1]
    norm = s**2 / 2 * special.jv(abs(m) + 1, z) ** 2
    sign = (-1) ** abs(m) if m < 0 else 1
    out = sign * special.jv(abs(m), z * r / s) * np.exp(1j * m * phi) / np.sqrt(2 * np.pi * norm)
    return np.where(r <= s, out, 0)


def own_and_leak(fb, n, m, value=1.0):
    """|P_nm − value| and the largest |P| among all other (n', m')."""
    c = fb.coeffs.copy()
    j = m + fb.m_max
    own = abs(c[n - 1, j] - value)
    c[n - 1, j] = 0
    return own, np.abs(c).max()


# -- 0. the basis itself ----------------------------------------------------------------
@pytest.mark.parametrize("m", [0, 1, -1, 3, -3, -8])
def test_basis_is_orthonormal_on_the_disc_including_negative_m(m):
    """∫_0^s J_m(x_mn r/s) J_m(x_mn' r/s) r dr = N_nm δ_nn' with the paper's N_nm = (s²/2) J²_{m+1},
    also for negative m (where J_{m+1} is a different function from J_{|m|+1})."""
    zeros = special.jn_zeros(abs(m), 3)
    for i, zi in enumerate(zeros):
        for j, zj in enumerate(zeros):
            val, err = integrate.quad(lambda r: special.jv(m, zi * r) * special.jv(m, zj * r) * r, 0, S, limit=200)
            norm = 0.5 * S**2 * special.jv(m + 1, zi) ** 2
            # quad reaches ~1e-14 on these smooth integrands; 1e-10 leaves room.
            assert val / norm == pytest.approx(1.0 if i == j else 0.0, abs=1e-10)


def test_fb_basis_matches_the_paper_formula():
    x = grid(40)
    for n, m in MODES:
        # Both sides are closed forms of the same function: agreement to rounding (jv is
        # good to ~1e-15 relative; reconstruct merges radii equal to 1e-14 s, a relative
        # change ≲ 1e-14 x_mn ≈ 2e-13). 1e-11 of the peak leaves room.
        ref = psi(n, m, x, x)
        np.testing.assert_allclose(fb_basis(n, m, x, x, radius=S), ref, rtol=0, atol=1e-11 * np.abs(ref).max())


# -- 1. a single Ψ_nm returns its own coefficient -----------------------------------------
@pytest.mark.parametrize("n,m", MODES)
def test_single_mode_returns_its_coefficient(n, m):
    """Ψ_nm zeroed outside the disc on 80×80 over side 2.1 s: P_nm = 1, others 0.

    The error is the cubic-spline error of the image, dominated by the kink at r = s
    (Ψ vanishes there but its slope does not); it falls as ~h³ (see the next test).
    Measured at 80 px over the MODES: |P_nm − 1| ≤ 6e-5, max leak ≤ 2.3e-4. Tolerances
    2e-4 and 6e-4 give a ~3× margin.
    """
    x = grid(80)
    fb = fb_transform(psi(n, m, x, x), x, x, radius=S, n_max=30, m_max=8)
    own, leak = own_and_leak(fb, n, m)
    assert own < 2e-4
    assert leak < 6e-4
    assert not fb.real


@pytest.mark.parametrize("n,m", [(2, 0), (1, 2), (3, -3), (2, 5)])
def test_single_real_mode(n, m):
    """√2 Re Ψ_nm (a real image): P_nm = 1/√2 and P_{n,−m} = (−1)^m/√2 (Ψ_{n,−m} = (−1)^m Ψ*_nm)."""
    x = grid(80)
    img = psi(n, m, x, x)
    img = img.real if m == 0 else math.sqrt(2) * img.real
    fb = fb_transform(img, x, x, radius=S)
    assert fb.real
    if m == 0:
        own, leak = own_and_leak(fb, n, 0)
    else:
        expect = np.zeros_like(fb.coeffs)
        expect[n - 1, m + 8] = 1 / math.sqrt(2)
        expect[n - 1, -m + 8] = (-1) ** m / math.sqrt(2)
        diff = np.abs(fb.coeffs - expect)
        own = max(diff[n - 1, m + 8], diff[n - 1, -m + 8])
        diff[n - 1, [m + 8, -m + 8]] = 0
        leak = diff.max()
    # Same error budget as the complex single-mode test (the same kink, same grid);
    # measured own ≤ 2.8e-5, leak ≤ 1.4e-4.
    assert own < 2e-4
    assert leak < 6e-4
    rec = fb.reconstruct(x, x)
    assert rec.dtype == np.float64


@pytest.mark.parametrize("n,m", [(1, 0), (3, -2), (5, 0)])
def test_single_mode_degrades_gracefully_on_coarser_grids(n, m):
    """At 20, 40, 80 px the error falls monotonically, faster than h² once resolved (~h³:
    e.g. max(own, leak) for (5, 0): 1.2e-2, 1.2e-3, 2.3e-4; at 160 px 2.7e-5) and is never
    catastrophic: even at 20 px, where the (5, 0) mode has 2 pixels per half wavelength,
    it is ≤ 1.2e-2 (< 3e-2 bound)."""
    errors = []
    for npix in (20, 40, 80):
        x = grid(npix)
        own, leak = own_and_leak(fb_transform(psi(n, m, x, x), x, x, radius=S), n, m)
        errors.append(max(own, leak))
    assert all(a > b for a, b in zip(errors, errors[1:]))
    assert errors[0] < 3e-2
    # Second order would be 4× per halving of h; once the mode is resolved (40 → 80 px)
    # the kink-dominated error falls ≥ 5× (from 20 to 40 px, ≥ 3×).
    assert errors[1] / errors[2] > 4


# -- 2. Parseval on the disc ------------------------------------------------------------
def random_tapered_field(rng, complex_field):
    """A Gaussian random field with a Gaussian spectrum of width 1/ℓ (≡ white noise smoothed
    by a Gaussian of scale ℓ = 0.2 s), tapered by (1 − r²/s²)² to zero (value and slope)
    at r = s, as a function of (X, Y) arrays, defined in the continuum."""
    nwave, ell = 300, 0.2 * S
    k = rng.normal(size=(nwave, 2)) / ell
    amp = (rng.normal(size=nwave) + 1j * rng.normal(size=nwave)) / np.sqrt(nwave)
    phase0 = rng.uniform(0, 2 * np.pi, nwave)

    def f(X, Y):
        ph = k[:, 0, None] * X.ravel()[None, :] + k[:, 1, None] * Y.ravel()[None, :]
        if complex_field:
            v = (amp[:, None] * np.exp(1j * ph)).sum(axis=0)
        else:
            v = (amp.real[:, None] * np.cos(ph + phase0[:, None])).sum(axis=0)
        r = np.hypot(X, Y).ravel()
        return (v * np.where(r < S, (1 - (r / S) ** 2) ** 2, 0)).reshape(X.shape)

    return f


def disc_norm2(f):
    """∫_disc |f|² r dr dφ by a polar quadrature of the analytic f: 64 Gauss–Legendre nodes
    × 128 angles, which agrees with 200 × 512 to 1e-14 for these fields (|k| ≲ 20/s)."""
    t, w = np.polynomial.legendre.leggauss(64)
    r, w = S * (t + 1) / 2, S * w / 2
    phi = 2 * np.pi * np.arange(128) / 128
    R, P = np.meshgrid(r, phi, indexing="ij")
    vals = np.abs(f(R * np.cos(P), R * np.sin(P))) ** 2
    return float((vals * (w * r)[:, None]).sum() * 2 * np.pi / 128)


@pytest.mark.parametrize("complex_field", [False, True])
def test_parseval_for_a_sum_of_modes(complex_field):
    """f = Σ c_j Ψ_j (random c, the MODES): Σ|P|² = Σ|c|² = ∫|f|² by orthonormality."""
    rng = np.random.default_rng(3)
    x = grid(80)
    c = rng.normal(size=len(MODES)) + (1j * rng.normal(size=len(MODES)) if complex_field else 0)
    img = sum(cj * psi(n, m, x, x) for cj, (n, m) in zip(c, MODES))
    if not complex_field:
        img = img.real  # a real field: Re Ψ_nm = (Ψ_nm + (−1)^m Ψ_{n,−m})/2 halves the power of m ≠ 0
        expected = sum(abs(cj) ** 2 * (1.0 if m == 0 else 0.5) for cj, (n, m) in zip(c, MODES))
    else:
        expected = float(np.sum(np.abs(c) ** 2))
    fb = fb_transform(img, x, x, radius=S, n_max=30, m_max=8)
    total = float(np.sum(np.abs(fb.coeffs) ** 2))
    # Each coefficient is good to ~1e-4 (single-mode test), so the power to ~2e-4 of the
    # total; measured −6e-5 (real) and −8e-5 (complex). 5e-4 allows the kink's leakage.
    assert total == pytest.approx(expected, rel=5e-4)


@pytest.fixture(scope="module", params=[False, True], ids=["real", "complex"])
def random_field(request):
    """(f, x, image, coefficients) of a tapered random field on 80×80 px over side 2.1 s,
    expanded to n ≤ 30, |m| ≤ 20: that holds all but 5e-9 of its power (checked with
    n ≤ 60, |m| ≤ 48), so the truncation is below every tolerance used on it."""
    f = random_tapered_field(np.random.default_rng(11), request.param)
    x = grid(80)
    img = f(*np.meshgrid(x, x))
    return f, x, img, fb_transform(img, x, x, radius=S, n_max=30, m_max=20)


def test_parseval_for_a_smooth_random_field(random_field):
    """Σ|P_nm|² equals ∫_disc |f|².

    Measured (ℓ ≈ 7.6 px): rel. deficit 2.9e-6 (real) and 4.6e-6 (complex), from the cubic
    spline's attenuation of the highest k, ~(kh)^4; it falls to 1.8e-7 / 2.9e-7 at 160 px
    (16×, as h^4), so the truncation costs < 1e-7. Tolerance 3e-5 (≥ 6×).
    """
    f, x, img, fb = random_field
    total = float(np.sum(np.abs(fb.coeffs) ** 2))
    assert total == pytest.approx(disc_norm2(f), rel=3e-5)


# -- 3. reconstruction round trip ---------------------------------------------------------
def test_reconstruction_of_a_sum_of_modes():
    """Σ c_j Ψ_j → P → Σ P Ψ on the same grid, error relative to max |f|.

    The series reproduces the cubic interpolant of the image, whose error is largest
    within ~2 px of the kink at r = s (Ψ cut there): measured 2e-4 for r ≤ 0.9 s and
    1.9e-3 over the whole disc (at r ≈ 0.98 s). Tolerances 6e-4 and 6e-3 (3×).
    """
    rng = np.random.default_rng(5)
    x = grid(80)
    c = rng.normal(size=len(MODES)) + 1j * rng.normal(size=len(MODES))
    img = sum(cj * psi(n, m, x, x) for cj, (n, m) in zip(c, MODES))
    rec = fb_transform(img, x, x, radius=S).reconstruct(x, x)
    r, _ = polar(x, x)
    err = np.abs(rec - img) / np.abs(img).max()
    assert err[r <= 0.9 * S].max() < 6e-4
    assert err.max() < 6e-3
    assert np.all(rec[r > S] == 0)


def test_reconstruction_of_a_smooth_random_field(random_field):
    """Reconstruct on the input grid and on an off-grid 61×61 grid (through r = 0), against the analytic
    field inside the disc. Measured rms/rms 7.5e-5–8.8e-5 and max/max 1.6e-4–2.2e-4, set
    by the n ≤ 30 truncation near r = s (the same at 160 px); tolerances 3e-4 (rms) and
    6e-4 (max), ≥ 2.7×."""
    f, x, img, fb = random_field
    complex_field = np.iscomplexobj(img)
    assert fb.real is not complex_field
    for xo in (x, grid(61)):
        truth = f(*np.meshgrid(xo, xo))
        rec = fb.reconstruct(xo, xo)
        assert np.iscomplexobj(rec) is complex_field
        inside = polar(xo, xo)[0] <= S
        err = np.abs(rec - truth)[inside]
        assert np.sqrt(np.mean(err**2) / np.mean(np.abs(truth[inside]) ** 2)) < 3e-4
        assert err.max() / np.abs(truth).max() < 6e-4


def test_save_load_round_trip(tmp_path):
    x = grid(40)
    fb = fb_transform(psi(2, -3, x, x), x, x, radius=S, n_max=10, m_max=4)
    fb.save(tmp_path / "fb.npz")
    back = FBCoefficients.load(tmp_path / "fb.npz")
    np.testing.assert_array_equal(back.coeffs, fb.coeffs)
    assert (back.radius, back.real, back.n_max, back.m_max) == (fb.radius, fb.real, 10, 4)
    assert back[2, -3] == fb.coeffs[1, 1]


# -- 4. mode content of saddle-like stacks (paper Figures 3-5) ----------------------------
class SaddleStack:
    """Analytic stand-ins for the paper's scalar saddle stacks on 80×80 px over 4°, s = 2°.

    T = g(r) cos 2φ; Q_r + iU_r = a(r) cos 2φ + i b(r) sin 2φ (m = ±2); Q + iU =
    (Q_r + iU_r) e^{2iφ} = c0(r) + c4(r) e^{4iφ} with c0 = (a − b)/2, c4 = (a + b)/2, so
    Q = c0 + c4 cos 4φ and U = c4 sin 4φ. Profiles ∝ (r/σ)² and (r/σ)⁴ times e^{−r²/2σ²},
    σ = s/6 (6.7 px): smooth at the origin and < 1e-7 of the peak at r = s.
    """

    s = math.radians(2.0)
    sigma = s / 6
    k0, k4 = 0.7, 0.3

    def __init__(self):
        self.x = (np.arange(80) - 39.5) * 2 * self.s / 80
        self.r, self.phi = polar(self.x, self.x)
        r, phi = self.r, self.phi
        self.T = self.g(r) * np.cos(2 * phi)
        a, b = self.c0(r) + self.c4(r), self.c4(r) - self.c0(r)
        self.QrUr = a * np.cos(2 * phi) + 1j * b * np.sin(2 * phi)
        self.QU = self.QrUr * np.exp(2j * phi)
        self.Q, self.U = self.QU.real, self.QU.imag
        self.inside = r <= self.s

    def g(self, r):
        return (r / self.sigma) ** 2 * np.exp(-(r**2) / (2 * self.sigma**2))

    def c0(self, r):
        return self.k0 * (r / self.sigma) ** 2 * np.exp(-(r**2) / (2 * self.sigma**2))

    def c4(self, r):
        return self.k4 * (r / self.sigma) ** 4 * np.exp(-(r**2) / (2 * self.sigma**2))


@pytest.fixture(scope="module")
def saddle():
    return SaddleStack()


#: Leakage into absent m, relative to the strongest m. Its only source is the square
#: pixel grid (4-fold symmetry: the interpolation error couples m to m ± 4k), suppressed
#: as (kh)^4 in amplitude for features 6.7 px wide; measured ≤ 1.5e-11 in power. 1e-9 (70×).
LEAK = 1e-9


@pytest.mark.parametrize("name,present", [
    ("T", {-2, 2}),
    ("QrUr", {-2, 2}),
    ("QU", {0, 4}),
    ("Q", {0, -4, 4}),
    ("U", {-4, 4}),
])
def test_saddle_stack_mode_content(saddle, name, present):
    """Paper Figure 3: T and Q_r + iU_r only m = ±2; Q + iU only m = 0 and +4 (as one
    complex field); Q (real) m = 0 and ±4; U only m = ±4. Paper defaults n_max=30, m_max=8."""
    fb = fb_transform(getattr(saddle, name), saddle.x, saddle.x, radius=saddle.s)
    power = fb.power_by_m()
    absent = np.array([m not in present for m in fb.m])
    assert power[absent].max() < LEAK * power.max()
    assert power[~absent].min() > 0.1 * power.max()
    assert fb.power_by_n().shape == (30,)


def test_saddle_stack_power_ratios(saddle):
    """Σ_n |P_nm|² = 2π ∫ |f_m|² r dr, and ∫ (r/σ)^{2p} e^{−r²/σ²} r dr = σ² p!/2, so
    ⟨|P|²⟩_n at m = 0 / m = 4 for Q + iU is k0² 2! / (k4² 4!) = 0.45370, and T has
    2π σ²/4 at each of m = ±2. Measured relative errors 3e-5 (m = 4 absolute), 1.5e-6
    (m = 0), 8e-6 (T), from the cubic interpolation (~(kh)^4 with kσ ≲ 3, h = σ/6.7);
    tolerance 2e-4 (≥ 6×). n_max = 30 reaches k = 93/s, where the profiles' Hankel
    transforms are ~e^{−120}: no truncation error."""
    sig2 = saddle.sigma**2
    fb = fb_transform(saddle.QU, saddle.x, saddle.x, radius=saddle.s)
    p = fb.power_by_m() * fb.n_max  # Σ_n |P_nm|²
    assert p[8] == pytest.approx(2 * np.pi * saddle.k0**2 * sig2, rel=2e-4)
    assert p[12] == pytest.approx(2 * np.pi * 12 * saddle.k4**2 * sig2, rel=2e-4)
    assert p[8] / p[12] == pytest.approx(saddle.k0**2 / (12 * saddle.k4**2), rel=2e-4)
    pt = fb_transform(saddle.T, saddle.x, saddle.x, radius=saddle.s).power_by_m() * fb.n_max
    assert pt[10] == pytest.approx(2 * np.pi * sig2 / 4, rel=2e-4)
    # m = ±2 of a real cos 2φ carry equal power (P_{n,−m} = (−1)^m P*_nm): to rounding.
    assert pt[6] == pytest.approx(pt[10], rel=1e-12)


def test_q_without_monopole_is_u_rotated_by_22_5_degrees(saddle):
    """Paper Figure 4: Q with m = 0 removed equals U rotated CLOCKWISE by 22.5° (x right,
    y up): Q_{m=4}(r, φ) = c4 cos 4φ = U(r, φ + π/8). (Counter-clockwise gives −Q_{m=4}.)

    Three routes, relative to max |U|:
    * m_filter(..., complement=True) vs U evaluated at φ + π/8: measured 3.4e-6, from the
      cubic interpolation of the m = 0 part that is subtracted; tolerance 3e-5.
    * Fourier–Bessel filtered to m ≠ 0 and reconstructed: measured 2.8e-5 (interpolation
      plus n-truncation); tolerance 2e-4.
    * scipy.ndimage.rotate(U, 22.5) of the U image itself (positive angle is clockwise
      for img[iy, ix] with y increasing along axis 0): measured 5e-5, the error of rotate's
      own cubic interpolation; tolerance 3e-4.
    """
    r, phi, inside = saddle.r, saddle.phi, saddle.inside
    scale = np.abs(saddle.U).max()
    u_rotated = saddle.c4(r) * np.sin(4 * (phi + np.pi / 8))

    q4 = m_filter(saddle.Q, saddle.x, saddle.x, [0], complement=True)
    assert q4.dtype == np.float64
    assert np.abs(q4 - u_rotated)[inside].max() < 3e-5 * scale
    # The other sense of rotation is wrong by the full amplitude (a sign flip).
    assert np.abs(q4 + saddle.c4(r) * np.sin(4 * (phi - np.pi / 8)))[inside].max() < 3e-5 * scale

    fb = fb_transform(saddle.Q, saddle.x, saddle.x, radius=saddle.s)
    q4_fb = fb.filtered([m for m in fb.m if m != 0]).reconstruct(saddle.x, saddle.x)
    assert q4_fb.dtype == np.float64
    assert np.abs(q4_fb - u_rotated)[inside].max() < 2e-4 * scale

    u_image_rotated = ndimage.rotate(saddle.U, 22.5, reshape=False, order=3)
    assert np.abs(q4 - u_image_rotated)[inside].max() < 3e-4 * scale


def test_monopole_of_q_and_radial_profile(saddle):
    """Paper Figure 5: the m = 0 part of Q is c0(r). m_filter([0]) at the pixels and
    radial_profile at 40 bin centres agree with c0 to 4.3e-6 and 1.4e-6 of its peak
    (cubic interpolation); tolerance 3e-5."""
    peak = saddle.c0(np.sqrt(2) * saddle.sigma)
    q0 = m_filter(saddle.Q, saddle.x, saddle.x, [0])
    assert q0.dtype == np.float64
    assert np.abs(q0 - saddle.c0(saddle.r))[saddle.inside].max() < 3e-5 * peak
    r, prof = radial_profile(saddle.Q, saddle.x, saddle.x, 40)
    np.testing.assert_allclose(r, (np.arange(40) + 0.5) * saddle.s / 40, rtol=1e-12)
    assert prof.dtype == np.float64
    assert np.abs(prof - saddle.c0(r)).max() < 3e-5 * peak


def test_azimuthal_modes_of_t(saddle):
    """T = g cos 2φ has f_{±2} = g/2 and nothing else: measured 1.1e-5 and 3.4e-6 of max g
    (interpolation); tolerance 1e-4."""
    r, modes = azimuthal_modes(saddle.T, saddle.x, saddle.x, m_max=8)
    assert modes.shape == (40, 17)  # one bin per pixel out to the 2° edge
    gmax = saddle.g(np.sqrt(2) * saddle.sigma)
    for m in (-2, 2):
        assert np.abs(modes[:, m + 8] - saddle.g(r) / 2).max() < 1e-4 * gmax
    others = np.delete(modes, [6, 10], axis=1)
    assert np.abs(others).max() < 1e-4 * gmax


def test_m_filter_keeping_all_modes_is_identity_and_complex_cases(saddle):
    """Keeping every order present returns the image (measured 1.3e-5 of max |T|, the
    interpolation error; tolerance 1e-4); a one-sided m set of a real image is complex
    (2 Re of its m = +2 part is T: 1.5e-5), and for the complex Q + iU keeping m = 4
    gives c4 e^{4iφ} (3.1e-5 of its peak). Tolerances 1e-4 (≥ 3×)."""
    x, inside = saddle.x, saddle.inside
    full = m_filter(saddle.T, x, x, range(-8, 9))
    assert np.abs(full - saddle.T)[inside].max() < 1e-4 * np.abs(saddle.T).max()
    assert np.all(full[~inside] == 0)  # corners beyond r_max: fill_value
    plus2 = m_filter(saddle.T, x, x, 2)
    assert np.iscomplexobj(plus2)
    np.testing.assert_allclose((2 * plus2.real)[inside], saddle.T[inside], atol=1e-4 * np.abs(saddle.T).max())
    qu4 = m_filter(saddle.QU, x, x, [4])
    expect = saddle.c4(saddle.r) * np.exp(4j * saddle.phi)
    assert np.abs(qu4 - expect)[inside].max() < 1e-4 * np.abs(expect).max()


# -- 5. bad input ---------------------------------------------------------------------
def test_bad_input_raises_input_error():
    x = grid(20)
    img = np.ones((20, 20))
    with pytest.raises(InputError, match="square"):
        fb_transform(np.ones((20, 21)), np.linspace(-1, 1, 21), x, radius=0.5)
    with pytest.raises(InputError, match="x must be a 1-D array of 20"):
        fb_transform(img, x[:-1], x, radius=0.5)
    with pytest.raises(InputError, match="y must be a 1-D array of 20"):
        fb_transform(img, x, np.stack([x, x]), radius=0.5)
    with pytest.raises(InputError, match="2-D"):
        fb_transform(np.ones(20), x, x, radius=0.5)
    with pytest.raises(InputError, match="radius=.*exceeds the image half-width"):
        fb_transform(img, x, x, radius=1.06 * S)
    with pytest.raises(InputError, match="radius must be a positive"):
        fb_transform(img, x, x, radius=-1.0)
    with pytest.raises(InputError, match="n_max must be >= 1"):
        fb_transform(img, x, x, radius=S, n_max=0)
    with pytest.raises(InputError, match="m_max must be >= 0"):
        fb_transform(img, x, x, radius=S, m_max=-1)
    with pytest.raises(InputError, match="n_max must be an integer"):
        fb_transform(img, x, x, radius=S, n_max=2.5)
    bad = img.copy()
    bad[3, 4] = np.nan
    with pytest.raises(InputError, match="1 NaN/inf pixels"):
        fb_transform(bad, x, x, radius=S)
    with pytest.raises(InputError, match="uniformly spaced"):
        fb_transform(img, x**3, x, radius=0.5)
    with pytest.raises(InputError, match="straddle 0"):
        fb_transform(img, x + 3, x, radius=0.5)


@pytest.mark.parametrize("npix, nr, r_max", [(16, 8, None), (80, 8, None), (33, 5, 0.7 * S)])
def test_mode_operator_is_azimuthal_modes_as_a_matrix(npix, nr, r_max):
    """The matrix of :func:`azimuthal_mode_operator` against the circle sampling of
    :func:`azimuthal_modes` (scipy's prefilter and map_coordinates), an independent route
    through the same interpolant, on random real and complex images and on a batch: equal
    to rounding, < 1e-12 of the largest mode (measured 4e-15; the sums only run in another
    order), edges (reflected B-spline support at r_max) included."""
    rng = np.random.default_rng(npix)
    x = grid(npix)
    imgs = rng.normal(size=(3, npix, npix)) + 1j * rng.normal(size=(3, npix, npix))
    for m in (0, 1, 2, 4):
        r, op = azimuthal_mode_operator(x, x, m, nr=nr, r_max=r_max)
        batch = np.einsum("rab,kab->kr", op, imgs)
        for k, img in enumerate([imgs[0].real, *imgs[1:]]):
            r_ref, modes = azimuthal_modes(img, x, x, m_max=m, nr=nr, r_max=r_max)
            ref = modes[:, 2 * m]
            got = np.einsum("rab,ab->r", op, img) if k == 0 else batch[k]
            np.testing.assert_array_equal(r, r_ref)
            assert np.abs(got - ref).max() < 1e-12 * np.abs(ref).max(), (m, k)
    with pytest.raises(InputError, match="nr must be >= 1"):
        azimuthal_mode_operator(x, x, 0, nr=0)


def test_bad_input_other_functions(tmp_path):
    x = grid(20)
    img = np.ones((20, 20))
    with pytest.raises(InputError, match="NaN"):
        m_filter(np.full((20, 20), np.nan), x, x, [0])
    with pytest.raises(InputError, match="m_keep must hold integers"):
        m_filter(img, x, x, [0.5])
    with pytest.raises(InputError, match="r_max=.*exceeds"):
        azimuthal_modes(img, x, x, r_max=2 * S)
    with pytest.raises(InputError, match="nr must be >= 1"):
        azimuthal_modes(img, x, x, nr=0)
    with pytest.raises(InputError, match="nbins must be >= 1"):
        radial_profile(img, x, x, 0)
    fb = fb_transform(img, x, x, radius=S, n_max=4, m_max=2)
    with pytest.raises(InputError, match=r"m_keep holds \[3\]"):
        fb.filtered([0, 3])
    with pytest.raises(InputError, match="outside n = 1..4"):
        fb[5, 0]
    with pytest.raises(InputError, match="coeffs has shape"):
        FBCoefficients(np.zeros((3, 5)), np.arange(1, 5), np.arange(-2, 3), S)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="unreadable or corrupt"):
        FBCoefficients.load(tmp_path / "junk.npz")


# -- simulated stacks (paper Figure 3) ---------------------------------------------------
@pytest.fixture(scope="module")
def simulated_stacks(scalar_spectra):
    """Oriented and randomly oriented stacks of all grid saddles of a Nside 256, 40′ sky
    (≈25,000 saddles) on 10° at 40 px. Saddles have b_ν = b_κ = 0, so the randomly
    oriented stack has no mean signal at all: its Fourier–Bessel power is the noise of a
    stack of that many points, the yardstick for the modes the oriented stack must lack."""
    import saddlestack as ss

    sky = ss.simulate_sky(scalar_spectra, 256, fwhm=math.radians(40 / 60), rng=11, lmax=767)
    pts = ss.find_critical_points(sky).select("saddle")
    kw = dict(size=math.radians(10), npix=40)
    return (ss.stack(sky, pts, **kw),
            ss.stack(sky, pts, orientation="random", rng=5, **kw))


@pytest.mark.parametrize("name,present", [("T", {-2, 2}), ("QrUr", {-2, 2}), ("QU", {0, 4})])
def test_simulated_saddle_stack_mode_content(simulated_stacks, name, present):
    oriented, randomised = simulated_stacks

    def image(st):
        return {"T": st["T"], "QrUr": st["Qr"] + 1j * st["Ur"], "QU": st["Q"] + 1j * st["U"]}[name]

    s = math.radians(5)
    sig = fb_transform(image(oriented), oriented.x, oriented.y, radius=s).power_by_m()
    noise = fb_transform(image(randomised), randomised.x, randomised.y, radius=s).power_by_m()
    m = np.arange(-8, 9)
    absent = np.array([k not in present for k in m])
    # <|P_nm|^2>_n averages 30 radial orders, so noise power per m scatters by ~1/sqrt(30)
    # (more where radial orders are correlated); an absent m within 5x the largest noise
    # level of the un-oriented stack is "within noise" (measured: 1.0-1.3x), while the
    # present modes stand 100x above it (measured: 500-640x).
    assert sig[absent].max() < 5 * noise.max()
    assert sig[~absent].min() > 100 * noise.max()
