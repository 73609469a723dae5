"""Newton refinement and its numba kernels against independent references: spherical
trigonometry for the great-circle move, LAPACK for the Newton step and the eigenvectors,
and an ℓ = 2 field whose critical points and Hessians are known in closed form."""
import healpy as hp
import numpy as np
import pytest

from saddlestack import refine
from saddlestack._refine_kernels import ACTIVE, CONVERGED, DROPPED, LOST, classify_seeds, newton_update
from saddlestack.hessian import classify_hessian, derivatives, evaluate, hessian_frame


def _random_points(rng, n):
    theta = np.arccos(rng.uniform(-1, 1, n))
    theta[:4] = [1e-7, 2e-4, np.pi - 1e-7, np.pi - 3e-4]  # at the poles
    phi = rng.uniform(0, 2 * np.pi, n)
    phi[4:8] = [0.0, 1e-12, 2 * np.pi - 1e-12, np.pi]  # on the seam
    return theta, phi


def _destination(theta, phi, d_t, d_p):
    """The navigator's destination-point formula: start at latitude φ₁ = π/2 − θ, go a
    distance s along the bearing β (from north towards east; e_θ points south)."""
    lat1, s = 0.5 * np.pi - theta, np.hypot(d_t, d_p)
    bearing = np.arctan2(d_p, -d_t)
    lat2 = np.arcsin(np.sin(lat1) * np.cos(s) + np.cos(lat1) * np.sin(s) * np.cos(bearing))
    lon2 = phi + np.arctan2(np.sin(bearing) * np.sin(s) * np.cos(lat1), np.cos(s) - np.sin(lat1) * np.sin(lat2))
    return 0.5 * np.pi - lat2, lon2


def test_move_follows_the_great_circle():
    rng = np.random.default_rng(0)
    theta, phi = _random_points(rng, 2000)
    d_t, d_p = rng.normal(0, 1e-3, (2, theta.size))
    d_t[10] = d_p[10] = 0.0
    out_t, out_p = refine.move(theta, phi, d_t, d_p)
    # 1e-8: arcsin loses digits where the destination is near a pole (latitude error
    # ~ eps / cos(lat) there); elsewhere the two agree to ~1e-15.
    assert np.abs(hp.ang2vec(out_t, out_p) - hp.ang2vec(*_destination(theta, phi, d_t, d_p))).max() < 1e-8
    assert np.all((out_p >= 0) & (out_p < 2 * np.pi)) and np.all((out_t >= 0) & (out_t <= np.pi))
    assert out_t[10] == theta[10] and out_p[10] == phi[10]
    # Moving is along the arc: the chord of a step s is 2 sin(s/2). rtol 1e-7: the chord of
    # a ~1e-3 rad step, from unit vectors good to ~1e-16, carries a relative rounding error
    # ~1e-13; atol covers the zero step.
    s = np.hypot(d_t, d_p)
    chord = np.linalg.norm(hp.ang2vec(out_t, out_p) - hp.ang2vec(theta, phi), axis=1)
    assert np.allclose(chord, 2 * np.sin(s / 2), rtol=1e-7, atol=1e-12)


def test_move_across_the_pole_and_the_seam():
    # Northwards (−e_θ) over the north pole: the longitude jumps by π.
    t, p = refine.move(1e-4, 0.3, -3e-4, 0.0)
    assert t == pytest.approx(2e-4, abs=1e-15) and p == pytest.approx(0.3 + np.pi, abs=1e-11)
    # Southwards over the south pole.
    t, p = refine.move(np.pi - 1e-4, 5.0, 3e-4, 0.0)
    assert t == pytest.approx(np.pi - 2e-4, abs=1e-15) and p == pytest.approx(5.0 - np.pi, abs=1e-11)
    # Eastwards along the equator over φ = 2π, and westwards back below φ = 0.
    t, p = refine.move(0.5 * np.pi, 2 * np.pi - 1e-3, 0.0, 3e-3)
    assert t == pytest.approx(0.5 * np.pi, abs=1e-15) and p == pytest.approx(2e-3, abs=1e-15)
    t, p = refine.move(0.5 * np.pi, 1e-3, 0.0, -3e-3)
    assert p == pytest.approx(2 * np.pi - 2e-3, abs=1e-12)
    # (abs tolerances: a few ulps of the angles involved.)


