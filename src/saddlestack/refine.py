"""Exact critical points: Newton iteration to the zeros of ∇f off the HEALPix grid.

The grid method (minima of |∇f|² among neighbours) both over-counts (minima of |∇f|² that
are not zeros) and under-counts (a saddle and an extremum closer than about a pixel leave a
single minimum of |∇f|²). Refinement therefore does not start from those minima alone:

1. *Taylor seeds*: every pixel makes a one-step Newton estimate δ = −H⁻¹∇f from the exact
   grid derivatives; a pixel whose estimate lands within ``claim`` pixels of it proposes
   a root there.
2. *Pair seeds*: where the Hessian is nearly degenerate (|λ_soft| < ``soft_ratio`` |λ_stiff|),
   a close saddle–extremum pair may sit along the soft direction: seeds go to the valley
   floor (the stiff-direction Newton step), ±0.4 pixel along the soft direction.
3. *Cell seeds* (Poincaré–Hopf): the index of ∇f around every cell of the dual HEALPix
   complex (:func:`poincare_hopf`; the indices sum to 2 exactly) is +1 for a cell holding an
   extremum and −1 for a saddle; every cell of non-zero index seeds its centroid and the
   one-step estimates of its corner pixels, so no isolated critical point goes unseeded.
4. Seeds are de-duplicated on a fine sub-pixel grid, then Newton-iterated on the sphere,
   with δ evaluated exactly from the a_ℓm at arbitrary points
   (:class:`saddlestack.torus.TorusEvaluator`: one transform, then a window sum per point).
5. *Checks*: the roots are counted in the cells (re-searching where they disagree with the
   cell indices) and finally in every pixel of an Nside/64 grid against the winding of the
   exact ∇f around it (:func:`region_indices`), which certifies N_max + N_min − N_saddle = 2
   (``stats["completion"]``; docs/theory.md). Points that
   do not converge within ``max_travel`` pixels of their seed are dropped, and roots reached
   from several seeds are merged.

All seeds share iterations. Every returned point is a zero of ∇f to |δ| < ``tol`` radians.

This module returns plain arrays (:class:`Roots`); :mod:`saddlestack.critical` alone turns
them into a :class:`~saddlestack.critical.CriticalPoints` catalogue.
"""
from __future__ import annotations

import functools
import logging
import math
from typing import NamedTuple

import numpy as np

from . import _healpix as hpx
from ._refine_kernels import (ACTIVE, CONVERGED, LOST, cell_centroids, cell_indices, classify_seeds,
                              first_occurrences, locate_in_cells, loop_turns, move_points, newton_record, newton_update,
                              north_vertex_cells, pair_turns, polygon_areas, ring_vectors, tangent_vectors,
                              vec_angles)
from .hessian import Derivatives, PointEvaluator
from .threads import n_threads, with_numba_threads

__all__ = ["Roots", "Cells", "refine_points", "newton", "move", "poincare_hopf"]

log = logging.getLogger(__name__)


class Roots(NamedTuple):
    """Exact zeros of ∇f (plain arrays, one column per root, in no particular order)."""

    theta: np.ndarray
    """(N,) colatitude, radians."""
    phi: np.ndarray
    """(N,) longitude, radians."""
    value: np.ndarray
    """(N,) f, µK."""
    grad: np.ndarray
    """(2, N) (∂_θ f, ∂_φ f / sin θ), µK/rad: the residual gradient."""
    hessian: np.ndarray
    """(3, N) (H_θθ, H_φφ, H_θφ), µK/rad²."""
    stats: dict
    """``newton`` (the :func:`newton` stats), ``tol``, ``exhaustive``."""


def _vec(theta, phi) -> np.ndarray:
    """Unit vectors (N, 3), C-contiguous for the kernels."""
    return np.ascontiguousarray(hpx.ang2vec(theta, phi))


def move(theta, phi, d_theta, d_phi):
    """Follow the great circle from (θ, φ) along the tangent vector d_θ e_θ + d_φ e_φ
    (radians of arc); return the new (θ, φ), θ in [0, π], φ in [0, 2π)."""
    shape = np.broadcast(theta, phi, d_theta, d_phi).shape
    # writable C copies: the kernel then compiles for one signature (a read-only view is another)
    t, p, dt, dp = (np.require(np.broadcast_to(np.asarray(x, np.float64), shape), requirements=("C", "W")).ravel()
                    for x in (theta, phi, d_theta, d_phi))
    out_t, out_p = np.empty_like(t), np.empty_like(p)
    move_points(t, p, dt, dp, out_t, out_p)
    return out_t.reshape(shape), out_p.reshape(shape)


#: Points a Newton iteration evaluates and steps at once (:func:`newton`).
NEWTON_BLOCK = 1 << 18


