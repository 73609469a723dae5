"""Numba kernels of the Newton refinement against the plain numpy expressions they replace."""
import numpy as np

from saddlestack import refine
from saddlestack._refine_kernels import ACTIVE, CONVERGED, LOST, classify_seeds, move_points, newton_update


def _newton_step(g, h):
    """The numpy Newton step the kernels replaced: δ = −H⁻¹g for g (2, N), h (3, N); singular flags."""
    det = h[0] * h[1] - h[2] ** 2
    scale = np.abs(h[0]) + np.abs(h[1]) + np.abs(h[2])
    singular = ~(np.abs(det) > 1e-14 * scale**2)
    det = np.where(singular, 1.0, det)
    d_t = -(h[1] * g[0] - h[2] * g[1]) / det
    d_p = -(-h[2] * g[0] + h[0] * g[1]) / det
    return d_t, d_p, singular


def _random_points(rng, n):
    theta = np.arccos(rng.uniform(-1, 1, n))
    theta[:4] = [1e-7, 2e-4, np.pi - 1e-7, np.pi - 3e-4]  # at the poles
    phi = rng.uniform(0, 2 * np.pi, n)
    phi[4:8] = [0.0, 1e-12, 2 * np.pi - 1e-12, np.pi]  # on the seam
    return theta, phi