def _quadratic_field(rotation):
    """alm of f(n) = nᵀ A' n with A' = R diag(3, −1, −2) Rᵀ (pure ℓ = 2), and R.

    With R = 1, f = 2(x² − y²) − (3z² − 1) = 2·2Re[a₂₂Y₂₂] + a₂₀Y₂₀. Its critical points are
    the eigenvectors ±R e_i: maxima along ±R e_x, saddles along ±R e_y, minima along ±R e_z,
    and at R e_i the covariant Hessian has eigenvalues 2(a_j − a_i), j ≠ i, with
    eigenvectors R e_j."""
    lmax = 2
    alm = np.zeros(hp.Alm.getsize(lmax), complex)
    alm[hp.Alm.getidx(lmax, 2, 0)] = -4 * np.sqrt(np.pi / 5)
    alm[hp.Alm.getidx(lmax, 2, 2)] = 4 * np.sqrt(2 * np.pi / 15)
    if rotation is None:
        return alm, np.eye(3)
    rot = hp.Rotator(rot=rotation, deg=True)
    return rot.rotate_alm(alm, lmax=lmax), rot.mat


@pytest.mark.parametrize("rotation", [None, (40.0, 25.0, 70.0)], ids=["poles-and-seam", "rotated"])
@pytest.mark.parametrize("full_iters", [None, 6], ids=["newton", "chord"])
def test_newton_finds_the_known_critical_points(rotation, full_iters):
    alm, R = _quadratic_field(rotation)
    a = np.array([3.0, -1.0, -2.0])
    rng = np.random.default_rng(5)
    theta = np.arccos(rng.uniform(-1, 1, 300))
    phi = rng.uniform(0, 2 * np.pi, 300)
    n = hp.ang2vec(theta, phi)
    # The field is what it says (values to the transforms' 1e-10 accuracy).
    f = np.einsum("ni,ij,nj->n", n, R @ np.diag(a) @ R.T, n)
    assert np.abs(evaluate(alm, theta, phi)[0] - f).max() < 1e-9
    # Seeds 0.1 rad (random directions) from each of the six critical points ±R e_i.
    roots = np.concatenate([R.T, -R.T])  # rows: R e_x, R e_y, R e_z, then their antipodes
    which = np.repeat(np.arange(6), 20)
    rt, rp = hp.vec2ang(roots[which])
    st, sp = refine.move(rt, rp, *rng.normal(0, 0.1 / np.sqrt(2), (2, which.size)))
    t, p, g, h, stats = refine.newton(alm, st, sp, max_step=0.05, max_travel=0.5, tol=1e-9, max_iter=30,
                                      full_iters=full_iters)
    assert t.size == which.size and stats["lost"] == 0 and stats["unconverged"] == 0
    # Every seed lands on its own root: within 1e-8 rad (the last step was < tol = 1e-9;
    # the transforms' 1e-10 relative accuracy moves the root by ~1e-11).
    assert np.abs(hp.ang2vec(t, p) - roots[which]).max() < 1e-8
    # ... with a zero gradient (|∇f| ~ 10 rad⁻¹ × 1e-9 rad) and the analytic Hessian.
    assert np.abs(g).max() < 1e-7
    axis = which % 3
    others = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # j != i
    expected = np.sort(2 * (a[others] - a[axis, None]), axis=1)[:, ::-1]  # (λ₊, λ₋)
    eig, angle = hessian_frame(h.T)
    err = np.abs(eig - expected).max()
    assert np.array_equal(classify_hessian(h.T), np.array(["max", "saddle", "min"])[axis])
    if full_iters is not None:
        # Chord iterations reuse a Hessian from up to ``hessian_lag_max`` (rad) before the
        # root. For H(u, v) = 2uᵀA'v − 2f uᵀv, |dH/ds| ≤ 8‖A'‖ = 24 along a geodesic.
        lag = stats["hessian_lag_max"]
        assert 0 < lag < 1e-3 and err <= 24 * lag
        return
    # Evaluated at the root: the transforms' 1e-10 relative accuracy times |H| ~ 10.
    assert err < 1e-8
    # The λ₊ eigenvector (the frame angle) is the axis R e_j with the larger 2(a_j − a_i).
    e_t = np.stack([np.cos(t) * np.cos(p), np.cos(t) * np.sin(p), -np.sin(t)], -1)
    e_p = np.stack([-np.sin(p), np.cos(p), np.zeros_like(p)], -1)
    u = np.cos(angle)[:, None] * e_t + np.sin(angle)[:, None] * e_p
    j_plus = np.argmax(np.where(np.arange(3)[None] == axis[:, None], -np.inf, a[None, :]), axis=1)
    # Axes are defined up to sign. 1e-8: the eigenvalue gap is ≥ 2, so the eigenvector is
    # as accurate as H (1e-9) over the gap.
    assert np.allclose(np.abs(np.einsum("ni,ni->n", u, R.T[j_plus])), 1.0, rtol=0, atol=1e-8)


