"""theory.compare: χ² and amplitude fits against Monte Carlo with known noise; the check of
the model's conventions against the stack's; compare_stack."""
import dataclasses

import numpy as np
import pytest

import saddlestack as ss
from saddlestack import theory
from saddlestack.theory import compare, simulation_covariance

NPIX = 24


def _grid():
    size = np.radians(4.0)
    c = -0.5 * size + size / NPIX * (np.arange(NPIX) + 0.5)
    return c


def _model():
    x = _grid()
    r = np.hypot(x[None, :], x[:, None])
    psi = np.arctan2(x[:, None], x[None, :])
    return {"T": 40 * np.exp(-(r / np.radians(0.8)) ** 2) * np.cos(2 * psi),
            "Qr": 0.2 * np.exp(-(r / np.radians(1.2)) ** 2)}


def _stack(images, hits, n_points=1000):
    x = _grid()
    return ss.Stack(images=images, x=x, y=x.copy(), hits=hits, n_points=n_points, meta={})


def _noisy(model, hits, sigma, amplitude, rng):
    return {f: amplitude * m + rng.normal(0, sigma[f] / np.sqrt(hits)) for f, m in model.items()}


def test_chi2_and_amplitude_match_monte_carlo():
    rng = np.random.default_rng(1)
    model = _model()
    hits = rng.integers(200, 2000, size=(NPIX, NPIX))
    sigma = {"T": 100.0, "Qr": 3.0}
    amps, chi2 = {f: [] for f in model}, {f: [] for f in model}
    errors = None
    for _ in range(400):
        comp = compare(_stack(_noisy(model, hits, sigma, 1.3, rng), hits), model, noise_rms=sigma)
        for f in model:
            amps[f].append(comp.amplitude[f])
        errors = comp.amplitude_error
        # chi2 against the true (scaled) model is chi2-distributed with NPIX^2 dof
        truth = {f: 1.3 * m for f, m in model.items()}
        c2 = compare(_stack(_noisy(model, hits, sigma, 1.3, rng), hits), truth, noise_rms=sigma)
        for f in model:
            chi2[f].append(c2.chi2[f])
    for f in model:
        a = np.array(amps[f])
        # 400 trials: the mean is known to sigma_A/20 and the sample std to 1/sqrt(800) = 3.5%;
        # 4-sigma bounds
        assert abs(a.mean() - 1.3) < 4 * errors[f] / 20
        assert abs(a.std(ddof=1) / errors[f] - 1) < 0.14
        c = np.array(chi2[f]) / NPIX**2
        # mean of 400 chi2/dof values: std sqrt(2/576)/20 = 0.003; 4 sigma
        assert abs(c.mean() - 1) < 0.012
    assert comp.dof["T"] == NPIX**2


def test_wrong_model_is_rejected():
    rng = np.random.default_rng(2)
    model = _model()
    hits = np.full((NPIX, NPIX), 1000)
    # 1 uK per bin against a 40 uK pattern: a 20% amplitude error adds chi2 ~ 300 over 576 dof
    sigma = {"T": 30.0, "Qr": 1.0}
    data = _stack(_noisy(model, hits, sigma, 1.0, rng), hits)
    good = compare(data, model, noise_rms=sigma)
    bad = compare(data, {f: 1.2 * m for f, m in model.items()}, noise_rms=sigma)
    assert good.p_value["T"] > 1e-3 and bad.p_value["T"] < 1e-6
    np.testing.assert_allclose(good.residuals["T"], data["T"] - model["T"])


def test_r_max_restricts_bins():
    hits = np.full((NPIX, NPIX), 10)
    data = _stack(_model(), hits)
    comp = compare(data, _model(), noise_rms=1.0, r_max=np.radians(1.0))
    expected = int((data.radius() <= np.radians(1.0)).sum())
    assert comp.dof["T"] == expected and comp.chi2["T"] == 0.0
    assert np.all(comp.residuals["T"] == 0)


