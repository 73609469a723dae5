"""Numba kernels of the Newton refinement (:mod:`saddlestack.refine`); see only clean arrays.

Each is one pass over ~10⁶ points (seeds, Newton steps, root merges) or ~10⁷ pixels (seed
classification), without temporaries but the hash tables of :func:`first_occurrences` and
:func:`cluster_firsts` and the per-cell counts of :func:`index_mismatch`. The Hessian
eigenvalues are :func:`saddlestack.hessian.hessian_eigenvalues` itself, compiled here.
Tested against independent references in ``tests/test_refine_kernels.py``:
spherical-trigonometry destinations, LAPACK solves and eigenvectors, ``np.unique``, scipy's
k-d tree and connected components, dense numpy sums, and a field with known critical points.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .hessian import hessian_eigenvalues

from ._healpix import _JPLL, _JRLL

_eigenvalues = njit(cache=True, inline="always")(hessian_eigenvalues)

#: ``newton_update`` status codes.
ACTIVE, CONVERGED, LOST, DROPPED = 0, 1, 2, 3


@njit(cache=True, inline="always")
def _step(g0, g1, h0, h1, h2):
    """Newton step δ = −H⁻¹g in the (e_θ, e_φ) frame; singular when det H ≈ 0 or not finite."""
    det = h0 * h1 - h2 * h2
    scale = abs(h0) + abs(h1) + abs(h2)
    singular = not (abs(det) > 1e-14 * scale * scale)
    if singular:
        det = 1.0
    d_t = -(h1 * g0 - h2 * g1) / det
    d_p = -(-h2 * g0 + h0 * g1) / det
    if not (math.isfinite(d_t) and math.isfinite(d_p)):
        singular = True
    return d_t, d_p, singular


@njit(cache=True, inline="always")
def _move_vec(theta, phi, d_t, d_p):
    """Follow the great circle from (θ, φ) along d_θ e_θ + d_φ e_φ (radians of arc): the new
    θ, φ and unit vector (x, y, z). ``d_t``, ``d_p`` not both zero."""
    s = math.hypot(d_t, d_p)
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(phi), math.cos(phi)
    ut, up = d_t / s, d_p / s
    cs, ss = math.cos(s), math.sin(s)
    qx = cs * st * cp + ss * (ut * ct * cp - up * sp)
    qy = cs * st * sp + ss * (ut * ct * sp + up * cp)
    qz = cs * ct - ss * ut * st
    th = math.atan2(math.hypot(qx, qy), qz)
    ph = math.atan2(qy, qx)
    if ph < 0.0:
        ph += 2.0 * math.pi
    if ph >= 2.0 * math.pi:
        ph = 0.0
    return th, ph, qx, qy, qz


@njit(cache=True, inline="always")
def _move(theta, phi, d_t, d_p):
    """Follow the great circle from (θ, φ) along d_θ e_θ + d_φ e_φ (radians of arc)."""
    if d_t == 0.0 and d_p == 0.0:
        return theta, phi
    th, ph, _, _, _ = _move_vec(theta, phi, d_t, d_p)
    return th, ph


@njit(cache=True, parallel=True)
def move_points(theta, phi, d_t, d_p, out_theta, out_phi):
    """Vectorised :func:`_move` (outputs may alias the inputs)."""
    for i in prange(theta.size):
        out_theta[i], out_phi[i] = _move(theta[i], phi[i], d_t[i], d_p[i])


@njit(cache=True, parallel=True)
def newton_update(theta, phi, idx, g, h, start, tol, max_step, max_travel, status):
    """One Newton iteration of the points ``idx`` (g, h: their exact derivatives, (2, n), (3, n)).

    Moves θ[idx], φ[idx] in place by the step clipped to ``max_step`` and writes ``status``
    (n,): CONVERGED when the step was already below ``tol``, LOST when H is singular or the
    point has strayed more than ``max_travel`` (chord) from ``start`` (N, 3), DROPPED when it
    converged out there, else ACTIVE.
    """
    for k in prange(idx.size):
        i = idx[k]
        d_t, d_p, singular = _step(g[0, k], g[1, k], h[0, k], h[1, k], h[2, k])
        step = math.hypot(d_t, d_p)
        done = step < tol and not singular
        th, ph = theta[i], phi[i]
        if not done and not singular and step > 0.0:
            clip = min(1.0, max_step / step)
            # the new unit vector comes with the move: no trigonometry for the travel test
            th, ph, qx, qy, qz = _move_vec(th, ph, d_t * clip, d_p * clip)
            theta[i], phi[i] = th, ph
        else:
            st = math.sin(th)
            qx, qy, qz = st * math.cos(ph), st * math.sin(ph), math.cos(th)
        dx = qx - start[i, 0]
        dy = qy - start[i, 1]
        dz = qz - start[i, 2]
        gone = singular or math.sqrt(dx * dx + dy * dy + dz * dz) > max_travel
        if done:
            status[k] = DROPPED if gone else CONVERGED
        else:
            status[k] = LOST if gone else ACTIVE


@njit(cache=True, parallel=True)
def newton_record(idx, status, g, h, positive, converged, lost, active, grad, hess):
    """The bookkeeping of one Newton iteration (after :func:`newton_update`), in one pass: for
    each point i = idx[k], ``positive[i]`` = det H > 0 (h, (3, n)); by ``status[k]``: CONVERGED
    sets ``converged[i]`` and keeps its derivatives g, h in ``grad``, ``hess`` (2, N), (3, N),
    LOST sets ``lost[i]``, and every status but ACTIVE clears ``active[i]``. Returns the number
    converged. (The same as numpy's masked assignments, ~12 passes over the points, bit for bit.)"""
    n_conv = 0
    for k in prange(idx.size):
        i = idx[k]
        positive[i] = h[0, k] * h[1, k] - h[2, k] * h[2, k] > 0
        s = status[k]
        if s == CONVERGED:
            converged[i] = True
            grad[0, i] = g[0, k]
            grad[1, i] = g[1, k]
            hess[0, i] = h[0, k]
            hess[1, i] = h[1, k]
            hess[2, i] = h[2, k]
            n_conv += 1
        elif s == LOST:
            lost[i] = True
        if s != ACTIVE:
            active[i] = False
    return n_conv


@njit(cache=True, parallel=True)
def classify_seeds(g, h, claim, soft_ratio, soft_reach, kind, a, b, c, d):
    """Seed kind of every pixel, from its exact gradient g (2, n) and Hessian h (3, n).

    kind 1 (Taylor): the Newton step (a, b) lands within ``claim`` (radians) of the pixel.
    kind 2 (pair): otherwise, when the Hessian is nearly degenerate (|λ_soft| < ``soft_ratio``
    |λ_stiff|), the stiff-direction step (a, b) is within ``claim`` and the soft-direction
    step within ``soft_reach``; (c, d) is the soft unit eigenvector (its sign is arbitrary:
    pair seeds go both ways along it). kind 0: neither.
    """
    for i in prange(kind.size):
        g0, g1 = g[0, i], g[1, i]
        h0, h1, h2 = h[0, i], h[1, i], h[2, i]
        d_t, d_p, singular = _step(g0, g1, h0, h1, h2)
        kind[i] = 0
        # (squares, not math.hypot: libm's call is not inlined; 0.48 -> 0.35 s at Nside 1024,
        # with every kind and step of the default sky the same)
        if d_t * d_t + d_p * d_p < claim * claim and not singular:
            kind[i] = 1
            a[i], b[i] = d_t, d_p
            continue
        lam_p, lam_m = _eigenvalues(h0, h1, h2)
        if abs(lam_m) < abs(lam_p):
            lam_soft, lam_stiff = lam_m, lam_p
        else:
            lam_soft, lam_stiff = lam_p, lam_m
        if not (abs(lam_soft) < soft_ratio * abs(lam_stiff)) or lam_soft == 0.0:
            continue
        # soft eigenvector of [[h0, h2], [h2, h1]]: (h2, λ − h0) or (λ − h1, h2), the longer one
        v0, v1 = h2, lam_soft - h0
        w0, w1 = lam_soft - h1, h2
        if w0 * w0 + w1 * w1 > v0 * v0 + v1 * v1:
            v0, v1 = w0, w1
        norm = math.hypot(v0, v1)
        if norm == 0.0:
            continue
        us0, us1 = v0 / norm, v1 / norm
        ust0, ust1 = -us1, us0
        stiff_step = -(g0 * ust0 + g1 * ust1) / lam_stiff
        soft_step = -(g0 * us0 + g1 * us1) / lam_soft
        if abs(stiff_step) < claim and abs(soft_step) < soft_reach:
            kind[i] = 2
            a[i], b[i] = stiff_step * ust0, stiff_step * ust1
            c[i], d[i] = us0, us1


# -- Poincaré–Hopf cells -----------------------------------------------------------------------
#: Bound on |:func:`_atan2_approx` − atan2| (radians; 2.5e-7 measured), for the turns of the
#: Poincaré–Hopf cells (:func:`cell_indices`).
ATAN2_ERR = 5e-7

#: atan(a) ≈ a Σ_k c_k a^{2k} on [0, 1], highest power first: a near-minimax fit (Lawson's
#: reweighted least squares, 7 terms), within 2.5e-7 rad of arctan on 2·10⁵ points of [0, 1].
_ATAN_COEF = (0.006811788887756312, -0.0336042145096814, 0.07962367821059893, -0.13233343542092985,
              0.19807816452819532, -0.3331736826067906, 0.9999961116920002)


@njit(cache=True, inline="always")
def _atan2_approx(y, x):
    """atan2(y, x) to :data:`ATAN2_ERR`, with atan2's sign and branch: (−π, π], and the sign of
    y, −0.0 included (so ±π falls where atan2 puts it). atan on [0, 1] by the odd polynomial
    :data:`_ATAN_COEF`, then the octant's reflections."""
    ay = abs(y)
    ax = abs(x)
    hi = max(ax, ay)
    if hi == 0.0:
        return math.copysign(math.pi if math.copysign(1.0, x) < 0.0 else 0.0, y)
    a = min(ax, ay) / hi
    s = a * a
    p = 0.0
    for c in _ATAN_COEF:
        p = p * s + c
    r = a * p
    if ay > ax:
        r = 0.5 * math.pi - r
    if math.copysign(1.0, x) < 0.0:
        r = math.pi - r
    return math.copysign(r, y)


@njit(cache=True, inline="always")
def _turn(vec, gvec, i, j, approx=False):
    """Angle, in (−π, π], from the parallel transport of the tangent vector gvec[i] along the
    great circle from vec[i] to vec[j], to gvec[j] (positive anticlockwise about vec[j]);
    ``approx``: by :func:`_atan2_approx`."""
    return _turn_between(vec, i, j, gvec[i, 0], gvec[i, 1], gvec[i, 2], gvec[j, 0], gvec[j, 1], gvec[j, 2], approx)


@njit(cache=True, inline="always")
def _tangent_gradient(vec, g, i):
    """The gradient (g_θ, g_φ) = g[:, i] at the unit vector vec[i] = (x, y, z) as a 3-d tangent
    vector along g_θ e_θ + g_φ e_φ, times sin θ: (g_θ z x − g_φ y, g_θ z y + g_φ x, −g_θ sin²θ),
    with sin²θ = x² + y² (no square root, no division; sin θ > 0 at every pixel centre). A turn
    depends only on the two vectors' directions, so the factor is of no account. The cells'
    turns take it here rather than from an (npix, 3) array: that array was 300 MB of fresh
    memory at Nside 1024, about 1 s of page faults on the virtual machines of CI."""
    x, y, z = vec[i, 0], vec[i, 1], vec[i, 2]
    gt, gp = g[0, i], g[1, i]
    a = gt * z
    return a * x - gp * y, a * y + gp * x, -gt * (x * x + y * y)


@njit(cache=True, inline="always")
def _turn_between(vec, i, j, vx, vy, vz, ux, uy, uz, approx):
    """:func:`_turn` of the tangent vectors v at vec[i] and u at vec[j]."""
    # Rodrigues rotation about A = vec[i] × vec[j] (|A| = sin, vec[i]·vec[j] = cos of the angle
    # between the points): w = v cos + A × v + A (A·v) / (1 + cos), since (1 − cos)/sin² =
    # 1/(1 + cos). Only w's direction matters, so w (1 + cos) (> 0) is taken: no division,
    # where the unit axis took a square root and three (~20% off `cell_indices`).
    ax = vec[i, 1] * vec[j, 2] - vec[i, 2] * vec[j, 1]
    ay = vec[i, 2] * vec[j, 0] - vec[i, 0] * vec[j, 2]
    az = vec[i, 0] * vec[j, 1] - vec[i, 1] * vec[j, 0]
    c = vec[i, 0] * vec[j, 0] + vec[i, 1] * vec[j, 1] + vec[i, 2] * vec[j, 2]
    c1 = 1.0 + c
    ad = ax * vx + ay * vy + az * vz
    wx = (vx * c + (ay * vz - az * vy)) * c1 + ax * ad
    wy = (vy * c + (az * vx - ax * vz)) * c1 + ay * ad
    wz = (vz * c + (ax * vy - ay * vx)) * c1 + az * ad
    vx, vy, vz = wx, wy, wz
    cx = vy * uz - vz * uy
    cy = vz * ux - vx * uz
    cz = vx * uy - vy * ux
    sy = vec[j, 0] * cx + vec[j, 1] * cy + vec[j, 2] * cz
    sx = vx * ux + vy * uy + vz * uz
    return _atan2_approx(sy, sx) if approx else math.atan2(sy, sx)


@njit(cache=True, inline="always")
def _triple(vec, i, j, k):
    """vec[i] · (vec[j] × vec[k]): twice the area of a small geodesic triangle, with its sign."""
    return (vec[i, 0] * (vec[j, 1] * vec[k, 2] - vec[j, 2] * vec[k, 1])
            + vec[i, 1] * (vec[j, 2] * vec[k, 0] - vec[j, 0] * vec[k, 2])
            + vec[i, 2] * (vec[j, 0] * vec[k, 1] - vec[j, 1] * vec[k, 0]))


@njit(cache=True, inline="always")
def _triangle_area(vec, i, j, k):
    """Signed area of the geodesic triangle (i, j, k) (positive anticlockwise seen from outside)."""
    dots = 1.0
    for a, b in ((i, j), (j, k), (k, i)):
        dots += vec[a, 0] * vec[b, 0] + vec[a, 1] * vec[b, 1] + vec[a, 2] * vec[b, 2]
    return 2.0 * math.atan2(_triple(vec, i, j, k), dots)


@njit(cache=True, inline="always")
def _count(corners, c):
    """Number of corners of cell ``c`` (−1 marks a missing one)."""
    k = 0
    for m in range(4):
        if corners[c, m] >= 0:
            k += 1
    return k


@njit(cache=True, inline="always")
def _present(corners, c):
    """The corners of cell ``c`` in order, missing ones skipped (a tuple, no allocation)."""
    a, b, d, e = corners[c, 0], corners[c, 1], corners[c, 2], corners[c, 3]
    if d < 0:
        return (a, b, e, e)
    return (a, b, d, e)


@njit(cache=True, parallel=True)
def cell_indices(corners, vec, g, index, exact_area, exact_turns=False):
    """Poincaré–Hopf index of ∇f around each cell of pixel centres.

    ``corners`` (n, 4): the pixel indices of each cell in cyclic order, −1 for a missing
    corner (a triangle); ``vec`` (npix, 3) the pixel centres, ``g`` (2, npix) the gradient
    (g_θ, g_φ) there (:func:`_tangent_gradient`). The index is (Σ turn + signed area) / 2π
    around the cell, taken anticlockwise: the turns of the gradient between neighbouring corners, each measured
    against the parallel transport along the edge, plus the holonomy of that transport
    (the geodesic polygon's area, by Gauss–Bonnet). Each edge's turn is computed from its
    lower-numbered end, so the two cells sharing an edge see exactly opposite turns and the
    indices of a closed complex sum to its Euler characteristic. Writes ``index`` (n,) int8.

    Σ turn + area is 2π times an integer, so the area matters only through its sign (the
    cell's orientation) and as long as it could move the rounding, i.e. for cells of area
    near π. ``exact_area`` False (cells far smaller: Nside >= 8) takes the sign and size from
    the triple products (the small-triangle limit, area ≈ triple / 2, whose sign is exact);
    True, the geodesic areas (:func:`_triangle_area`).

    For the same reason the turns need not be exact: they come from :func:`_atan2_approx`
    (within :data:`ATAN2_ERR`; ``exact_turns`` True: ``math.atan2``), which moves the at most
    four turns' sum by < 2e-6 rad from 2π times the index, and keeps each edge's two turns
    exactly opposite. 27% off this kernel (1.24 → 0.91 s at Nside 1024, 2 threads), with
    every index of that sky the same.
    """
    two_pi = 2.0 * math.pi
    approx = not exact_turns
    for c in prange(corners.shape[0]):
        loop = _present(corners, c)
        k = _count(corners, c)
        total = 0.0
        for m in range(k):
            i, j = loop[m], loop[(m + 1) % k]
            lo, hi = (i, j) if i < j else (j, i)
            vx, vy, vz = _tangent_gradient(vec, g, lo)
            ux, uy, uz = _tangent_gradient(vec, g, hi)
            turn = _turn_between(vec, lo, hi, vx, vy, vz, ux, uy, uz, approx)
            total += turn if i < j else -turn
        area = 0.0
        for m in range(1, k - 1):
            if exact_area:
                area += _triangle_area(vec, loop[0], loop[m], loop[m + 1])
            else:
                area += 0.5 * _triple(vec, loop[0], loop[m], loop[m + 1])
        w = round((total + area) / two_pi)
        index[c] = -w if area < 0.0 else w


@njit(cache=True, parallel=True)
def cell_centroids(corners, rows, vec, out):
    """Unit vector of the centroid of each cell ``rows`` (the mean of its corners' unit vectors,
    normalised; each row must have a corner) into ``out`` (n, 3). The sums run in NumPy's
    order, so the bits are those of ``(vec[corners[rows]] * have).sum(1)`` divided by its
    ``np.linalg.norm`` (which took 0.3 s of gathers at Nside 1024)."""
    for k in prange(rows.size):
        c = rows[k]
        x = y = z = 0.0
        for m in range(corners.shape[1]):
            i = corners[c, m]
            if i >= 0:
                x += vec[i, 0]
                y += vec[i, 1]
                z += vec[i, 2]
            else:  # as the NumPy form did (0 times row 0): the same signed zeros
                x += 0.0 * vec[0, 0]
                y += 0.0 * vec[0, 1]
                z += 0.0 * vec[0, 2]
        norm = math.sqrt(x * x + y * y + z * z)
        out[k, 0] = x / norm
        out[k, 1] = y / norm
        out[k, 2] = z / norm


@njit(cache=True, inline="always")
def _tangent_vector(st, ct, sp, cp, gt, gp):
    """g_θ e_θ + g_φ e_φ as a 3-d vector at the point of sin θ, cos θ, sin φ, cos φ."""
    return gt * ct * cp - gp * sp, gt * ct * sp + gp * cp, -gt * st


@njit(cache=True, parallel=True)
def ring_vectors(ring_theta, ring_phi0, ring_nphi, ring_start, vec):
    """Unit vectors ``vec`` (npix, 3) of the pixel centres of a RING grid, ring by ring from
    each ring's θ, φ₀ and length (φ_j = φ₀ + 2πj/nphi)."""
    for r in prange(ring_theta.size):
        st, ct = math.sin(ring_theta[r]), math.cos(ring_theta[r])
        dphi = 2.0 * math.pi / ring_nphi[r]
        for j in range(ring_nphi[r]):
            i = ring_start[r] + j
            ph = ring_phi0[r] + j * dphi
            vec[i, 0], vec[i, 1], vec[i, 2] = st * math.cos(ph), st * math.sin(ph), ct


@njit(cache=True, inline="always")
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@njit(cache=True)
def cluster_firsts(vec, sign, radius, out):
    """``out[i]``: point i is the lowest-numbered of its cluster, the points joined by chords
    <= ``radius`` between points of equal ``sign`` (and their chains); the points that
    ``np.unique(labels, return_index=True)`` of the connected components of
    ``cKDTree.query_pairs(radius)`` (kept to equal signs) picks, which this replaced.

    The points (unit vectors ``vec``, n × 3) are put in cubes of side L >= ``radius`` of a
    grid over [−1, 1]³, each cube's points chained from an open-addressing hash table of the
    cube keys; a point's neighbours within ``radius`` lie in its cube or in the adjacent ones
    on the sides it is within ``radius`` of, and are joined by union-find whose roots are the
    lowest indices."""
    n = vec.shape[0]
    side = max(radius, 4.0 / 2.0**20)  # <= 2^19 + 1 cubes an axis: 20 bits each in a key
    r2 = radius * radius
    cube = np.empty((n, 3), np.int64)
    keys = np.empty(n, np.int64)
    for i in range(n):
        for a in range(3):
            cube[i, a] = int(math.floor((vec[i, a] + 1.0) / side))
        keys[i] = (cube[i, 0] << 40) | (cube[i, 1] << 20) | cube[i, 2]
    size = 2
    bits = 1
    while size < 2 * n:
        size *= 2
        bits += 1
    mask = size - 1
    shift = np.uint64(64 - bits)
    table = np.full(size, -1, np.int64)  # a cube key's slot: the last point put in that cube
    chain = np.empty(n, np.int64)        # the point put in the same cube before, or −1
    for i in range(n):
        j = np.int64((np.uint64(keys[i]) * np.uint64(0x9E3779B97F4A7C15)) >> shift) & mask
        while table[j] >= 0 and keys[table[j]] != keys[i]:
            j = (j + 1) & mask
        chain[i] = table[j]
        table[j] = i
    parent = np.arange(n)
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for i in range(n):
        for a in range(3):  # adjacent cubes only on the sides within radius (radius <= side)
            f = (vec[i, a] + 1.0) / side - cube[i, a]
            lo[a] = -1 if f * side <= radius else 0
            hi[a] = 1 if (1.0 - f) * side <= radius else 0
        for dx in range(lo[0], hi[0] + 1):
            for dy in range(lo[1], hi[1] + 1):
                for dz in range(lo[2], hi[2] + 1):
                    cx, cy, cz = cube[i, 0] + dx, cube[i, 1] + dy, cube[i, 2] + dz
                    if cx < 0 or cy < 0 or cz < 0:
                        continue
                    key = (cx << 40) | (cy << 20) | cz
                    t = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift) & mask
                    while table[t] >= 0 and keys[table[t]] != key:
                        t = (t + 1) & mask
                    j = table[t]
                    while j >= 0:
                        jj = j
                        j = chain[j]
                        if jj <= i or sign[jj] != sign[i]:
                            continue
                        d0 = vec[i, 0] - vec[jj, 0]
                        d1 = vec[i, 1] - vec[jj, 1]
                        d2 = vec[i, 2] - vec[jj, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 <= r2:
                            ri = _find(parent, i)
                            rj = _find(parent, jj)
                            if ri < rj:
                                parent[rj] = ri
                            elif rj < ri:
                                parent[ri] = rj
    for i in range(n):
        out[i] = _find(parent, i) == i


@njit(cache=True)
def index_mismatch(index, nonzero, rows, signs):
    """Cells where ``index`` differs from the sum of ``signs`` (+1, −1) of the roots in them
    (``rows``: each root's cell, −1 for none), given ``nonzero``, the cells of non-zero index:
    (cells, sorted; index less that sum in each). The cells are those of ``nonzero`` and
    ``rows``, so the work is per root, not per cell: :func:`saddlestack.refine.cell_mismatch`
    on 12.6M cells at Nside 1024 made and subtracted full-size arrays (0.13 s a call)."""
    acc = np.zeros(index.size, np.int32)
    for c in nonzero:
        acc[c] = index[c]
    for r in range(rows.size):
        if rows[r] >= 0:
            acc[rows[r]] -= signs[r]
    cells = np.empty(nonzero.size + rows.size, np.int64)
    values = np.empty(nonzero.size + rows.size, np.int64)
    n = 0
    for src in range(2):
        group = nonzero if src == 0 else rows
        for c in group:
            if c >= 0 and acc[c] != 0:
                cells[n] = c
                values[n] = acc[c]
                acc[c] = 0  # reported once
                n += 1
    order = np.argsort(cells[:n])
    return cells[:n][order], values[:n][order]


@njit(cache=True)
def first_occurrences(keys, out):
    """``out[i]``: ``keys[i]`` (int64 >= 0) does not occur in ``keys[:i]``; the elements that
    ``np.unique(keys, return_index=True)`` indexes, by one pass with an open-addressing hash
    table instead of a sort (Newton's per-iteration dedupe: 53 -> 18 ms for 10⁶ keys)."""
    n = keys.size
    size = 2
    bits = 1
    while size < 2 * n:
        size *= 2
        bits += 1
    table = np.full(size, -1, np.int64)
    mask = size - 1
    shift = np.uint64(64 - bits)
    for i in range(n):
        k = keys[i]
        # Fibonacci hashing: the top bits of k times 2⁶⁴/φ
        j = np.int64((np.uint64(k) * np.uint64(0x9E3779B97F4A7C15)) >> shift) & mask
        while True:
            t = table[j]
            if t == -1:
                table[j] = k
                out[i] = True
                break
            if t == k:
                out[i] = False
                break
            j = (j + 1) & mask


@njit(cache=True, parallel=True)
def locate_in_cells(points, candidates, corners, vec, out):
    """For each point (n, 3 unit vectors), the first of its candidate cells (n, m; −1 = none)
    whose geodesic polygon (``corners`` rows, −1 for a missing corner) contains it; −1 if none."""
    for r in prange(points.shape[0]):
        out[r] = -1
        px, py, pz = points[r, 0], points[r, 1], points[r, 2]
        for q in range(candidates.shape[1]):
            c = candidates[r, q]
            if c < 0:
                continue
            loop = _present(corners, c)
            k = _count(corners, c)
            pos = 0
            neg = 0
            for m in range(k):
                i, j = loop[m], loop[(m + 1) % k]
                cx = vec[i, 1] * vec[j, 2] - vec[i, 2] * vec[j, 1]
                cy = vec[i, 2] * vec[j, 0] - vec[i, 0] * vec[j, 2]
                cz = vec[i, 0] * vec[j, 1] - vec[i, 1] * vec[j, 0]
                side = px * cx + py * cy + pz * cz
                if side >= 0.0:
                    pos += 1
                if side <= 0.0:
                    neg += 1
            if k >= 3 and (pos == k or neg == k):
                out[r] = c
                break



@njit(cache=True, parallel=True)
def pair_turns(vec, gvec, out):
    """:func:`_turn` from row k to row n + k of ``vec``/``gvec`` (2n, 3), for k < n: the turns
    of ∇f along n independent segments (the windings of :func:`saddlestack.refine.region_indices`)."""
    n = out.size
    for k in prange(n):
        out[k] = _turn(vec, gvec, k, n + k)


@njit(cache=True, parallel=True)
def loop_turns(vec, gvec, k, out):
    """:func:`_turn` along every side of closed polygons: ``vec``/``gvec`` (n k, 3) hold n loops
    of ``k`` vertices each, in order; ``out`` (n k,) gets the turn from vertex m to vertex
    m + 1 of its loop (the last to the first). The windings of
    :func:`saddlestack.refine.region_indices`, without the copies of a rolled pair list."""
    for r in prange(out.size):
        base = r - r % k
        out[r] = _turn(vec, gvec, r, base + (r - base + 1) % k)


@njit(cache=True, parallel=True)
def vec_angles(vec, lo, hi, theta, phi):
    """θ (clipped to [lo, hi]) and φ in [0, 2π) of unit vectors ``vec`` (n, 3), as
    ``healpy.vec2ang`` (θ = acos z / |v|, φ = atan2(y, x))."""
    two_pi = 2.0 * math.pi
    for r in prange(vec.shape[0]):
        x, y, z = vec[r, 0], vec[r, 1], vec[r, 2]
        t = math.acos(z / math.sqrt(x * x + y * y + z * z))
        theta[r] = min(max(t, lo), hi)
        p = math.atan2(y, x)
        phi[r] = p + two_pi if p < 0.0 else p


@njit(cache=True, parallel=True)
def tangent_vectors(theta, phi, g, out):
    """Tangent vectors g_θ e_θ + g_φ e_φ (n, 3) at (θ, φ) from g (2, n)."""
    for r in prange(theta.size):
        out[r, 0], out[r, 1], out[r, 2] = _tangent_vector(math.sin(theta[r]), math.cos(theta[r]), math.sin(phi[r]),
                                                          math.cos(phi[r]), g[0, r], g[1, r])


@njit(cache=True, parallel=True)
def polygon_areas(pts, out):
    """Signed area of each geodesic polygon ``pts`` (n, k, 3) (vertices in order), as the fan
    of triangles from its first vertex (:func:`_triangle_area`'s formula)."""
    for r in prange(pts.shape[0]):
        poly = pts[r]
        total = 0.0
        for m in range(1, poly.shape[0] - 1):
            total += _triangle_area(poly, 0, m, m + 1)
        out[r] = total


# -- the dual complex's cells ---------------------------------------------------------------------


@njit(cache=True, inline="always")
def _xyf2ring(nside, ix, iy, face):
    """RING index of the pixel (ix, iy) of base face ``face`` (HEALPix ``xyf2ring``)."""
    jr = _JRLL[face] * nside - ix - iy - 1  # ring, 1 .. 4 nside − 1
    if jr < nside:
        nr, before, kshift = jr, 2 * jr * (jr - 1), 0
    elif jr <= 3 * nside:
        nr, before, kshift = nside, 2 * nside * (nside - 1) + (jr - nside) * 4 * nside, (jr - nside) & 1
    else:
        nr = 4 * nside - jr
        nr, before, kshift = nr, 12 * nside * nside - 2 * nr * (nr + 1), 0
    jp = (_JPLL[face] * nr + ix - iy + 1 + kshift) // 2
    if jp < 1:
        jp += 4 * nside
    return before + jp - 1


@njit(cache=True, parallel=True)
def north_vertex_cells(nside, corners):
    """Rows p of ``corners`` (npix, 4): p and its NW, N and NE neighbours (the order of
    HEALPix's ``neighbours``, RING), which surround its north vertex; −1 in the rows of the
    pixels on a face's northern edges (x or y = nside − 1), whose neighbours lie on other faces
    (the caller takes those from ducc0). Ring by ring: each pixel's face and (x, y) follow
    HEALPix's ``ring2xyf`` without its square root, the neighbours its ``xyf2ring``."""
    nring = 4 * nside - 1
    for i in prange(nring):
        iring = i + 1
        if iring < nside:
            nr, start, kshift = iring, 2 * iring * (iring - 1), 0
        elif iring <= 3 * nside:
            nr, start, kshift = nside, 2 * nside * (nside - 1) + (iring - nside) * 4 * nside, (iring + nside) & 1
        else:
            nr = 4 * nside - iring
            nr, start, kshift = nr, 12 * nside * nside - 2 * nr * (nr + 1), 0
        npx = 4 * nr
        for j in range(npx):
            iphi = j + 1
            if iring < nside:
                face = (iphi - 1) // nr
            elif iring <= 3 * nside:
                tmp = iring - nside
                ifm = (iphi - ((tmp + 1) >> 1) + nside - 1) // nside
                ifp = (iphi - ((2 * nside + 1 - tmp) >> 1) + nside - 1) // nside
                face = (ifp | 4) if ifp == ifm else (ifp if ifp < ifm else ifm + 8)
            else:
                face = (iphi - 1) // nr + 8
            irt = iring - (2 + (face >> 2)) * nside + 1
            ipt = 2 * iphi - _JPLL[face] * nr - kshift - 1
            if ipt >= 2 * nside:
                ipt -= 8 * nside
            ix = (ipt - irt) >> 1
            iy = (-ipt - irt) >> 1
            p = start + j
            corners[p, 0] = p
            if ix + 1 < nside and iy + 1 < nside:
                corners[p, 1] = _xyf2ring(nside, ix, iy + 1, face)
                corners[p, 2] = _xyf2ring(nside, ix + 1, iy + 1, face)
                corners[p, 3] = _xyf2ring(nside, ix + 1, iy, face)
            else:
                corners[p, 1] = -1
                corners[p, 2] = -1
                corners[p, 3] = -1