def test_newton_stops_the_points_heading_for_known_roots():
    """``known`` roots: a point entering the dedupe pixel of a known root of its det H sign
    stops; merged with the known roots (as the search rounds do), the catalogue is bit for
    bit the one of the points left to converge. A known root of the other sign stops nothing."""
    alm, R = _quadratic_field((40.0, 25.0, 70.0))
    rng = np.random.default_rng(6)
    roots = np.concatenate([R.T, -R.T])  # the six critical points, as in the test above
    which = np.repeat(np.arange(6), 20)
    rt, rp = hp.vec2ang(roots[which])
    st, sp = refine.move(rt, rp, *rng.normal(0, 0.1 / np.sqrt(2), (2, which.size)))
    kw = dict(max_step=0.05, max_travel=0.5, tol=1e-9, max_iter=30, dedupe_nside=1 << 20)
    t0, p0, g0, h0, s0 = refine.newton(alm, st, sp, **kw)
    # each root once (merged), and which of the six it is
    k = refine._merge(t0, p0, 1e-6, h0)
    t0, p0, g0, h0 = t0[k], p0[k], g0[:, k], h0[:, k]
    axis = np.argmax(hp.ang2vec(t0, p0) @ roots.T, axis=1)
    assert np.array_equal(np.sort(axis), np.arange(6)) and s0["known"] == 0
    mine = np.isin(axis, [0, 4])  # the maximum R e_x and the saddle −R e_y are known
    known = (t0[mine], p0[mine], h0[:, mine])
    t1, p1, g1, h1, s1 = refine.newton(alm, st, sp, known=known, **kw)
    # the 40 seeds of the known roots stop (some after the dedupe kept one of them)
    assert 0 < s1["known"] <= 40 and s1["lost"] == 0
    assert not np.isin(np.argmax(hp.ang2vec(t1, p1) @ roots.T, axis=1), [0, 4]).any()
    # merged into the known roots, the catalogue of the plain run, bit for bit
    old = (t0[mine], p0[mine], g0[:, mine], h0[:, mine])
    cat = refine._add_roots(old, (t1, p1, g1, h1), 1e-6)
    ref = refine._add_roots(old, refine.newton(alm, st, sp, **kw)[:4], 1e-6)
    for x, y in zip(cat, ref):
        np.testing.assert_array_equal(x, y)
    # and the new roots are those of the plain run (the points kept followed the same path)
    k1 = refine._merge(t1, p1, 1e-6, h1)
    order = np.argsort(np.argmax(hp.ang2vec(t1[k1], p1[k1]) @ roots.T, axis=1))
    np.testing.assert_array_equal(t1[k1][order], t0[~mine])
    np.testing.assert_array_equal(h1[:, k1][:, order], h0[:, ~mine])
    # the known roots with the opposite det H sign: nothing stops, the run is the plain one
    det = known[2][0] * known[2][1] - known[2][2] ** 2
    flipped = (known[0], known[1], np.where(det > 0, [[1.0], [-1.0], [0.0]], [[1.0], [1.0], [0.0]]))
    t2, p2, g2, h2, s2 = refine.newton(alm, st, sp, known=flipped, **kw)
    assert s2["known"] == 0
    k2 = refine._merge(t2, p2, 1e-6, h2)
    np.testing.assert_array_equal(t2[k2], t0)
    np.testing.assert_array_equal(h2[:, k2], h0)


def test_newton_update_statuses_and_trust_region():
    rng = np.random.default_rng(1)
    n = 3000
    theta, phi = _random_points(rng, n)
    g = rng.normal(0, 1, (2, n))
    h = rng.normal(0, 1e3, (3, n))
    g[:, :100] *= 1e-10     # converged: the step is below tol
    h[:, 100:110] = 0.0     # singular
    h[:, 110:120] = [[1e3], [1e3], [1e3]]  # det = 0 exactly
    start = hp.ang2vec(theta, phi)
    start[200:300] = hp.ang2vec(theta[200:300] + 0.2, phi[200:300])  # far from their start
    start[:50] = start[200:250]  # converged, but far from their start: dropped
    start = np.ascontiguousarray(start)
    tol, max_step, max_travel = 1e-9, 5e-4, 0.05
    t, p = theta.copy(), phi.copy()
    status = np.empty(n, np.int8)
    newton_update(t, p, np.arange(n), g, h, start, tol, max_step, max_travel, status)
    # The Newton step by LAPACK, H δ = −g, clipped to the trust region.
    hm = np.stack([np.stack([h[0], h[2]], -1), np.stack([h[2], h[1]], -1)], -2)
    with np.errstate(all="ignore"):
        delta = np.linalg.solve(hm[120:], -g.T[120:, :, None])[..., 0]
    step = np.hypot(*delta.T)
    clip = np.minimum(1.0, max_step / step)[:, None]
    ref_t, ref_p = refine.move(theta[120:], phi[120:], *(delta * clip).T)
    # 1e-10: the kernel's 2×2 inverse and LAPACK's LU agree to ~cond(H) eps ≲ 1e-10 of the step.
    assert np.abs(hp.ang2vec(t[120:], p[120:]) - hp.ang2vec(ref_t, ref_p)).max() < 1e-10
    far = np.zeros(n, bool)
    far[200:300] = True
    expected = np.full(n, ACTIVE)
    expected[far] = LOST
    expected[:50], expected[50:100] = DROPPED, CONVERGED
    expected[100:120] = LOST  # singular: lost, not moved
    assert np.array_equal(status, expected)
    assert np.array_equal(t[:120], theta[:120]) and np.array_equal(p[:120], phi[:120])