def test_simulation_covariance_diagonal_and_full():
    rng = np.random.default_rng(3)
    model = _model()
    hits = np.full((NPIX, NPIX), 100)
    sigma = {"T": 50.0, "Qr": 1.0}
    sims = [_stack(_noisy(model, hits, sigma, 1.0, rng), hits) for _ in range(300)]
    cov = simulation_covariance(sims, ["T"])
    # per-bin variance from 300 sims: relative error sqrt(2/299) = 8% per bin; the mean over
    # 576 bins is known to 0.4%, so 2% is 5 sigma
    np.testing.assert_allclose(cov["fields"]["T"].mean(), 50.0**2 / 100, rtol=0.02)
    data = _stack(_noisy(model, hits, sigma, 1.0, rng), hits)
    c_diag = compare(data, model, covariance=cov, fields=["T"])
    c_paper = compare(data, model, noise_rms=sigma, fields=["T"])
    # same covariance up to its estimation error (8% per bin, averaging over 576 bins)
    assert abs(c_diag.chi2["T"] / c_paper.chi2["T"] - 1) < 0.05
    r_max = np.radians(0.5)  # 32 bins: a full covariance from 300 sims is well conditioned
    full = simulation_covariance(sims, ["T"], full=True, r_max=r_max)
    c_full = compare(data, model, covariance=full, fields=["T"], r_max=r_max)
    assert c_full.covariance.startswith("simulations (full")
    assert c_full.dof["T"] == int((data.radius() <= r_max).sum()) == 32
    c_ref = compare(data, model, noise_rms=sigma, fields=["T"], r_max=r_max)
    # Hartlap-corrected inverse of a 32x32 covariance from 300 sims against the true one:
    # the chi2 ratio scatters by 9% rms (measured over 100 independent trials, mean -0.9%,
    # worst 24%), so 0.4 is a 4.5-sigma bound
    assert abs(c_full.chi2["T"] - c_ref.chi2["T"]) < 0.4 * c_ref.chi2["T"]


def test_bad_input():
    hits = np.full((NPIX, NPIX), 10)
    data = _stack(_model(), hits)
    with pytest.raises(ss.InputError, match="exactly one"):
        compare(data, _model())
    with pytest.raises(ss.InputError, match="share no field"):
        compare(data, {"B": np.zeros((NPIX, NPIX))}, noise_rms=1.0)
    with pytest.raises(ss.InputError, match="shape"):
        compare(data, {"T": np.zeros((3, 3))}, noise_rms=1.0, fields=["T"])
    with pytest.raises(ss.InputError, match="positive"):
        compare(data, _model(), noise_rms=-1.0)
    with pytest.raises(ss.InputError, match="at least 2"):
        simulation_covariance([data])
    with pytest.raises(ss.InputError, match="more than"):
        simulation_covariance([data] * 10, full=True)


# -- conventions travel with the model: radial sign, beam, pixel window, orientation, fields --
ARCMIN = np.pi / 180 / 60
# Nside 128, 70' beam (2.6 pixels), lmax 3 Nside - 1: ~7,000 saddles on a 16° patch of 32
# bins, a few seconds for the whole fixture.
SKY_NSIDE, SKY_FWHM, SKY_LMAX = 128, 70 * ARCMIN, 383
PATCH, PATCH_NPIX = np.radians(16.0), 32
STACK_FIELDS = ("T", "Q", "U", "Qr", "Ur")


def random_stack(sky, points, **kw):
    """``ss.stack`` with random patch orientations."""
    return ss.stack(sky, points, orientation="random", **kw)


@pytest.fixture(scope="module")
def small_sky(scalar_spectra):
    """One seeded sky, its refined saddles and ν > 0 maxima, stacked with either radial sign."""
    sky = ss.simulate_sky(scalar_spectra, SKY_NSIDE, fwhm=SKY_FWHM, rng=5, lmax=SKY_LMAX)
    points = ss.find_critical_points(sky, refine=True)
    saddles = points.select("saddle")
    maxima = points.select("max")
    hot = maxima[maxima.nu > 0]
    kw = dict(size=PATCH, npix=PATCH_NPIX, fields=STACK_FIELDS)
    return {"sky": sky, "plus": ss.stack(sky, saddles, **kw),
            "minus": ss.stack(sky, saddles, radial_sign=-1, **kw),
            "hot": random_stack(sky, hot, rng=5, **kw)}