@with_numba_threads
def newton(alm, theta, phi, *, max_step: float, max_travel: float, tol: float = 1e-9, max_iter: int = 6,
           dedupe_nside: int | None = None, full_iters: int | None = None, patience: int | None = None,
           known=None, nthreads=None):
    """Newton-iterate points to zeros of ∇f on the sphere.

    Parameters
    ----------
    alm : ndarray, PointEvaluator or TorusEvaluator
        Coefficients of the field (healpy ordering), or an evaluator built from them.
    theta, phi : ndarray
        Starting points, radians.
    max_step : float
        Longest step allowed per iteration, radians (a trust region).
    max_travel : float
        A point further than this (chord, radians) from its start is abandoned.
    tol : float
        Converged when the Newton step is shorter than this, radians.
    dedupe_nside : int or sequence of int, optional
        After each iteration, active points sharing a pixel of this (fine) HEALPix grid and
        the sign of det H are heading for the same root: only one is kept. A sequence gives
        the grid of each iteration in turn (its last entry for the rest): coarser cells in the
        first iterations drop earlier the seeds that a Newton step has already brought
        together.
    full_iters : int, optional
        Evaluate the Hessian only in the first ``full_iters`` iterations; later iterations
        reuse each point's last Hessian (a chord step) and evaluate only the gradient, which
        costs about 40% of a full evaluation. Near a root H changes by O(step), so the chord
        step still converges fast once the steps are small.
    patience : int, optional
        Abandon a point whose |∇f| has not halved in this many iterations (``stats["stalled"]``):
        a point cycling in a trust region, far from any root, would otherwise iterate to
        ``max_iter``. Newton's convergence near a root halves |∇f| at every step.
    known : tuple of ndarray, optional
        ``(theta, phi, hessian)`` of roots already found. With ``dedupe_nside``, an active
        point that enters the dedupe pixel of a known root of its det H sign is heading for
        that root, by the dedupe's own rule: it stops there (``stats["known"]``) instead of
        converging on a root that a merge with the known ones would then drop.

    Returns
    -------
    theta, phi : ndarray
        Final positions of converged points.
    grad, hessian : ndarray (2, N), (3, N)
        Exact derivatives at the last evaluation (a step shorter than ``tol`` before the root;
        with ``full_iters`` < ``max_iter`` the Hessian may be a few steps older: ``stats``
        gives how many points and the longest distance, in radians, between where their
        Hessian was evaluated and the root).
    stats : dict
        ``iterations``, ``seeds``, ``lost`` (abandoned), ``unconverged``, ``converged_per_iteration``,
        ``hessian_lag_max``, ``n_hessian_lagged``.
    """
    ev = alm if hasattr(alm, "gradient") else PointEvaluator(alm, nthreads=nthreads)
    theta = np.array(theta, dtype=np.float64)
    phi = np.array(phi, dtype=np.float64)
    start = _vec(theta, phi)
    n = theta.size
    active = np.ones(n, bool)
    converged = np.zeros(n, bool)
    lost = np.zeros(n, bool)
    grad = np.zeros((2, n))
    hess = np.zeros((3, n))
    positive = np.zeros(n, bool)  # det H > 0 at each point's last evaluation (the dedupe's sign)
    hess_at = start.copy() if full_iters is not None else None  # where each H was last evaluated
    if patience is not None:
        best = np.full(n, np.inf)  # smallest |∇f|² so far
        improved_at = np.zeros(n, np.int64)
    stalled = 0
    per_iter = []
    active_per_iter = []
    iterations = 0
    dropped_known = 0
    known_keys = {}  # dedupe grid -> sorted keys (pixel, sign) of the known roots

    def keys_of_known(grid):
        if grid not in known_keys:
            kt, kp, kh = known
            pos = (kh[0] * kh[1] - kh[2] ** 2) > 0
            known_keys[grid] = np.sort(2 * hpx.ang2pix(grid, kt, kp) + pos)
        return known_keys[grid]

    # The points in the evaluator's fastest order, found once: they move by a pixel at most,
    # so each iteration's active points, taken in this order, stay (nearly) in it, and the
    # evaluator need not sort them again (every update below is per point: the order changes
    # no result).
    perm = ev.locality_order(theta, phi) if hasattr(ev, "locality_order") else None
    fast = {} if perm is None else {"ordered": True}
    for iterations in range(1, max_iter + 1):
        active_idx = np.flatnonzero(active) if perm is None else perm[active[perm]]
        if active_idx.size == 0:
            break
        active_per_iter.append(int(active_idx.size))
        n_conv = 0
        # by blocks of the active points: each point's step depends on it alone, so the result
        # is the same, and the iteration's temporaries (derivatives, partials, steps: ~140
        # bytes a point) are a block's, not 0.3 GB of fresh memory for 2.2M seeds
        for lo in range(0, active_idx.size, NEWTON_BLOCK):
            idx = active_idx[lo:lo + NEWTON_BLOCK]
            if full_iters is None or iterations <= full_iters:
                _, g, h = ev(theta[idx], phi[idx], value=False, **fast)
                if full_iters is not None:  # (the chord steps reuse every point's last H)
                    hess[:, idx] = h
                    hess_at[idx] = hpx.ang2vec(theta[idx], phi[idx])
            else:
                g = ev.gradient(theta[idx], phi[idx], **fast)
                h = np.ascontiguousarray(hess[:, idx])
            status = np.empty(idx.size, np.int8)
            newton_update(theta, phi, idx, g, h, start, tol, max_step, max_travel, status)
            if patience is not None:
                g2 = g[0] ** 2 + g[1] ** 2
                better = g2 < 0.25 * best[idx]
                best[idx[better]] = g2[better]
                improved_at[idx[better]] = iterations
                stall = (status == ACTIVE) & (iterations - improved_at[idx] >= patience)
                status[stall] = LOST
                stalled += int(stall.sum())
            # det H's sign, and by status: converged (keeping the derivatives of its last
            # evaluation), lost, inactive; one pass (numpy's masked assignments took 0.40 s over
            # the six iterations of the default Nside-1024 sky's first pass, this 0.08 s)
            n_conv += int(newton_record(idx, status, g, np.ascontiguousarray(h), positive, converged, lost, active,
                                        grad, hess))
        per_iter.append(n_conv)
        if dedupe_nside is not None:
            # one point per fine pixel and Hessian sign: a saddle and an extremum closer
            # than a fine pixel are both kept
            still = np.flatnonzero(active)
            grid = dedupe_nside if np.ndim(dedupe_nside) == 0 else dedupe_nside[min(iterations, len(dedupe_nside)) - 1]
            fine = hpx.ang2pix(int(grid), theta[still], phi[still])
            fine = 2 * fine + positive[still]
            if known is not None and known[0].size:
                ref = keys_of_known(int(grid))
                at = np.minimum(np.searchsorted(ref, fine), ref.size - 1)
                hit = ref[at] == fine
                active[still[hit]] = False
                dropped_known += int(np.count_nonzero(hit))
                still, fine = still[~hit], fine[~hit]
            first = np.empty(still.size, bool)
            first_occurrences(fine, first)
            active[still[~first]] = False
    lag = (np.linalg.norm(hpx.ang2vec(theta[converged], phi[converged]) - hess_at[converged], axis=1)
           if full_iters is not None else np.zeros(0))
    stats = {"iterations": iterations, "seeds": n, "lost": int(lost.sum()),
             "unconverged": int((~converged & ~lost).sum()), "converged_per_iteration": per_iter,
             "active_per_iteration": active_per_iter, "stalled": stalled, "known": dropped_known,
             "hessian_lag_max": float(lag.max()) if lag.size else 0.0,
             "n_hessian_lagged": int(np.count_nonzero(lag > 0))}
    return theta[converged], phi[converged], grad[:, converged], hess[:, converged], stats