def test_newton_record_is_numpys_masked_assignments():
    """The fused bookkeeping of a Newton iteration must leave exactly the arrays numpy's masked
    assignments (the loop's former code, the reference here) leave: det H's sign of every
    point, converged/lost/inactive flags by status, and the derivatives of converged points
    only; on a random subset of points with every status, some Hessians singular."""
    from saddlestack._refine_kernels import newton_record

    rng = np.random.default_rng(7)
    big, n = 50_000, 20_000
    idx = np.sort(rng.choice(big, n, replace=False)).astype(np.int64)
    status = rng.choice(np.array([ACTIVE, CONVERGED, LOST, DROPPED], np.int8), n)
    g, h = rng.normal(size=(2, n)), rng.normal(size=(3, n))
    h[:, :100] = 0.0  # det H = 0: not positive
    ref = dict(positive=np.zeros(big, bool), converged=np.zeros(big, bool), lost=np.zeros(big, bool),
               active=np.ones(big, bool), grad=np.full((2, big), -7.0), hess=np.full((3, big), -7.0))
    out = {k: v.copy() for k, v in ref.items()}
    ref["positive"][idx] = h[0] * h[1] - h[2] ** 2 > 0
    done = status == CONVERGED
    ref["converged"][idx[done]] = True
    ref["grad"][:, idx[done]] = g[:, done]
    ref["hess"][:, idx[done]] = h[:, done]
    ref["lost"][idx[status == LOST]] = True
    ref["active"][idx[status != ACTIVE]] = False
    count = newton_record(idx, status, g, h, out["positive"], out["converged"], out["lost"], out["active"],
                          out["grad"], out["hess"])
    assert count == int(done.sum())
    for k in ref:
        assert np.array_equal(out[k], ref[k]), k


