"""TorusEvaluator (window interpolation on the doubled sphere) against ducc0's non-uniform
spherical transform, an independent computation of the same quantities."""
import healpy as hp
import numpy as np
import pytest

from saddlestack.hessian import PointEvaluator
from saddlestack.torus import TorusEvaluator


def _points(n, rng):
    theta = np.arccos(rng.uniform(-1, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    # the seam, both poles' neighbourhoods, the equator, the last representable φ
    theta[:8] = [1e-5, 2e-3, np.pi - 2e-3, 0.05, np.pi - 0.05, np.pi / 2, 1.0, 2.5]
    phi[:8] = [0.0, 2 * np.pi - 1e-12, 1e-9, np.pi, 3.0, 0.0, 2 * np.pi - 1e-9, 6.0]
    return theta, phi


@pytest.mark.parametrize("lmax", [2, 40, 200])
def test_matches_the_nonuniform_transform(lmax):
    rng = np.random.default_rng(lmax)
    # A red spectrum (C_l ∝ l⁻²) puts the derivatives' weight at the band limit: the hard case.
    alm = hp.synalm(1.0 / (np.arange(lmax + 1) + 10.0) ** 2, lmax=lmax)
    theta, phi = _points(5000, rng)
    v0, g0, h0 = PointEvaluator(alm, epsilon=1e-13)(theta, phi)
    v1, g1, h1 = TorusEvaluator(alm)(theta, phi)
    # Measured (w = 16, σ = 1.5) at lmax 128: 1.4e-13, 5.5e-12 and 2.1e-10 of the maximum;
    # the bounds leave a factor ~10 for other lmax and random fields.
    assert np.abs(v1 - v0).max() < 1e-12 * np.abs(v0).max()
    assert np.abs(g1 - g0).max() < 1e-10 * np.abs(g0).max()
    assert np.abs(h1 - h0).max() < 3e-9 * np.abs(h0).max()
    ev = TorusEvaluator(alm)
    np.testing.assert_array_equal(ev.gradient(theta, phi), ev(theta, phi)[1])
    np.testing.assert_array_equal(ev.value(theta[:10], phi[:10]), ev(theta[:10], phi[:10])[0])


def test_sorted_and_unsorted_evaluation_agree():
    # Above 4096 points the evaluator works in order of θ: the result must not depend on it.
    rng = np.random.default_rng(1)
    alm = hp.synalm(1.0 / (np.arange(65) + 10.0) ** 2, lmax=64)
    ev = TorusEvaluator(alm)
    theta, phi = _points(10000, rng)
    big = ev.partials(theta, phi)
    small = np.concatenate([ev.partials(theta[i:i + 1000], phi[i:i + 1000]) for i in range(0, 10000, 1000)], 1)
    np.testing.assert_array_equal(big, small)


def test_rejects_an_odd_window():
    with pytest.raises(ValueError, match="even"):
        TorusEvaluator(np.zeros(hp.Alm.getsize(8), complex), w=15)