def _model_for(spectra, st, sky, **kw):
    """model_stack with the sky's beam and band limit, averaged over 5² sub-bins."""
    return theory.model_stack(spectra, st.x, st.y, fields=STACK_FIELDS, fwhm=sky.fwhm, lmax=sky.lmax,
                              flat=False, bin_average=5, **kw)


def test_radial_sign_of_the_stack_must_match_the_model(scalar_spectra, small_sky):
    """A tangential-positive stack (radial_sign=-1) is refused by a +1 model, and fitted with
    amplitude +1 by the -1 model (it used to be fitted with amplitude -1, silently)."""
    sky, plus, minus = small_sky["sky"], small_sky["plus"], small_sky["minus"]
    assert minus.meta["radial_sign"] == -1
    model_plus = _model_for(scalar_spectra, minus, sky)
    with pytest.raises(ss.InputError, match="radial_sign"):
        compare(minus, model_plus, noise_rms=1.0)
    model_minus = _model_for(scalar_spectra, minus, sky, radial_sign=-1)
    assert model_minus.meta["radial_sign"] == -1
    c_minus = compare(minus, model_minus, noise_rms=1.0)
    c_plus = compare(plus, model_plus, noise_rms=1.0)
    for f in ("Qr", "Ur"):
        # the same points and maps: flipping both signs leaves the fit unchanged (to rounding)
        assert c_minus.amplitude[f] == pytest.approx(c_plus.amplitude[f], rel=1e-12)
        # one sky of ~7,000 saddles: the sd of A between skies is ~2 % here (0.7-0.9 % at
        # 29,000 saddles per sky, test_theory_stacks, times √4); 0.15 is > 7 sd, and the
        # sign error this guards against gives A = -1
        assert abs(c_minus.amplitude[f] - 1.0) < 0.15, (f, c_minus.amplitude[f])
    # a T-only comparison does not depend on the sign and is allowed
    assert compare(minus, model_plus, noise_rms=1.0, fields=["T"]).amplitude["T"] > 0