class Cells(NamedTuple):
    """The dual cell complex of a HEALPix grid and the Poincaré–Hopf index of ∇f on each cell
    (:func:`poincare_hopf`)."""

    corners: np.ndarray
    """(npix + 4 nside + 1, 4) RING pixels of each cell in cyclic order, −1 for a missing
    corner (all −1: no cell); int32 up to Nside 13377, int64 beyond. Row p < npix is the cell
    about the north vertex of pixel p, row npix + k the cell about the south vertex of pixel
    ``south[k]``."""
    index: np.ndarray
    """(ncells,) int8: +1 (extremum), −1 (saddle), 0, or another integer."""
    vec: np.ndarray
    """(npix, 3) unit vectors of the pixel centres."""
    south: np.ndarray
    """(4 nside + 1,) the pixels whose south-vertex cells follow the npix north-vertex rows."""


@functools.lru_cache(maxsize=1)
def _dual_corners(nside: int):
    """Corner pixels (RING) of the cells of pixel centres about each vertex of the pixel grid.

    Kept for the last Nside (read-only arrays): the cells depend on the grid alone, and an
    ensemble searches many skies of one Nside in a process (Nside 1024: 0.3-0.6 s a sky, for
    200 MB of int32 corners that the search holds anyway at its peak).

    In a base face's own coordinates a pixel (x, y) has its north vertex at (x+1, y+1), so
    the north vertices of its pixels are all the face's vertices but those on its two
    southern edges. Across the sphere that counts the vertices of the seams between the
    northern faces twice (both faces' northern edges) and those between the southern faces
    never, with the three-pixel vertices at z = −2/3 (the equatorial faces' south corners)
    and the south pole. So: the cells about north vertices, less those of the northern
    faces' y = nside−1 pixels (kept once for the north pole), plus the cells about the south
    vertices of the southern faces' y = 0 pixels (the seams, and the pole once) and of the
    equatorial faces' south-corner pixels.

    Returns ``corners`` (npix + 4 nside + 1, 4): rows 0..npix−1 the north-vertex cell of
    pixel p (all −1 where dropped), then the south-vertex cells of the pixels ``south``.
    """
    import ducc0

    base = ducc0.healpix.Healpix_Base(nside, "RING")
    npix = 12 * nside * nside
    # get_all_neighbours order: SW, W, NW, N, NE, E, SE, S. About the north vertex of p the
    # pixels are p (south of it), NW, N (missing where three pixels meet), NE; about its
    # south vertex: p, SE, S, SW. Both run the same way round.
    north = np.arange(nside)
    seam = hpx.xyf2pix(nside, np.repeat(north, 4), nside - 1, np.tile(np.arange(4), nside))
    south = np.concatenate([hpx.xyf2pix(nside, np.repeat(np.arange(1, nside), 4), 0,
                                       np.tile(np.arange(8, 12), nside - 1)),
                            hpx.xyf2pix(nside, [0] * 5, 0, [8, 4, 5, 6, 7])]).astype(np.int64)
    # int32 while the pixel indices fit (12 Nside² < 2³¹: Nside <= 13377): half the memory
    # (Nside 2048: 0.8 GB, not 1.6 GB, held for the run's last Nside) and of the kernels' reads
    corners = np.empty((npix + south.size, 4), np.int32 if npix + south.size < 2**31 else np.int64)
    # Inside a face, ring by ring (0.15 s at Nside 1024, 2 threads, against 1.1 s for ducc0's
    # neighbours of every pixel); on the faces' northern edges, whose neighbours lie on other
    # faces, from ducc0.
    north_vertex_cells(nside, corners[:npix])
    edge = np.arange(2 * nside - 1)
    ex = np.minimum(edge, nside - 1)  # (0..nside−1, nside−1), then (nside−1, nside−2..0)
    ey = np.where(edge < nside, nside - 1, 2 * nside - 2 - edge)
    edge_pix = hpx.xyf2pix(nside, np.tile(ex, 12), np.tile(ey, 12), np.repeat(np.arange(12), edge.size))
    corners[edge_pix, 1:] = base.neighbors(edge_pix.astype(np.int64), nthreads=n_threads())[:, 2:5]
    corners[seam[seam != 0]] = -1
    nb = base.neighbors(south, nthreads=n_threads())
    corners[npix:] = np.stack([south, nb[:, 6], nb[:, 7], nb[:, 0]], axis=1)
    corners.setflags(write=False)
    south.setflags(write=False)
    return corners, south


def poincare_hopf(derivs: Derivatives) -> Cells:
    """Poincaré–Hopf index of the grid gradient on every cell of the dual HEALPix complex.

    The complex's cells are the polygons of pixel centres about each vertex of the pixel
    grid (4 pixels, 3 at the 8 vertices where base pixels meet in threes, the 4 polar pixels
    at each pole); its edges join pixels that share an edge. It has npix vertices, 2 npix
    edges and npix + 2 cells, so it closes into a sphere, and the indices sum to 2 exactly
    (each edge's turn enters its two cells with opposite signs; the areas sum to 4π). A cell
    with index +1 holds an extremum and −1 a saddle, unless several critical points share it
    or one sits on an edge where ∇f turns by more than π between two pixels.
    """
    from ._legendre import ring_info

    nside = derivs.nside
    npix = 12 * nside * nside
    corners, south = _dual_corners(nside)
    info = ring_info(nside)
    vec = np.empty((npix, 3))
    ring_vectors(info["theta"], info["phi0"], info["nphi"].astype(np.int64), info["ringstart"].astype(np.int64), vec)
    index = np.empty(corners.shape[0], np.int8)
    # below Nside 8 a cell's area is not small against π: the exact geodesic areas
    grad = np.ascontiguousarray(derivs.grad)
    cell_indices(corners, vec, grad, index, nside < 8, False)  # (every argument given: one compiled signature)
    return Cells(corners=corners, index=index, vec=vec, south=south)


def locate(cells: Cells, theta, phi) -> np.ndarray:
    """Row of ``cells`` whose polygon contains each point (−1 if none was found): a point in
    pixel P lies in the cell of one of P's four vertices, which is a north- or south-vertex
    cell of P or of one of its neighbours."""
    import ducc0

    npix = cells.vec.shape[0]
    nside = hpx.npix2nside(npix)
    theta = np.asarray(theta, np.float64)
    pix = hpx.ang2pix(nside, theta, phi)
    nb = ducc0.healpix.Healpix_Base(nside, "RING").neighbors(pix, nthreads=n_threads())
    near = np.concatenate([pix[:, None], nb], axis=1)
    order = np.argsort(cells.south)
    k = np.clip(np.searchsorted(cells.south, near, sorter=order), 0, cells.south.size - 1)
    south_row = np.where(cells.south[order[k]] == near, npix + order[k], -1)
    cand = np.concatenate([near, south_row], axis=1)
    out = np.empty(pix.size, np.int64)
    locate_in_cells(_vec(theta, phi), np.ascontiguousarray(cand), cells.corners, cells.vec, out)
    return out