def test_classify_seeds_against_lapack():
    rng = np.random.default_rng(2)
    n = 200_000
    h = rng.normal(0, 1.0, (3, n))
    h[:, : n // 4] *= [[1.0], [0.05], [0.02]]   # many nearly degenerate Hessians
    g = rng.normal(0, 0.3, (2, n))
    claim, soft_ratio, soft_reach = 0.8, 0.2, 2.0
    kind = np.empty(n, np.int8)
    a, b, c, d = (np.zeros(n) for _ in range(4))
    classify_seeds(g, h, claim, soft_ratio, soft_reach, kind, a, b, c, d)
    hm = np.stack([np.stack([h[0], h[2]], -1), np.stack([h[2], h[1]], -1)], -2)
    # Taylor seeds: the Newton step −H⁻¹g lands within ``claim``.
    delta = np.linalg.solve(hm, -g.T[:, :, None])[..., 0]
    taylor = np.hypot(*delta.T) < claim
    # Pair seeds: otherwise, a soft eigenvalue (|λ_s| < soft_ratio |λ_stiff|) with the
    # stiff-direction step within ``claim`` and the soft-direction step within ``soft_reach``.
    lam, vec = np.linalg.eigh(hm)
    soft = np.argmin(np.abs(lam), axis=1)
    rows = np.arange(n)
    lam_s, lam_st = lam[rows, soft], lam[rows, 1 - soft]
    u_s, u_st = vec[rows, :, soft], vec[rows, :, 1 - soft]
    stiff = -(np.einsum("ni,in->n", u_st, g) / lam_st)[:, None] * u_st
    soft_step = -np.einsum("ni,in->n", u_s, g) / lam_s
    pair = (~taylor & (np.abs(lam_s) < soft_ratio * np.abs(lam_st)) & (np.hypot(*stiff.T) < claim)
            & (np.abs(soft_step) < soft_reach))
    assert taylor.sum() > 1000 and pair.sum() > 1000
    assert np.array_equal(kind == 1, taylor) and np.array_equal(kind == 2, pair)
    # 1e-9: 2×2 inverse vs LU, error ~ cond(H) eps; a Taylor step < claim with |g| ~ 0.3
    # bounds cond(H) to ≲ 1e5 here.
    np.testing.assert_allclose(np.stack([a, b], -1)[taylor], delta[taylor], rtol=0, atol=1e-9)
    # Pair seeds have well-separated eigenvalues (gap ≥ 0.8 |λ_stiff|), so their
    # eigenvectors are well conditioned: 1e-9 is loose. The soft eigenvector's sign is
    # arbitrary (seeds go both ways along it).
    np.testing.assert_allclose(np.stack([a, b], -1)[pair], stiff[pair], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.einsum("ni,ni->n", np.stack([c, d], -1)[pair], u_s[pair])), 1.0,
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("nside", [1, 2, 4, 16])
def test_dual_cells_close_into_a_sphere(nside):
    # Independent of the construction: count cells and edges, and check that every edge
    # (a pair of pixels) is walked exactly once in each direction, so the complex is a closed,
    # consistently oriented surface with V − E + F = npix − 2 npix + (npix + 2) = 2.
    cells = refine.poincare_hopf(derivatives(_quadratic_field(None)[0], nside))
    rows = [r[r >= 0] for r in cells.corners]
    rows = [r for r in rows if r.size]
    npix = 12 * nside * nside
    assert len(rows) == npix + 2
    assert sum(r.size == 3 for r in rows) == 8 and all(r.size in (3, 4) for r in rows)
    edges = [(int(r[m]), int(r[(m + 1) % r.size])) for r in rows for m in range(r.size)]
    assert len(edges) == len(set(edges)) == 2 * 2 * npix
    assert set(edges) == {(j, i) for i, j in edges}
    # Each edge joins pixels that share a pixel edge (healpy: the neighbours W, N, E, S of
    # get_all_neighbours are corner neighbours, SW, NW, NE, SE edge neighbours).
    nb = hp.get_all_neighbours(nside, np.arange(npix))[[0, 2, 4, 6]].T
    assert all(j in nb[i] for i, j in edges)


@pytest.mark.parametrize("nside, lmax, seed", [(16, 30, 1), (64, 150, 2), (128, 383, 3)])
def test_poincare_hopf_indices_sum_to_two(nside, lmax, seed):
    # Random fields down to 1.5 pixels per wavelength: exactly 2, whatever the sampling.
    rng = np.random.default_rng(seed)
    alm = _random_alm(rng, lmax)
    cells = refine.poincare_hopf(derivatives(alm, nside))
    assert int(cells.index.sum(dtype=np.int64)) == 2
    assert set(np.unique(cells.index)) <= {-1, 0, 1}


@pytest.mark.parametrize("nside, lmax", [(1, 3), (2, 5), (4, 11), (8, 23), (64, 150)])
def test_cell_indices_with_small_triangle_areas_are_the_geodesic_ones(nside, lmax):
    # From Nside 8 the indices take each cell's area as half its triple products: only its sign
    # and its size against π enter the rounding. Every cell's index must be the one from the
    # exact geodesic areas, exactly (integers); Nside 1-4 check that the approximation would
    # hold even where the pipeline keeps the exact areas (cells of up to ~1 sr).
    from saddlestack._refine_kernels import cell_indices

    d = derivatives(_random_alm(np.random.default_rng(nside), lmax), nside)
    cells = refine.poincare_hopf(d)
    vec = _pixel_vectors(d)
    # the pixel centres are healpy's to rounding (sin, cos of θ and φ: a few ulp, 1.8e-15 seen)
    np.testing.assert_allclose(vec, np.array(hp.pix2vec(nside, np.arange(vec.shape[0]))).T, rtol=0, atol=4e-15)
    exact, small = (np.empty(cells.corners.shape[0], np.int8) for _ in range(2))
    grad = np.ascontiguousarray(d.grad)
    cell_indices(cells.corners, vec, grad, exact, True)
    cell_indices(cells.corners, vec, grad, small, False)
    np.testing.assert_array_equal(small, exact)
    np.testing.assert_array_equal(cells.index, exact)
    assert int(exact.sum(dtype=np.int64)) == 2


def test_atan2_approx_is_within_its_bound_and_keeps_atan2s_branch():
    # The cells' turns (cell_indices): |error| <= ATAN2_ERR against math.atan2 over 12 decades
    # of |x|, |y| and around the unit circle, and the same value at the axes and the signed
    # zeros (the branch at ±π decides which of two cells gets a turn of π). ATAN2_ERR is twice
    # the polynomial's measured 2.5e-7: the indices only need the turns within ~π/4 each.
    import math

    from numba import njit

    from saddlestack._refine_kernels import ATAN2_ERR, _atan2_approx

    f = njit(lambda y, x: _atan2_approx(y, x))
    rng = np.random.default_rng(0)
    n = 100_000
    ys = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, n)
    xs = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, n)
    a = np.linspace(-np.pi, np.pi, 20001)
    ys, xs = np.concatenate([ys, np.sin(a)]), np.concatenate([xs, np.cos(a)])
    err = max(abs(f(y, x) - math.atan2(y, x)) for y, x in zip(ys, xs))
    assert err <= ATAN2_ERR
    for y in (0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300):
        for x in (0.0, -0.0, 1.0, -1.0):
            exact = math.atan2(y, x)
            assert abs(f(y, x) - exact) <= ATAN2_ERR and math.copysign(1.0, f(y, x)) == math.copysign(1.0, exact)
            if y == 0.0 or x == 0.0:
                assert f(y, x) == exact


