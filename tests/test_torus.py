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


def _red_alm(lmax, rng):
    """Gaussian a_ℓm of C_ℓ = (ℓ + 10)⁻², from ``rng`` (healpy's synalm draws from numpy's
    global state, which made this test's field, and its worst error, change from run to run)."""
    cl = 1.0 / (np.arange(lmax + 1) + 10.0) ** 2
    ell, m = hp.Alm.getlm(lmax)
    alm = (rng.standard_normal(ell.size) + 1j * rng.standard_normal(ell.size)) * np.sqrt(cl[ell] / 2)
    alm[m == 0] = alm[m == 0].real * np.sqrt(2)
    return alm


@pytest.mark.parametrize("lmax", [2, 40, 200])
def test_matches_the_nonuniform_transform(lmax):
    rng = np.random.default_rng(lmax)
    # A red spectrum (C_ℓ ∝ ℓ⁻²) puts the derivatives' weight at the band limit: the hard case.
    alm = _red_alm(lmax, rng)
    theta, phi = _points(5000, rng)
    # and points crowding the poles, down to the hand-over to the transform (sin θ ℓ_max = 1)
    near = np.minimum(np.exp(rng.uniform(0, np.log(300), 2000)) / max(lmax, 1), 1.0)
    theta = np.concatenate([theta, near, np.pi - near])
    phi = np.concatenate([phi, rng.uniform(0, 2 * np.pi, 4000)])
    v0, g0, h0 = PointEvaluator(alm, epsilon=1e-13)(theta, phi)
    v1, g1, h1 = TorusEvaluator(alm)(theta, phi)
    # Measured (w = 16, σ = 1.5), relative to the maxima, over ℓ_max 200–3000: the value
    # 1e-13; the gradient 1e-11 + 1.1e-12 / sin θ and the Hessian 1e-8 + 3e-11 / sin²θ
    # (the 1/sin θ of the covariant derivatives amplify the window's absolute error of the
    # φ partials near the poles). The bounds leave a factor ~3 to 10.
    sin = np.sin(theta)
    assert np.abs(v1 - v0).max() < 1e-12 * np.abs(v0).max()
    assert np.all(np.abs(g1 - g0).max(axis=0) < (1e-10 + 3e-12 / sin) * np.abs(g0).max())
    assert np.all(np.abs(h1 - h0).max(axis=0) < (3e-8 + 1e-10 / sin ** 2) * np.abs(h0).max())
    # away from the poles the old, tight bound
    far = sin > 0.2
    assert np.abs(h1 - h0)[:, far].max() < 3e-9 * np.abs(h0).max()
    ev = TorusEvaluator(alm)
    np.testing.assert_array_equal(ev.gradient(theta, phi), ev(theta, phi)[1])
    np.testing.assert_array_equal(ev.value(theta[:10], phi[:10]), ev(theta[:10], phi[:10])[0])


def test_sorted_and_unsorted_evaluation_agree():
    # Above 4096 points the evaluator works in its locality order: the result must not depend
    # on it, nor on ordered=True (the caller's order kept, as Newton does), bit for bit.
    rng = np.random.default_rng(1)
    ev = TorusEvaluator(_red_alm(64, rng))
    theta, phi = _points(10000, rng)
    big = ev.partials(theta, phi)
    small = np.concatenate([ev.partials(theta[i:i + 1000], phi[i:i + 1000]) for i in range(0, 10000, 1000)], 1)
    np.testing.assert_array_equal(big, small)
    order = ev.locality_order(theta, phi)
    np.testing.assert_array_equal(np.sort(order), np.arange(theta.size))  # a permutation
    kept = ev.partials(theta, phi, ordered=True)
    np.testing.assert_array_equal(kept, big)
    _, g, h = ev(theta[order], phi[order], value=False, ordered=True)
    _, g0, h0 = ev(theta, phi, value=False)
    np.testing.assert_array_equal(g, g0[:, order])
    np.testing.assert_array_equal(h, h0[:, order])
    np.testing.assert_array_equal(ev.gradient(theta[order], phi[order], ordered=True), g0[:, order])
    # the order is by bands of 8 grid rows, then grid columns: within a band, the column of
    # φ never decreases
    band = np.floor(theta[order] / ev.h).astype(np.int64) >> 3
    col = np.floor(np.mod(phi[order], 2 * np.pi) / ev.h).astype(np.int64)
    same = band[1:] == band[:-1]
    assert np.all(np.diff(band) >= 0) and np.all(np.diff(col)[same] >= 0) and band.max() > 10


def test_rejects_an_odd_window():
    with pytest.raises(ValueError, match="even"):
        TorusEvaluator(np.zeros(hp.Alm.getsize(8), complex), w=15)