def test_model_radial_stokes_follow_the_conventions_function(scalar_spectra):
    """The model's Q_r, U_r are radial_stokes(Q, U, ψ, sign) of its own Q, U, for both signs."""
    x = np.radians(np.linspace(-2, 2, 21))
    psi = np.arctan2(x[:, None], x[None, :])
    for sign in (1, -1):
        m = theory.model_stack(scalar_spectra, x, x, fwhm=30 * ARCMIN, radial_sign=sign)
        qr, ur = ss.radial_stokes(m["Q"], m["U"], psi, sign)
        centre = np.hypot(x[None, :], x[:, None]) == 0  # Q_r = U_r = 0 there by convention
        qr[centre] = ur[centre] = 0.0
        scale = np.abs(m["Qr"]).max()
        # two rotations by e^{∓2iψ} in float64: rounding, ~1e-16 of the amplitude
        np.testing.assert_allclose(m["Qr"], qr, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(m["Ur"], ur, rtol=0, atol=1e-13 * scale)
    with pytest.raises(ss.InputError, match="radial_sign"):
        theory.model_stack(scalar_spectra, x, x, radial_sign=2)


def test_compare_refuses_a_model_with_other_conventions(scalar_spectra):
    """Beam, pixel window, orientation, kind, point field and field set are each checked."""
    x = _grid()
    hits = np.full((NPIX, NPIX), 10)
    meta = {"kind": "saddle", "orientation": "hessian", "fwhm": 0.01, "radial_sign": 1,
            "catalogue_field": "T", "nside": 256, "pixwin": False}
    model = theory.model_stack(scalar_spectra, x, x, fields=("T", "Qr"), fwhm=0.01)
    data = ss.Stack(images={f: model[f].copy() for f in ("T", "Qr")}, x=x, y=x.copy(), hits=hits,
                    n_points=10, meta=meta)
    assert compare(data, model, noise_rms=1.0).chi2["T"] == 0.0
    cases = {"fwhm": dict(fwhm=0.02), "orientation": dict(oriented=False),
             "kind": dict(kind="min", oriented=True), "point field": dict(point_field="E")}
    for label, kw in cases.items():
        other = theory.model_stack(scalar_spectra, x, x, **dict(dict(fields=("T", "Qr"), fwhm=0.01), **kw))
        with pytest.raises(ss.InputError, match=label):
            compare(data, other, noise_rms=1.0)
    # a stack of a sky with the pixel window (the model has none; healpy's tables need the network)
    with pytest.raises(ss.InputError, match="pixel window"):
        compare(dataclasses.replace(data, meta=dict(meta, pixwin=True)), model, noise_rms=1.0)
    t_only = theory.model_stack(scalar_spectra, x, x, fields=("T",), fwhm=0.01)
    with pytest.raises(ss.InputError, match="field set differs"):
        compare(data, t_only, noise_rms=1.0)
    assert compare(data, t_only, noise_rms=1.0, fields=["T"]).dof["T"] == NPIX**2
    # "natural" and its old name "none" are both un-oriented frames
    for name in ("natural", "none", "random"):
        unoriented = dataclasses.replace(data, meta=dict(meta, orientation=name))
        with pytest.raises(ss.InputError, match="orientation"):
            compare(unoriented, model, noise_rms=1.0)


def test_model_stack_point_field_alias_is_deprecated(scalar_spectra):
    x = np.radians(np.linspace(-1, 1, 9))
    with pytest.deprecated_call():
        old = theory.model_stack(scalar_spectra, x, x, field="E", fields=("T",))
    new = theory.model_stack(scalar_spectra, x, x, point_field="E", fields=("T",))
    np.testing.assert_array_equal(old["T"], new["T"])
    assert new.meta["point_field"] == "E"


def test_compare_stack_builds_the_model_from_the_stack_meta(scalar_spectra, small_sky):
    """compare_stack = model_stack with the stack's settings + compare, with the policy
    (σ from the map rms, 5² sub-bins, curved sky beyond 5°, spot T relative to a ring)."""
    sky = small_sky["sky"]
    rms = {n: float(np.sqrt(np.mean(m**2))) for n, m in zip("TQU", sky.maps)}
    sigma = {f: rms["T"] if f == "T" else np.hypot(rms["Q"], rms["U"]) / np.sqrt(2) for f in STACK_FIELDS}
    for key, kind, cut in (("minus", "saddle", {}), ("hot", "max", theory.SPOT_THRESHOLDS["max"])):
        st = small_sky[key]
        result = theory.compare_stack(st, scalar_spectra, sky, **cut)
        oriented = kind == "saddle"
        expected = _model_for(scalar_spectra, st, sky, kind=kind, oriented=oriented,
                              radial_sign=st.meta["radial_sign"], **cut)
        for f in STACK_FIELDS:
            np.testing.assert_array_equal(result.model[f], expected[f])
        reference = compare(st, expected, noise_rms=sigma)
        assert result.comparison.as_dict() == reference.as_dict()
        summary = result.as_dict()
        assert summary["model"] == "curved"  # a 16° patch
        # one sky: A_T ≈ 1 with the 2-3 % per-sky scatter of these stack sizes; 0.2 is > 6 sd
        assert abs(summary["Qr"]["amplitude"] - 1) < 0.2, summary["Qr"]
        assert (result.spot_t is not None) == (kind == "max")
    assert summary["T"]["r_max_deg"] == pytest.approx(4.0)  # a quarter of the 16° side
    with pytest.raises(ss.InputError, match="not made on this sky"):
        other = ss.simulate_sky(scalar_spectra, SKY_NSIDE, fwhm=SKY_FWHM, rng=6, lmax=SKY_LMAX)
        theory.compare_stack(small_sky["plus"], scalar_spectra, other)