@pytest.mark.parametrize("nside, lmax", [(8, 23), (64, 190), (256, 700)])
def test_cell_indices_with_approximate_turns_are_the_exact_ones(nside, lmax):
    # Every index is an integer rounded from a sum within 2e-6 rad of 2π times it: the
    # polynomial atan2 must give the same integers as math.atan2, cell for cell, down to
    # 1.4 pixels per wavelength.
    from saddlestack._refine_kernels import cell_indices

    d = derivatives(_random_alm(np.random.default_rng(nside + 1), lmax), nside)
    cells = refine.poincare_hopf(d)
    vec = _pixel_vectors(d)
    exact = np.empty(cells.corners.shape[0], np.int8)
    cell_indices(cells.corners, vec, np.ascontiguousarray(d.grad), exact, False, True)
    np.testing.assert_array_equal(cells.index, exact)
    assert np.count_nonzero(exact) > 0


@pytest.mark.parametrize("nside", [1, 4, 64])
def test_cell_centroids_are_the_numpy_ones_bit_for_bit(nside):
    # The cell seeds' centroids (refine._cell_seeds): the kernel must add the corners in
    # NumPy's order, so the seeds, and with them the catalogue, stay the same bits. Every cell,
    # the three-corner ones included (the 8 vertices where base pixels meet in threes).
    from saddlestack._refine_kernels import cell_centroids

    cells = refine.poincare_hopf(derivatives(_random_alm(np.random.default_rng(1), 2 * nside), nside))
    rows = np.flatnonzero((cells.corners >= 0).any(1))  # (rows of a dropped vertex have none)
    corners = cells.corners[rows]
    have = corners >= 0
    assert (~have).any()
    ref = (cells.vec[np.where(have, corners, 0)] * have[..., None]).sum(1)
    ref /= np.linalg.norm(ref, axis=1)[:, None]
    out = np.empty((rows.size, 3))
    cell_centroids(cells.corners, rows, cells.vec, out)
    np.testing.assert_array_equal(out, ref)


def _pixel_vectors(d):
    """Pixel centres as 3-d vectors (ring_vectors), from healpy's ring layout: the vectors
    cell_indices takes."""
    from saddlestack._refine_kernels import ring_vectors

    theta, phi = hp.pix2ang(d.nside, np.arange(12 * d.nside * d.nside))
    info = {"theta": np.unique(theta), "nphi": np.unique(theta, return_counts=True)[1]}
    start = np.concatenate([[0], np.cumsum(info["nphi"])[:-1]])
    vec = np.empty((theta.size, 3))
    ring_vectors(info["theta"], phi[start], info["nphi"], start, vec)
    return vec