def _merge(theta, phi, radius, hessian=None):
    """Indices of unique points: one per cluster of points closer than ``radius`` (chord) and,
    given their Hessians, of the same index sign: a saddle and an extremum are two roots
    however close (a pair 2.7e-4 pixel apart was found at Nside 1024), while one root reached
    from several seeds is found to within ~``tol``. The lowest index of each cluster is kept
    (:func:`saddlestack._refine_kernels.cluster_firsts`)."""
    from ._refine_kernels import cluster_firsts

    n = theta.size
    if n == 0:
        return np.arange(0)
    sign = np.zeros(n, np.int64) if hessian is None else \
        np.sign(hessian[0] * hessian[1] - hessian[2] ** 2).astype(np.int64)
    first = np.empty(n, bool)
    cluster_firsts(_vec(theta, phi), sign, float(radius), first)
    return np.flatnonzero(first)


def _sorted_unique(x: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-d integer array by sorting: numpy 2.4's hashing route takes 1.6 s
    for 1.9M pixel indices, this 0.04 s."""
    x = np.sort(np.asarray(x).ravel())
    if x.size:
        x = x[np.concatenate([[True], x[1:] != x[:-1]])]
    return x


def _all_pixel_seeds(nside: int, pixsize: float):
    """Every pixel centre, and four points 0.35 pixel from it on the diagonals."""
    theta, phi = hpx.pix2ang(nside, np.arange(12 * nside * nside))
    out_t, out_p = [theta], [phi]
    for k in range(4):
        a = 0.25 * np.pi + 0.5 * np.pi * k
        t, p = move(theta, phi, 0.35 * pixsize * np.cos(a), 0.35 * pixsize * np.sin(a))
        out_t.append(t)
        out_p.append(p)
    return np.concatenate(out_t), np.concatenate(out_p)


def _seeds(derivs: Derivatives, pixsize: float, *, claim: float, soft_ratio: float, soft_reach: float,
           chunk: int = 1 << 22):
    """Taylor and pair seeds (θ, φ) from the grid derivatives, processed in chunks."""
    nside = derivs.nside
    out_t, out_p = [], []
    npix = 12 * nside * nside
    kind = np.empty(min(chunk, npix), np.int8)
    a, b, c, d = (np.empty(min(chunk, npix)) for _ in range(4))
    for lo in range(0, npix, chunk):
        n = min(chunk, npix - lo)
        classify_seeds(derivs.grad[:, lo:lo + n], derivs.hessian[:, lo:lo + n], claim * pixsize, soft_ratio,
                       soft_reach * pixsize, kind[:n], a[:n], b[:n], c[:n], d[:n])
        # Taylor seeds: one Newton step from the pixel centre.
        pix = np.flatnonzero(kind[:n] == 1)
        theta, phi = hpx.pix2ang(nside, pix + lo)
        move_points(theta, phi, a[pix], b[pix], theta, phi)
        out_t.append(theta)
        out_p.append(phi)
        # Pair seeds: to the valley floor, then ±0.4 pixel along the soft direction.
        pix = np.flatnonzero(kind[:n] == 2)
        theta0, phi0 = hpx.pix2ang(nside, pix + lo)
        for sign in (1.0, -1.0):
            off = sign * 0.4 * pixsize
            theta, phi = np.empty_like(theta0), np.empty_like(phi0)
            move_points(theta0, phi0, a[pix] + off * c[pix], b[pix] + off * d[pix], theta, phi)
            out_t.append(theta)
            out_p.append(phi)
    theta, phi = np.concatenate(out_t), np.concatenate(out_p)
    # Seeds in the same 1/8-pixel cell head for the same root: keep one.
    _, first = np.unique(hpx.ang2pix(8 * nside, theta, phi), return_index=True)
    return theta[first], phi[first]


def _cell_seeds(cells: Cells, derivs: Derivatives, pixsize: float, rows=None):
    """Seeds in the cells of non-zero index (or in ``rows``): each cell's centroid, and the
    one-step Newton estimate from each corner pixel that lands within a pixel of it."""
    rows = np.flatnonzero(cells.index) if rows is None else np.asarray(rows, np.int64)
    corners = cells.corners[rows]
    have = corners >= 0
    centre = np.empty((rows.size, 3))
    cell_centroids(cells.corners, rows, cells.vec, centre)
    theta, phi = hpx.vec2ang(centre)
    out_t, out_p = [theta], [phi]
    nside = derivs.nside
    pix = _sorted_unique(corners[have])
    g, h = derivs.grad[:, pix], derivs.hessian[:, pix]
    det = h[0] * h[1] - h[2] ** 2
    ok = np.abs(det) > 0
    det = np.where(ok, det, 1.0)
    d_t = -(h[1] * g[0] - h[2] * g[1]) / det
    d_p = -(-h[2] * g[0] + h[0] * g[1]) / det
    ok &= np.hypot(d_t, d_p) < 1.5 * pixsize
    theta, phi = hpx.pix2ang(nside, pix[ok])
    theta, phi = move(theta, phi, d_t[ok], d_p[ok])
    out_t.append(theta)
    out_p.append(phi)
    return np.concatenate(out_t), np.concatenate(out_p)


def _dedupe_seeds(theta, phi, nside):
    """Seeds in the same 1/8-pixel cell head for the same root: keep one."""
    _, first = np.unique(hpx.ang2pix(8 * nside, theta, phi), return_index=True)
    return theta[first], phi[first]


class _Clock:
    """Wall seconds of the named stages of one call, for ``stats["seconds"]``."""

    def __init__(self):
        import time

        self._now = time.perf_counter
        self._last = self._now()
        self.times = {}

    def __call__(self, name):
        now = self._now()
        self.times[name] = round(now - self._last, 3)
        self._last = now


def _turns(a, b, ga, gb):
    """Turn of ∇f along each segment a → b (the kernels' :func:`_turn`, one segment per row)."""
    out = np.empty(a.shape[0])
    pair_turns(np.ascontiguousarray(np.concatenate([a, b])), np.ascontiguousarray(np.concatenate([ga, gb])), out)
    return out


def _tangent(ev, vec, *, ordered: bool = False):
    """∇f at unit vectors ``vec`` (n, 3) as 3-d tangent vectors (only its direction is used:
    no exact transform near the poles, and a point on a pole is read 1e-9 rad from it).
    ``ordered``: the points follow each other closely (polygon sides), as the torus
    evaluator's ``ordered`` means; its locality sort is then skipped."""
    vec = np.ascontiguousarray(vec, np.float64)
    theta, phi = np.empty(vec.shape[0]), np.empty(vec.shape[0])
    vec_angles(vec, 1e-9, math.pi - 1e-9, theta, phi)
    if hasattr(ev, "partials"):
        g = ev.gradient(theta, phi, exact_poles=False, ordered=ordered)
    else:
        g = ev.gradient(theta, phi)
    out = np.empty((theta.size, 3))
    tangent_vectors(theta, phi, np.ascontiguousarray(g), out)
    return out


def _shared_boundaries(ev, nside_low: int, per_side: int):
    """The boundary polygons of every pixel of Nside ``nside_low`` (RING; the vertices of
    ``healpy.boundaries(step=per_side)``, in its order) and ∇f at their vertices as tangent
    vectors, each grid line evaluated once: in each base face the lines x = X/n and y = Y/n,
    sampled ``per_side`` times per pixel side, hold both pixels' sides along them (about half
    the evaluations of one polygon per pixel). Returns (npix, 4 per_side, 3) and (npix·4 per_side, 3)."""
    n, s = nside_low, per_side
    m = n * s + 1  # samples along one line
    line = np.arange(m) / (n * s)
    level = np.arange(n + 1) / n
    face = np.arange(12)[:, None, None]
    # lattice[d, f, L, j]: d = 0 the lines y = L/n (x = j/(n s)), d = 1 the lines x = L/n
    hx, hy = np.broadcast_to(line, (12, n + 1, m)), np.broadcast_to(level[:, None], (12, n + 1, m))
    lattice = np.stack([hpx.face_vec(hx, hy, face), hpx.face_vec(hy, hx, face)]).reshape(-1, 3)
    g_lattice = _tangent(ev, lattice, ordered=True)
    x, y, f = (a.astype(np.int64)[:, None] for a in hpx.pix2xyf(n, np.arange(12 * n * n)))
    i = np.arange(s)[None, :]

    def at(d, level_index, j):
        return ((d * 12 + f) * (n + 1) + level_index) * m + j

    # healpy.boundaries' order: the sides y = Y+1 (x falling), x = X (y falling), y = Y (x
    # rising), x = X+1 (y rising), from the corner (X+1, Y+1)
    rows = np.concatenate([at(0, y + 1, (x + 1) * s - i), at(1, x, (y + 1) * s - i),
                           at(0, y, x * s + i), at(1, x + 1, y * s + i)], axis=1)
    return np.ascontiguousarray(lattice[rows]), np.ascontiguousarray(g_lattice[rows.ravel()])


def region_indices(ev, nside_low: int, *, per_side: int, pixels=None, max_turn: float = math.pi / 4,
                   max_depth: int = 12) -> np.ndarray:
    """Index sum of the critical points inside every pixel of a coarse HEALPix grid (RING),
    from the winding of the exact ∇f along its boundary: (Σ turns + enclosed area) / 2π
    (Poincaré–Hopf on a disc, with the holonomy of parallel transport). The boundary is the
    geodesic polygon through ``per_side`` points per side (``healpy.boundaries``); a segment
    along which ∇f turns by more than ``max_turn`` is halved, recursively, so that the count
    stays right when a critical point lies close to the boundary (it is wrong only for one
    within ~2⁻¹² of a segment of it). The enclosed area is the polygon's own. ``pixels``: only
    these coarse pixels (RING), in that order."""
    if pixels is None:  # the whole sky: each side shared by two pixels is evaluated once
        pixels = np.arange(12 * nside_low * nside_low)
        pts, ga = _shared_boundaries(ev, nside_low, per_side)
    else:
        pixels = np.atleast_1d(np.asarray(pixels, np.int64))
        pts = np.ascontiguousarray(np.transpose(hpx.boundaries(nside_low, pixels, step=per_side).reshape(
            pixels.size, 3, -1), (0, 2, 1)))  # (npix_low, 4 per_side, 3)
        # the vertices of each polygon in order, the polygons in RING order: close neighbours
        ga = _tangent(ev, pts.reshape(-1, 3), ordered=True)
    npix_low = pixels.size
    k = pts.shape[1]
    a = pts.reshape(-1, 3)
    t = np.empty(a.shape[0])
    loop_turns(a, ga, k, t)
    split = (np.abs(t) > max_turn) & (max_depth > 0)
    total = np.where(split, 0.0, t).reshape(npix_low, k).sum(1)
    # the sides along which ∇f turns by more than max_turn are halved, recursively
    rows = np.flatnonzero(split)
    nxt = rows - rows % k + (rows % k + 1) % k
    region = rows // k
    a, b, ga, gb = a[rows], a[nxt], ga[rows], ga[nxt]
    for depth in range(1, max_depth + 1):
        if not region.size:
            break
        m = a + b
        m /= np.linalg.norm(m, axis=1)[:, None]
        gm = _tangent(ev, m)
        a, b = np.concatenate([a, m]), np.concatenate([m, b])
        ga, gb = np.concatenate([ga, gm]), np.concatenate([gm, gb])
        region = np.concatenate([region, region])
        t = _turns(a, b, ga, gb)
        split = (np.abs(t) > max_turn) & (depth < max_depth)
        total += np.bincount(region[~split], weights=t[~split], minlength=npix_low)
        a, b, ga, gb, region = a[split], b[split], ga[split], gb[split], region[split]
    area = np.empty(npix_low)
    polygon_areas(pts, area)  # signed: fan of triangles from the first vertex
    w = np.rint((total + area) / (2.0 * math.pi)).astype(np.int64)
    return np.where(area < 0, -w, w)


def _region_counts(nside_low, pixels, theta, phi, sign):
    """Index sum of the roots in each of the coarse pixels ``pixels`` (RING)."""
    where = hpx.ang2pix(nside_low, theta, phi)
    order = np.argsort(pixels)
    k = np.clip(np.searchsorted(pixels, where, sorter=order), 0, pixels.size - 1)
    hit = pixels[order[k]] == where
    out = np.zeros(pixels.size, np.int64)
    np.add.at(out, order[k[hit]], sign[hit])
    return out


def _net_groups(nside_low, diff):
    """Coarse pixels whose (winding − roots) ``diff`` is not zero, grouped with their
    disagreeing neighbours; returns the pixels of the groups whose net is not zero. A root
    within the sagitta of a boundary segment (~1e-7 rad) is counted by ``ang2pix`` in one
    pixel and by the winding polygon in the next: a ±1 pair of neighbours, net zero."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    bad = np.flatnonzero(diff)
    if not bad.size:
        return bad
    nb = hpx.get_all_neighbours(nside_low, bad).T  # (n, 8)
    pos = {int(p): i for i, p in enumerate(bad)}
    rows, cols = [], []
    for i, row in enumerate(nb):
        for p in row:
            j = pos.get(int(p))
            if j is not None:
                rows.append(i)
                cols.append(j)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(bad.size, bad.size))
    _, label = connected_components(graph, directed=False)
    net = np.bincount(label, weights=diff[bad])
    return bad[net[label] != 0]


def _localise(ev, nside, nside_low, bad, theta, phi, sign, *, samples_per_pixel: int = 4):
    """The smallest nested sub-pixels (down to 4 × 4 pixels of ``nside``) of the coarse pixels
    ``bad`` in which the roots' index sum still disagrees with the winding of ∇f; returns
    (nside of each, RING pixel). Where no child disagrees (a root on a child's edge) the
    parent is kept."""
    out = []
    cur, level = np.asarray(bad, np.int64), nside_low
    while cur.size and level * 4 < nside:
        child_level = 2 * level
        kids = hpx.nest2ring(child_level, (hpx.ring2nest(level, cur)[:, None] * 4 + np.arange(4)).ravel())
        wind = region_indices(ev, child_level, per_side=max(8, samples_per_pixel * nside // child_level),
                              pixels=kids)
        wrong = (wind != _region_counts(child_level, kids, theta, phi, sign)).reshape(-1, 4)
        stuck = ~wrong.any(axis=1)
        out += [(level, int(p)) for p in cur[stuck]]
        cur, level = kids[wrong.ravel()], child_level
    out += [(level, int(p)) for p in cur]
    return out


def _pairs_midpoints(theta, phi, sign, radius):
    """Midpoints of the pairs of roots of the same index sign closer than ``radius`` (chord):
    between two maxima on a ridge lies a saddle, between two saddles an extremum."""
    from scipy.spatial import cKDTree

    vec = hpx.ang2vec(theta, phi)
    pairs = cKDTree(vec).query_pairs(radius, output_type="ndarray")
    if len(pairs):
        pairs = pairs[sign[pairs[:, 0]] == sign[pairs[:, 1]]]
    if not len(pairs):
        return np.zeros(0), np.zeros(0)
    m = np.concatenate([f * vec[pairs[:, 0]] + (1 - f) * vec[pairs[:, 1]] for f in (0.5, 1 / 3, 2 / 3)])
    return hpx.vec2ang(m / np.linalg.norm(m, axis=1)[:, None])


def cell_mismatch(cells: Cells, theta, phi, hessian, rows=None, nonzero=None):
    """The cells whose Poincaré–Hopf index differs from the sum of the indices (+1 extremum,
    −1 saddle) of the roots that lie in them, none for a complete catalogue whose cells'
    indices are right: (cells, sorted; the index less that sum in each). ``rows``: the roots'
    cells (:func:`locate`), if already known; ``nonzero``: the cells of non-zero index
    (``np.flatnonzero(cells.index)``), likewise."""
    from ._refine_kernels import index_mismatch

    det = hessian[0] * hessian[1] - hessian[2] ** 2
    row = locate(cells, theta, phi) if rows is None else rows
    nonzero = np.flatnonzero(cells.index) if nonzero is None else nonzero
    return index_mismatch(cells.index, nonzero.astype(np.int64, copy=False), np.asarray(row, np.int64),
                          np.sign(det).astype(np.int64))


def mismatched_regions(cells: Cells, bad: np.ndarray, mismatch: np.ndarray):
    """The cells ``bad`` of non-zero ``mismatch`` (:func:`cell_mismatch`), grouped into regions of
    cells that share a corner pixel; returns the region label of each and the net mismatch of
    each region. A region whose net mismatch is zero is explained by roots that sit in a
    neighbouring cell (near a cell edge the grid's winding gives a root to the cell next door);
    a non-zero net means missing roots, or a cell whose index the grid got wrong (∇f turning
    by more than π between two pixels)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    corners = cells.corners[bad]
    rows = np.repeat(np.arange(bad.size), corners.shape[1])
    pix = corners.ravel()
    ok = pix >= 0
    # nodes: the cells, then the corner pixels they use (numbered among themselves)
    used = _sorted_unique(pix[ok])
    n = bad.size + used.size
    graph = coo_matrix((np.ones(int(ok.sum())), (rows[ok], bad.size + np.searchsorted(used, pix[ok]))), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    label = label[:bad.size]
    _, label = np.unique(label, return_inverse=True)
    net = np.bincount(label, weights=mismatch).astype(np.int64) if bad.size else np.zeros(0, np.int64)
    return label, net


def _pixel_seeds(nside, pix, pixsize, offsets):
    """Seeds at the given (δθ, δφ) offsets (in pixels) about each pixel centre."""
    theta, phi = hpx.pix2ang(nside, pix)
    out_t, out_p = [], []
    for a, b in offsets:
        t, p = move(theta, phi, a * pixsize, b * pixsize)
        out_t.append(t)
        out_p.append(p)
    return np.concatenate(out_t), np.concatenate(out_p)


def _with_neighbours(nside, pix):
    """``pix`` and every pixel next to one of them (RING, sorted, unique)."""
    nb = hpx.get_all_neighbours(nside, pix).ravel()
    return _sorted_unique(np.concatenate([pix, nb[nb >= 0]]))


def _add_roots(old, new, radius):
    """Concatenate two (θ, φ, grad, hessian, *per-root columns) sets of roots and merge the
    duplicates: :func:`_merge` of the concatenation, which keeps the old root of a cluster
    (the lowest index). ``old`` must be the output of a merge (no two of its roots of the same
    index sign closer than ``radius``)."""
    cols = [np.concatenate([a, b], axis=a.ndim - 1) for a, b in zip(old, new)]
    if cols[0].size == old[0].size:
        return tuple(cols)
    keep = _merge(cols[0], cols[1], radius, cols[3])
    return tuple(c[..., keep] for c in cols)


def _euler(hessian) -> int:
    det = hessian[0] * hessian[1] - hessian[2] ** 2
    return int(np.count_nonzero(det > 0) - np.count_nonzero(det < 0))


#: Roots closer than this (pixels) with the same index sign are one root found twice.
MERGE_RADIUS = 1e-4

#: Dedupe cells of the first pass's iterations 1, 2, …, as fractions of a pixel (then ``fine``);
#: None: the fine grid throughout.
FIRST_PASS_DEDUPE = (16, 64, 256)


def _first_pass_dedupe(nside, fine):
    if not FIRST_PASS_DEDUPE:
        return fine
    return [min(fine, nside * k) for k in FIRST_PASS_DEDUPE] + [fine]


#: Offsets (pixels) of the 4 × 4 lattice of seeds in each pixel of a region whose roots
#: disagree with its Poincaré–Hopf index (a 3 × 3 lattice left Euler 1 at Nside 256, 30′).
LATTICE = (-0.375, -0.125, 0.125, 0.375)

#: Iterations without |∇f| halving after which a search seed is abandoned (:func:`newton`'s
#: ``patience``); None: never.
SEARCH_PATIENCE = 12


@with_numba_threads
def refine_points(alm, derivs: Derivatives, *, nthreads=None, max_iter: int = 6, claim: float = 0.8,
                  soft_ratio: float = 0.2, soft_reach: float = 2.0, tol: float = 1e-9,
                  exhaustive: bool = False, evaluator: str = "torus", rounds: int = 2) -> Roots:
    """Exact zeros of ∇f over the whole sky, for the field with coefficients ``alm`` (µK) and
    its grid derivatives ``derivs``; returns :class:`Roots` (positions in radians).

    Default: Taylor, pair and Poincaré–Hopf cell seeds, one Newton pass, then a check of the
    catalogue against the cells (:func:`cell_mismatch`): the corner pixels of every cell whose
    roots disagree with its index are searched again from their centres, and the regions
    whose net disagreement is not zero (:func:`mismatched_regions`) from a 4 × 4 lattice in
    each pixel and its neighbours, for up to ``rounds`` rounds or until
    N_max + N_min − N_saddle = 2 (``stats["search"]``). Last, the certificate: in every pixel
    of an Nside/64 grid the roots' index sum must equal the winding of ∇f around it
    (:func:`region_indices`); disagreements are localised on nested sub-pixels and searched
    densely, for up to ``rounds`` rounds (``stats["completion"]``). What is guaranteed: when
    the last round has ``regions_wrong`` 0, N_max + N_min − N_saddle = 2 exactly. What is
    measured, not guaranteed: ≥ 99.9% of the exhaustive search's points on the issue's skies
    (docs/theory.md); a saddle–extremum pair inside one coarse pixel leaves its winding
    unchanged and can still be missed.

    ``exhaustive=True`` seeds Newton from every pixel centre and four points around it
    (trust region 0.3 pixel, up to 30 iterations): 10–35× slower, and not complete either
    (Euler 3 at Nside 256, 30′, seed 3: it misses a saddle the default finds).

    ``evaluator="torus"`` (default) evaluates f and its derivatives at the iterates with
    :class:`saddlestack.torus.TorusEvaluator` (one transform, then a 16 × 16 window sum per
    point and iteration; gradient ~1e-11, Hessian ~1e-8 relative, worse within a degree of
    the poles: see :mod:`saddlestack.torus`); ``"nufft"`` with
    :class:`saddlestack.hessian.PointEvaluator` (``ducc0.sht.synthesis_general``: three
    transforms per iteration), whose last iteration then reuses the previous Hessian (the
    points converging in it report H from < 0.01 pixel before the root). Values, gradients
    and Hessians are evaluated once more at the returned positions (within ``tol`` of the
    root).
    """
    nside = derivs.nside
    pixsize = hpx.nside2resol(nside)
    fine = min(1 << 20, nside << 10)
    clock = _Clock()
    if evaluator == "torus":
        from .torus import TorusEvaluator

        ev = TorusEvaluator(alm, nthreads=nthreads)
        clock("evaluator")
        full_iters = None
    elif evaluator == "nufft":
        ev = PointEvaluator(alm, nthreads=nthreads)
        # The last iteration only confirms convergence (the steps left are ~1e-5 pixel or
        # less): it reuses the previous Hessian and evaluates only the gradient.
        full_iters = max_iter - 1
    else:
        raise ValueError(f"evaluator must be 'torus' or 'nufft', got {evaluator!r}")
    if exhaustive:
        seed_t, seed_p = _all_pixel_seeds(nside, pixsize)
        theta, phi, g, h, stats = newton(ev, seed_t, seed_p, max_step=0.3 * pixsize, max_travel=3 * pixsize,
                                         tol=tol, max_iter=30, dedupe_nside=fine)
        keep = _merge(theta, phi, MERGE_RADIUS * pixsize, h)
        theta, phi = theta[keep], phi[keep]
    else:
        seed_t, seed_p = _seeds(derivs, pixsize, claim=claim, soft_ratio=soft_ratio, soft_reach=soft_reach)
        clock("seeds")
        cells = poincare_hopf(derivs)
        clock("cells")
        cell_t, cell_p = _cell_seeds(cells, derivs, pixsize)
        seed_t, seed_p = _dedupe_seeds(np.concatenate([seed_t, cell_t]), np.concatenate([seed_p, cell_p]), nside)
        clock("cell_seeds")
        theta, phi, g, h, stats = newton(ev, seed_t, seed_p, max_step=0.5 * pixsize,
                                         max_travel=1.5 * pixsize, tol=tol, max_iter=max_iter,
                                         dedupe_nside=_first_pass_dedupe(nside, fine), full_iters=full_iters)
        clock("newton")
        keep = _merge(theta, phi, MERGE_RADIUS * pixsize, h)
        theta, phi, g, h = theta[keep], phi[keep], g[:, keep], h[:, keep]
        clock("merge")
        # Check against the cells: where the roots found disagree with the Poincaré–Hopf
        # indices, search again, from the centre of every corner pixel of the cells that
        # disagree, then, in the regions whose net disagreement is not zero, from a 4 × 4
        # lattice in each pixel and its neighbours, until N_ext − N_saddle = 2.
        search = []
        rows = locate(cells, theta, phi)  # each root's cell, carried along through the merges
        nonzero = np.flatnonzero(cells.index)
        for r in range(rounds + 1):
            bad, mismatch = cell_mismatch(cells, theta, phi, h, rows, nonzero)
            record = {"round": r, "roots": int(theta.size), "euler": _euler(h), "cells_mismatched": int(bad.size)}
            if r > 0:
                # A region of disagreeing cells whose net disagreement is zero is explained by
                # roots that the grid assigns to the next cell; the others are searched again.
                label, net = mismatched_regions(cells, bad, mismatch)
                cand = bad[net[label] != 0]
                record["regions_net_mismatch"] = int(np.count_nonzero(net))
            clock(f"check_{r}")
            if r == rounds or not bad.size or (r > 0 and (record["euler"] == 2 or not cand.size)):
                search.append(record)
                break
            if r == 0:
                cand = bad
                offsets = [(0.0, 0.0)]
                step, iters = 0.3, 30
            else:
                offsets = [(a, b) for a in LATTICE for b in LATTICE]
                step, iters = 0.15, 60
            corners = cells.corners[cand]
            pix = _sorted_unique(corners[corners >= 0])
            if r > 0:
                pix = _with_neighbours(nside, pix)
            st, sp = _pixel_seeds(nside, pix, pixsize, offsets)
            t2, p2, g2, h2, s2 = newton(ev, st, sp, max_step=step * pixsize, max_travel=3 * pixsize, tol=tol,
                                        max_iter=iters, dedupe_nside=fine, patience=SEARCH_PATIENCE,
                                        known=(theta, phi, h), full_iters=None if full_iters is None else iters - 1)
            clock(f"search_{r}")
            record.update(pixels=int(pix.size), seeds=int(st.size), converged=int(t2.size))
            search.append(record)
            theta, phi, g, h, rows = _add_roots((theta, phi, g, h, rows), (t2, p2, g2, h2, locate(cells, t2, p2)),
                                                MERGE_RADIUS * pixsize)
            clock(f"merge_{r}")
            if theta.size == record["roots"]:
                search[-1]["new"] = 0
                if r > 0:
                    break
        stats["search"] = search
        del cells, rows  # the rest needs neither (the pixel vectors: 0.3 GB at Nside 1024, for the windings to reuse)
        # Global check: in every pixel of a coarse grid (64 × 64 pixels of this one), the roots'
        # index sum must equal the winding of the exact ∇f around its boundary. Where it does
        # not, localise by the same count on nested sub-pixels and search densely there.
        nside_low = max(1, nside // 64)
        # Four boundary samples per pixel side, as the localisation uses: with two, a ∇f that
        # turns by a whole 2π between samples goes unseen (the subdivision sees turns mod 2π).
        # With two, 2 of the 3,072 coarse windings of the default Nside-1024 sky were wrong (the
        # same with 4, 8 and 16); on the E field of an undersampled Nside-128 map, one of two
        # wrong windings hid a missing saddle (Euler stayed 3). It costs ~1.5 s at Nside 1024.
        per_side = max(16, 4 * nside // nside_low)
        wind = region_indices(ev, nside_low, per_side=per_side)
        clock("windings")
        allpix = np.arange(wind.size)
        completion = []
        searched = np.zeros(0, np.int64)  # pixels whose 8 x 8 lattice has run (a rerun repeats it)
        for r in range(rounds + 1):
            sign = np.sign(h[0] * h[1] - h[2] ** 2).astype(np.int64)
            diff = wind - _region_counts(nside_low, allpix, theta, phi, sign)
            bad = _net_groups(nside_low, diff)
            record = {"round": r, "roots": int(theta.size), "euler": int(sign.sum()), "regions_wrong": int(bad.size),
                      "regions_boundary_pairs": int(np.count_nonzero(diff)) - int(bad.size)}
            completion.append(record)
            if not bad.size or r == rounds:
                break
            leaves = _localise(ev, nside, nside_low, bad, theta, phi, sign)
            pix = []
            for level, p in leaves:
                f = (nside // level) ** 2
                pix.append(hpx.nest2ring(nside, hpx.ring2nest(level, p) * f + np.arange(f)))
            pix = _with_neighbours(nside, _sorted_unique(np.concatenate(pix)))
            fine_lattice = (np.arange(8) - 3.5) / 8
            # A leaf that an earlier round searched (the localisation kept the same parent, when
            # no child disagrees) would get the same lattice seeds again, and Newton would find
            # the same roots: only its new pair midpoints are searched. (Measured before the
            # windings had four samples per side: 4.3 s saved on an undersampled E map whose
            # wrong winding kept a whole Nside-2 pixel as the leaf.)
            fresh = pix[~np.isin(pix, searched)]
            searched = _sorted_unique(np.concatenate([searched, fresh]))
            st, sp = _pixel_seeds(nside, fresh, pixsize, [(a, b) for a in fine_lattice for b in fine_lattice])
            inside = np.isin(hpx.ang2pix(nside, theta, phi), pix)
            mt, mp = _pairs_midpoints(theta[inside], phi[inside], sign[inside], pixsize)
            st, sp = np.concatenate([st, mt]), np.concatenate([sp, mp])
            found = newton(ev, st, sp, max_step=0.05 * pixsize, max_travel=3 * pixsize, tol=tol, max_iter=100,
                           dedupe_nside=fine, patience=SEARCH_PATIENCE, known=(theta, phi, h),
                           full_iters=None if full_iters is None else 99)[:4]
            theta, phi, g, h = _add_roots((theta, phi, g, h), found, MERGE_RADIUS * pixsize)
            record.update(leaves=len(leaves), pixels=int(pix.size), pixels_searched_before=int(pix.size - fresh.size),
                          seeds=int(st.size), new=int(theta.size - record["roots"]))
            clock(f"complete_{r}")
        stats["completion"] = completion
        stats["windings"] = {"nside": nside_low, "per_side": per_side, "sum": int(wind.sum())}
        # (no merge here: the first pass's roots were merged, and _add_roots keeps them merged;
        # a merge of the final roots found nothing to merge and cost 0.35-0.4 s at Nside 1024)
    stats["seconds"] = clock.times
    log.info("refined: %d seeds -> %d exact roots (%d iterations)", stats["seeds"], theta.size, stats["iterations"])
    # Value, gradient and Hessian evaluated at the returned positions themselves.
    value, g, h = ev(theta, phi)
    return Roots(theta=theta, phi=phi, value=value, grad=g, hessian=h,
                 stats={"newton": stats, "tol": tol, "exhaustive": bool(exhaustive)})
