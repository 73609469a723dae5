"""theory.compare: χ² and amplitude fits against Monte Carlo with known noise."""
import numpy as np
import pytest

import saddlestack as ss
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