@pytest.mark.parametrize("nside", [1, 16])
def test_tangent_gradients_are_the_spherical_basis_ones(nside):
    # The cells' turns take sin θ (g_θ e_θ + g_φ e_φ) from the pixel's unit vector (sin θ cos φ
    # = x ...): against e_θ, e_φ from healpy's θ, φ with NumPy's sin and cos, to rounding. 1e-14
    # of |g|: a few ulp of each product; a swapped or sign-flipped basis vector, or g_θ and g_φ
    # exchanged, is off by O(sin θ |g|). Every pixel, the polar rings included.
    from numba import njit

    from saddlestack._refine_kernels import _tangent_gradient

    f = njit(lambda vec, g, i: _tangent_gradient(vec, g, i))
    npix = 12 * nside * nside
    theta, phi = hp.pix2ang(nside, np.arange(npix))
    g = np.random.default_rng(nside).normal(size=(2, npix)) * 100.0
    vec = np.ascontiguousarray(np.array(hp.pix2vec(nside, np.arange(npix))).T)
    e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], 1)
    e_phi = np.stack([-np.sin(phi), np.cos(phi), np.zeros(npix)], 1)
    want = np.sin(theta)[:, None] * (g[0][:, None] * e_theta + g[1][:, None] * e_phi)
    got = np.array([f(vec, g, i) for i in range(npix)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 * np.abs(g).max())


def _random_alm(rng, lmax):
    alm = (rng.normal(size=hp.Alm.getsize(lmax)) + 1j * rng.normal(size=hp.Alm.getsize(lmax))) / np.sqrt(2)
    alm[:lmax + 1] = alm[:lmax + 1].real * np.sqrt(2)
    ell = hp.Alm.getlm(lmax)[0]
    return alm / (1.0 + ell)


@pytest.mark.parametrize("rotation", [None, (40.0, 25.0, 70.0)], ids=["poles-and-seam", "rotated"])
def test_poincare_hopf_cells_hold_the_known_critical_points(rotation):
    # The ℓ = 2 field has its six critical points at ±R e_i; with R = 1 they sit on the poles
    # and on the φ = 0 seam. Exactly the cells containing them (located by geometry, not
    # by the index) have a non-zero index, of the right sign.
    alm, R = _quadratic_field(rotation)
    cells = refine.poincare_hopf(derivatives(alm, 32))
    roots = np.concatenate([R.T, -R.T])
    charge = np.array([1, -1, 1, 1, -1, 1])  # max, saddle, min, and the antipodes
    rows = refine.locate(cells, *hp.vec2ang(roots))
    assert np.all(rows >= 0)
    expected = np.zeros(cells.index.size, int)
    np.add.at(expected, rows, charge)
    np.testing.assert_array_equal(cells.index, expected)


def test_dual_corners_are_built_once_per_nside_and_read_only():
    """The dual cells depend on the grid alone, so an ensemble's skies of one Nside share one
    build (0.4 s at Nside 1024). Shared arrays must be read-only: a consumer writing into them
    would corrupt every later search. Another Nside replaces the cached one."""
    from saddlestack.refine import _dual_corners

    corners, south = _dual_corners(16)
    again = _dual_corners(16)
    assert again[0] is corners and again[1] is south
    assert not corners.flags.writeable and not south.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        corners[0, 0] = 1
    other, _ = _dual_corners(8)
    assert other.shape == (12 * 8**2 + 4 * 8 + 1, 4)
    assert _dual_corners(16)[0] is not corners  # rebuilt (maxsize 1), with the same cells
    np.testing.assert_array_equal(_dual_corners(16)[0], corners)


@pytest.mark.parametrize("nside", [1, 2, 4, 8, 32, 128])
def test_north_vertex_cells_are_ducc0s_neighbours(nside):
    """The ring-by-ring corners (HEALPix's ring2xyf and xyf2ring, re-implemented in numba) must
    be ducc0's NW, N, NE neighbours of every pixel, exactly: the rows left to ducc0 (faces'
    northern edges) and all the others. Nside 1 is all edges; 128 has every kind of ring. The
    pipeline's int32 rows must hold the same indices as int64 ones."""
    import ducc0

    from saddlestack._refine_kernels import north_vertex_cells
    from saddlestack.refine import _dual_corners

    npix = 12 * nside**2
    nb = ducc0.healpix.Healpix_Base(nside, "RING").neighbors(np.arange(npix))
    rows = np.empty((npix, 4), np.int64)
    north_vertex_cells(nside, rows)
    np.testing.assert_array_equal(rows[:, 0], np.arange(npix))
    inside = rows[:, 1] >= 0
    x, y, _ = hp.pix2xyf(nside, np.arange(npix))
    np.testing.assert_array_equal(inside, (x < nside - 1) & (y < nside - 1))
    np.testing.assert_array_equal(rows[inside, 1:], nb[inside, 2:5])
    rows32 = np.empty((npix, 4), np.int32)  # the pipeline's dtype (12 Nside² < 2³¹)
    north_vertex_cells(nside, rows32)
    np.testing.assert_array_equal(rows32, rows)
    # the whole construction: ducc0's neighbours everywhere, then the seam rows dropped
    expected = np.concatenate([np.arange(npix)[:, None], nb[:, 2:5]], axis=1)
    corners, south = _dual_corners(nside)
    assert corners.dtype == np.int32
    seam = hp.xyf2pix(nside, np.repeat(np.arange(nside), 4), nside - 1, np.tile(np.arange(4), nside))
    expected[seam[seam != 0]] = -1
    np.testing.assert_array_equal(corners[:npix], expected)
    nb_s = nb[south]
    np.testing.assert_array_equal(corners[npix:], np.stack([south, nb_s[:, 6], nb_s[:, 7], nb_s[:, 0]], axis=1))


@pytest.mark.parametrize("n, span", [(0, 10), (1, 10), (7, 3), (5000, 100), (200_000, 2**44)])
def test_first_occurrences_are_the_ones_np_unique_indexes(n, span):
    """Newton's dedupe keeps the first point of each (fine pixel, sign) key: the hash-table
    kernel must mark exactly the elements ``np.unique(return_index=True)`` picks, the first
    of each key in index order, with many repeats (span << n) and with few (keys up to 2⁴⁵,
    the range of the Nside-2²⁰ keys)."""
    from saddlestack._refine_kernels import first_occurrences

    rng = np.random.default_rng(n)
    keys = rng.integers(0, span, n).astype(np.int64) * 2 + rng.integers(0, 2, n)
    out = np.empty(n, bool)
    first_occurrences(keys, out)
    ref = np.zeros(n, bool)
    ref[np.unique(keys, return_index=True)[1]] = True
    assert np.array_equal(out, ref)


@pytest.mark.parametrize("ncell, nroot", [(1, 0), (50, 200), (100_000, 30_000)])
def test_index_mismatch_is_the_dense_difference(ncell, nroot):
    """The completeness check's cells of non-zero mismatch, found per root, must be exactly
    those of the dense formula it replaced: index − (np.add.at of the roots' signs into their
    cells), its np.flatnonzero and values; with roots outside every cell (row −1), signs 0
    (det H = 0), several roots in a cell and indices beyond ±1."""
    from saddlestack._refine_kernels import index_mismatch

    rng = np.random.default_rng(ncell + nroot)
    index = rng.choice(np.array([-1, 0, 0, 0, 1, 2], np.int8), ncell)
    rows = rng.integers(-1, ncell, nroot).astype(np.int64)
    signs = rng.integers(-1, 2, nroot).astype(np.int64)
    total = np.zeros(ncell, np.int64)
    np.add.at(total, rows[rows >= 0], signs[rows >= 0])
    dense = index - total
    cells, values = index_mismatch(index, np.flatnonzero(index).astype(np.int64), rows, signs)
    np.testing.assert_array_equal(cells, np.flatnonzero(dense))
    np.testing.assert_array_equal(values, dense[np.flatnonzero(dense)])


@pytest.mark.parametrize("n, radius", [(0, 1e-3), (1, 1e-3), (3000, 2e-2), (20000, 3e-8), (20000, 1e-6)])
def test_cluster_firsts_are_the_kd_tree_components_firsts(n, radius):
    """The root merge keeps the lowest index of each cluster of equal-sign points within
    ``radius`` (chord), chains included. Reference: scipy's cKDTree.query_pairs, its pairs
    of equal sign, connected_components and np.unique(return_index=True), the code it
    replaced. The points come in tight groups (copies moved by Gaussian offsets of 0.9 radius
    an axis, so that chains form and some pairs straddle the radius) about random centres, at
    the poles and on cube faces of the kernel's grid (x = 0 and z = 0 are faces for the two
    small radii), with random signs in -1, 0, +1."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from saddlestack._refine_kernels import cluster_firsts

    rng = np.random.default_rng(n)
    centres = rng.normal(size=(max(n // 4, 4), 3))
    centres[:4] = [[0, 0, 1], [0, 0, -1], [0, 1, 0], [1e-9, 0.6, 0.8]]
    centres /= np.linalg.norm(centres, axis=1)[:, None]
    vec = centres[rng.integers(0, len(centres), n)] + rng.normal(size=(n, 3)) * 0.9 * radius
    vec /= np.maximum(np.linalg.norm(vec, axis=1)[:, None], 1e-300)
    sign = rng.integers(-1, 2, n).astype(np.int64)
    out = np.empty(n, bool)
    cluster_firsts(vec.reshape(n, 3), sign, radius, out)
    ref = np.zeros(n, bool)
    if n:
        pairs = cKDTree(vec).query_pairs(radius, output_type="ndarray")
        pairs = pairs[sign[pairs[:, 0]] == sign[pairs[:, 1]]]
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        ref[np.unique(labels, return_index=True)[1]] = True
        assert 0 < ref.sum() < n or n < 3  # the groups do merge
    np.testing.assert_array_equal(out, ref)