def _unit(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def test_move_matches_numpy_reference():
    rng = np.random.default_rng(0)
    theta, phi = _random_points(rng, 2000)
    d_t, d_p = rng.normal(0, 1e-3, (2, theta.size))
    d_t[10] = d_p[10] = 0.0
    ref = _unit(*refine.move(theta, phi, d_t, d_p))
    out_t, out_p = np.empty_like(theta), np.empty_like(phi)
    move_points(theta, phi, d_t, d_p, out_t, out_p)
    # Same great-circle arithmetic; the kernel's θ = atan2(ρ, z) is more accurate than the
    # reference's arccos(z) near the poles (1e-8 rad there): compare unit vectors to 1e-8.
    assert np.abs(_unit(out_t, out_p) - ref).max() < 1e-8
    assert np.all((out_p >= 0) & (out_p < 2 * np.pi)) and np.all((out_t >= 0) & (out_t <= np.pi))
    # Moving is along the arc: the chord of a step s is 2 sin(s/2).
    s = np.hypot(d_t, d_p)
    chord = np.linalg.norm(_unit(out_t, out_p) - _unit(theta, phi), axis=1)
    # rtol 1e-7: the chord of a ~1e-3 rad step, from unit vectors good to ~1e-16, carries
    # a relative rounding error ~1e-13; atol covers the zero step.
    assert np.allclose(chord, 2 * np.sin(s / 2), rtol=1e-7, atol=1e-12)


def test_newton_update_matches_numpy_reference():
    rng = np.random.default_rng(1)
    n = 3000
    theta, phi = _random_points(rng, n)
    g = rng.normal(0, 1, (2, n))
    h = rng.normal(0, 1e3, (3, n))
    g[:, :100] *= 1e-10     # converged: step < tol
    h[:, 100:110] = 0.0     # singular
    h[:, 110:120] = [[1e3], [1e3], [1e3]]  # det = 0 exactly
    start = _unit(theta, phi)
    start[200:300] = _unit(theta[200:300] + 0.2, phi[200:300])  # far from their start: lost
    tol, max_step, max_travel = 1e-9, 5e-4, 0.05
    d_t, d_p, singular = _newton_step(g, h)
    step = np.hypot(d_t, d_p)
    clip = np.minimum(1.0, max_step / np.where(step > 0, step, 1.0))
    done = (step < tol) & ~singular
    ref_t, ref_p = refine.move(theta, phi, np.where(done | singular, 0, d_t * clip), np.where(done | singular, 0, d_p * clip))
    travel = np.linalg.norm(_unit(ref_t, ref_p) - start, axis=1)
    gone = singular | (travel > max_travel)
    t, p = theta.copy(), phi.copy()
    status = np.empty(n, np.int8)
    newton_update(t, p, np.arange(n), g, h, start, tol, max_step, max_travel, status)
    assert np.array_equal(status == CONVERGED, done & ~gone)
    assert np.array_equal(status == LOST, gone & ~done)
    assert np.array_equal(status == ACTIVE, ~done & ~gone)
    assert np.count_nonzero(status == CONVERGED) >= 90 and np.count_nonzero(status == LOST) >= 100
    assert np.abs(_unit(t, p) - _unit(ref_t, ref_p)).max() < 1e-8   # as in the move test


def _classify_reference(g, h, claim, soft_ratio, soft_reach):
    """The numpy seed classification the kernel replaced (eigen-angle route)."""
    d_t, d_p, singular = _newton_step(g, h)
    taylor = (np.hypot(d_t, d_p) < claim) & ~singular
    half_tr, half_df = 0.5 * (h[0] + h[1]), 0.5 * (h[0] - h[1])
    radius = np.hypot(half_df, h[2])
    lam_p, lam_m = half_tr + radius, half_tr - radius
    angle = 0.5 * np.arctan2(h[2], half_df)
    soft_is_m = np.abs(lam_m) < np.abs(lam_p)
    lam_soft = np.where(soft_is_m, lam_m, lam_p)
    lam_stiff = np.where(soft_is_m, lam_p, lam_m)
    a_soft = np.where(soft_is_m, angle + 0.5 * np.pi, angle)
    us = np.array([np.cos(a_soft), np.sin(a_soft)])
    ust = np.array([-us[1], us[0]])
    with np.errstate(divide="ignore", invalid="ignore"):
        stiff_step = -(g * ust).sum(0) / lam_stiff
        soft_step = -(g * us).sum(0) / lam_soft
        ratio = np.abs(lam_soft) / np.abs(lam_stiff)
    pair = ~taylor & (np.abs(stiff_step) < claim) & (ratio < soft_ratio) & (np.abs(soft_step) < soft_reach)
    return taylor, pair, d_t, d_p, stiff_step * ust, us


def test_classify_seeds_matches_numpy_reference():
    rng = np.random.default_rng(2)
    n = 200_000
    h = rng.normal(0, 1.0, (3, n))
    h[:, : n // 4] *= [[1.0], [0.05], [0.02]]   # many nearly degenerate Hessians
    g = rng.normal(0, 0.3, (2, n))
    claim, soft_ratio, soft_reach = 0.8, 0.2, 2.0
    taylor, pair, d_t, d_p, stiff, us = _classify_reference(g, h, claim, soft_ratio, soft_reach)
    kind = np.empty(n, np.int8)
    a, b, c, d = (np.zeros(n) for _ in range(4))
    classify_seeds(g, h, claim, soft_ratio, soft_reach, kind, a, b, c, d)
    assert taylor.sum() > 1000 and pair.sum() > 1000
    assert np.array_equal(kind == 1, taylor) and np.array_equal(kind == 2, pair)
    # Taylor steps: the same expression as the reference, up to fused multiply-adds (1e-12).
    assert np.allclose(a[taylor], d_t[taylor], rtol=1e-12) and np.allclose(b[taylor], d_p[taylor], rtol=1e-12)
    # The stiff step is sign-free; the soft eigenvector is defined up to sign (seeds go both ways).
    # Tolerance 1e-9: eigenvector by algebra vs by the eigen-angle, ill-conditioned near λ+ = λ-.
    assert np.allclose(a[pair], stiff[0, pair], atol=1e-9) and np.allclose(b[pair], stiff[1, pair], atol=1e-9)
    dot = np.abs(c[pair] * us[0, pair] + d[pair] * us[1, pair])
    assert np.allclose(dot, 1.0, atol=1e-9)
