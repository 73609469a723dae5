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
3. Seeds are de-duplicated on a fine sub-pixel grid, then Newton-iterated on the sphere,
   with δ evaluated exactly from the a_ℓm at arbitrary points
   (:func:`saddlestack.derivatives.evaluate`, ``ducc0.sht.synthesis_general``). Points that
   do not converge within ``max_travel`` pixels of their seed are dropped, and roots reached
   from several seeds are merged.

One exact evaluation costs nearly the same for 10⁴ or 10⁶ points, so all seeds share
iterations. Every returned point is a zero of ∇f to |δ| < ``tol`` radians.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from .derivatives import Derivatives, evaluate

__all__ = ["refine_points", "newton", "move"]

log = logging.getLogger(__name__)


def _basis(theta, phi):
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    p = np.stack([st * cp, st * sp, ct], -1)
    e_t = np.stack([ct * cp, ct * sp, -st], -1)
    e_p = np.stack([-sp, cp, np.zeros_like(phi)], -1)
    return p, e_t, e_p


def _unit(theta, phi):
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], -1)


def move(theta, phi, d_theta, d_phi):
    """Follow the great circle from (θ, φ) along the tangent vector d_θ e_θ + d_φ e_φ
    (radians of arc); return the new (θ, φ)."""
    theta, phi = np.asarray(theta, float), np.asarray(phi, float)
    d_theta = np.broadcast_to(d_theta, theta.shape)
    d_phi = np.broadcast_to(d_phi, theta.shape)
    p, e_t, e_p = _basis(theta, phi)
    s = np.hypot(d_theta, d_phi)
    safe = np.where(s > 0, s, 1.0)
    t = (d_theta[:, None] * e_t + d_phi[:, None] * e_p) / safe[:, None]
    q = np.cos(s)[:, None] * p + np.sin(s)[:, None] * t
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.arccos(np.clip(q[:, 2], -1, 1)), np.mod(np.arctan2(q[:, 1], q[:, 0]), 2 * np.pi)


def _newton_step(g, h):
    """δ = −H⁻¹ g for stacked 2-vectors g (2, N) and Hessians h (3, N); singular flags."""
    det = h[0] * h[1] - h[2] ** 2
    scale = np.abs(h[0]) + np.abs(h[1]) + np.abs(h[2])
    singular = ~(np.abs(det) > 1e-14 * scale**2)
    det = np.where(singular, 1.0, det)
    d_t = -(h[1] * g[0] - h[2] * g[1]) / det
    d_p = -(-h[2] * g[0] + h[0] * g[1]) / det
    return d_t, d_p, singular


def newton(alm, theta, phi, *, max_step: float, max_travel: float, tol: float = 1e-9, max_iter: int = 6,
           dedupe_nside: int | None = None, full_iters: int | None = None, nthreads=None):
    """Newton-iterate points to zeros of ∇f on the sphere.

    Parameters
    ----------
    alm : ndarray
        Coefficients of the field (healpy ordering).
    theta, phi : ndarray
        Starting points, radians.
    max_step : float
        Longest step allowed per iteration, radians (a trust region).
    max_travel : float
        A point further than this (chord, radians) from its start is abandoned.
    tol : float
        Converged when the Newton step is shorter than this, radians.
    dedupe_nside : int, optional
        After each iteration, active points sharing a pixel of this (fine) HEALPix grid are
        heading for the same root: only one is kept.
    full_iters : int, optional
        Evaluate the Hessian only in the first ``full_iters`` iterations; later iterations
        reuse each point's last Hessian (a chord step) and evaluate only the gradient, which
        costs about a third. Near a root H changes by O(step), so convergence stays fast.

    Returns
    -------
    theta, phi : ndarray
        Final positions of converged points.
    grad, hessian : ndarray (2, N), (3, N)
        Exact derivatives at the last evaluation (a step shorter than ``tol`` before the root).
    stats : dict
        ``iterations``, ``seeds``, ``lost`` (abandoned), ``unconverged``.
    """
    import healpy as hp

    theta = np.array(theta, dtype=np.float64)
    phi = np.array(phi, dtype=np.float64)
    start = _unit(theta, phi)
    n = theta.size
    active = np.ones(n, bool)
    converged = np.zeros(n, bool)
    lost = np.zeros(n, bool)
    grad = np.zeros((2, n))
    hess = np.zeros((3, n))
    iterations = 0
    for iterations in range(1, max_iter + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        if full_iters is None or iterations <= full_iters:
            _, g, h = evaluate(alm, theta[idx], phi[idx], nthreads=nthreads, value=False)
            hess[:, idx] = h
        else:
            g = evaluate_gradient(alm, theta[idx], phi[idx], nthreads=nthreads)
            h = hess[:, idx]
        grad[:, idx] = g
        d_t, d_p, singular = _newton_step(g, h)
        step = np.hypot(d_t, d_p)
        done = (step < tol) & ~singular
        clip = np.minimum(1.0, max_step / np.where(step > 0, step, 1.0))
        move_idx = idx[~done]
        theta[move_idx], phi[move_idx] = move(theta[move_idx], phi[move_idx], (d_t * clip)[~done],
                                              (d_p * clip)[~done])
        travel = np.linalg.norm(_unit(theta[idx], phi[idx]) - start[idx], axis=1)
        gone = singular | (travel > max_travel)
        converged[idx[done & ~gone]] = True
        lost[idx[gone & ~done]] = True
        active[idx[done | gone]] = False
        if dedupe_nside is not None:
            still = np.flatnonzero(active)
            fine = hp.ang2pix(dedupe_nside, theta[still], phi[still])
            _, first = np.unique(fine, return_index=True)
            dup = np.ones(still.size, bool)
            dup[first] = False
            active[still[dup]] = False
    stats = {"iterations": iterations, "seeds": n, "lost": int(lost.sum()),
             "unconverged": int((~converged & ~lost).sum())}
    return theta[converged], phi[converged], grad[:, converged], hess[:, converged], stats


def _merge(theta, phi, radius):
    """Indices of unique points: one per cluster of points closer than ``radius`` (chord)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = theta.size
    if n == 0:
        return np.arange(0)
    pairs = cKDTree(_unit(theta, phi)).query_pairs(radius, output_type="ndarray")
    if pairs.size == 0:
        return np.arange(n)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    _, first = np.unique(labels, return_index=True)
    return np.sort(first)


def _all_pixel_seeds(nside: int):
    """Every pixel centre, and four points 0.35 pixel from it on the diagonals."""
    import healpy as hp

    pixsize = math.sqrt(4 * math.pi / (12 * nside * nside))
    theta, phi = hp.pix2ang(nside, np.arange(12 * nside * nside))
    out_t, out_p = [theta], [phi]
    for k in range(4):
        a = 0.25 * np.pi + 0.5 * np.pi * k
        t, p = move(theta, phi, 0.35 * pixsize * np.cos(a), 0.35 * pixsize * np.sin(a))
        out_t.append(t)
        out_p.append(p)
    return np.concatenate(out_t), np.concatenate(out_p)


def _seeds(derivs: Derivatives, *, claim: float, soft_ratio: float, soft_reach: float, chunk: int = 1 << 22):
    """Taylor and pair seeds (θ, φ) from the grid derivatives, processed in chunks."""
    import healpy as hp

    nside = derivs.nside
    pixsize = math.sqrt(4 * math.pi / (12 * nside * nside))
    out_t, out_p = [], []
    npix = 12 * nside * nside
    for lo in range(0, npix, chunk):
        sl = slice(lo, min(lo + chunk, npix))
        g = derivs.grad[:, sl]
        h = derivs.hessian[:, sl]
        d_t, d_p, singular = _newton_step(g, h)
        taylor = (np.hypot(d_t, d_p) < claim * pixsize) & ~singular
        pix = np.flatnonzero(taylor)
        theta, phi = hp.pix2ang(nside, pix + lo)
        t, p = move(theta, phi, d_t[pix], d_p[pix])
        out_t.append(t)
        out_p.append(p)
        # Eigen-directions: angle of λ₊ from e_θ; the soft one has the smaller |λ|.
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
        pair = (~taylor & (np.abs(stiff_step) < claim * pixsize) & (ratio < soft_ratio)
                & (np.abs(soft_step) < soft_reach * pixsize))
        pix = np.flatnonzero(pair)
        theta, phi = hp.pix2ang(nside, pix + lo)
        for sign in (1.0, -1.0):
            off = sign * 0.4 * pixsize
            t, p = move(theta, phi, stiff_step[pix] * ust[0, pix] + off * us[0, pix],
                        stiff_step[pix] * ust[1, pix] + off * us[1, pix])
            out_t.append(t)
            out_p.append(p)
    theta, phi = np.concatenate(out_t), np.concatenate(out_p)
    # Seeds in the same 1/8-pixel cell head for the same root: keep one.
    _, first = np.unique(hp.ang2pix(8 * nside, theta, phi), return_index=True)
    return theta[first], phi[first]


def refine_points(alm, derivs: Derivatives, grid_pix, *, sigma, usable, meta, nthreads=None, max_iter: int = 6,
                  claim: float = 0.8, soft_ratio: float = 0.2, soft_reach: float = 2.0, tol: float = 1e-9,
                  exhaustive: bool = False):
    """Exact critical points of the field with coefficients ``alm``; returns CriticalPoints.

    ``exhaustive=True`` seeds Newton from every pixel centre and four points around it
    (trust region 0.3 pixel, up to 30 iterations): slow, but on the tested skies it finds
    every critical point (N_max + N_min − N_saddle = 2 exactly). The default seeding costs
    a fraction of that and misses a small fraction of points; ``meta`` reports the counts.

    ``grid_pix`` (the grid method's candidates) is only used to report how many of them are
    not zeros of ∇f (no exact root within one pixel).
    """
    import healpy as hp

    from .critical import CriticalPoints, _classify, hessian_frame

    nside = derivs.nside
    pixsize = math.sqrt(4 * math.pi / (12 * nside * nside))
    fine = min(1 << 20, nside << 10)
    if exhaustive:
        seed_t, seed_p = _all_pixel_seeds(nside)
        theta, phi, g, h, stats = newton(alm, seed_t, seed_p, max_step=0.3 * pixsize, max_travel=3 * pixsize,
                                         tol=tol, max_iter=30, dedupe_nside=fine, nthreads=nthreads)
    else:
        seed_t, seed_p = _seeds(derivs, claim=claim, soft_ratio=soft_ratio, soft_reach=soft_reach)
        theta, phi, g, h, stats = newton(alm, seed_t, seed_p, max_step=0.5 * pixsize,
                                         max_travel=1.5 * pixsize, tol=tol, max_iter=max_iter,
                                         dedupe_nside=fine, nthreads=nthreads)
    keep = _merge(theta, phi, 1e-3 * pixsize)
    theta, phi, g, h = theta[keep], phi[keep], g[:, keep], h[:, keep]
    value = evaluate_value(alm, theta, phi, nthreads=nthreads)
    rpix = hp.ang2pix(nside, theta, phi)
    n_all = theta.size
    # Grid candidates with no exact root within one pixel were minima of |∇f|², not zeros.
    from scipy.spatial import cKDTree

    gt, gp = hp.pix2ang(nside, np.asarray(grid_pix))
    if n_all and len(grid_pix):
        dist, _ = cKDTree(_unit(theta, phi)).query(_unit(gt, gp), k=1)
        not_zeros = int(np.count_nonzero(dist > pixsize))
    else:
        not_zeros = int(len(grid_pix))
    sel = np.ones(n_all, bool) if usable is None else usable[rpix]
    sel = np.flatnonzero(sel)
    sel = sel[np.lexsort((phi[sel], rpix[sel]))]
    hess = h[:, sel].T
    eig, angle = hessian_frame(hess)
    kinds = _classify(hess)
    meta = dict(meta, n_grid_candidates=int(len(grid_pix)), n_grid_not_zeros=not_zeros, newton=stats,
                n_roots_full_sky=int(n_all), tol=tol, exhaustive=bool(exhaustive))
    log.info("refined: %d seeds -> %d exact roots (%d iterations); %d of %d grid candidates were not zeros",
             stats["seeds"], n_all, stats["iterations"], not_zeros, len(grid_pix))
    return CriticalPoints(theta=theta[sel], phi=phi[sel], kind=kinds, pix=rpix[sel], value=value[sel],
                          nu=value[sel] / sigma, grad2=(g[:, sel] ** 2).sum(0), hessian=hess, eigenvalues=eig,
                          angle=angle, laplacian=hess[:, 0] + hess[:, 1], converged=np.ones(sel.size, bool),
                          meta=meta)


def evaluate_gradient(alm, theta, phi, *, nthreads=None):
    """(∂_θ f, ∂_φ f / sin θ) in µK/rad at arbitrary points (spin-1 ``synthesis_general``)."""
    import ducc0

    from .sims import alm_ell, n_threads

    ell = alm_ell(_lmax(alm)).astype(np.float64)
    loc = np.ascontiguousarray(np.stack([theta, phi], -1))
    return ducc0.sht.synthesis_general(alm=(alm * np.sqrt(ell * (ell + 1)))[None], spin=1, lmax=_lmax(alm),
                                       loc=loc, epsilon=1e-10, mode="GRAD_ONLY", nthreads=n_threads(nthreads))


def evaluate_value(alm, theta, phi, *, nthreads=None):
    """f (µK) at arbitrary points (spin-0 ``synthesis_general``)."""
    import ducc0

    from .sims import n_threads

    loc = np.ascontiguousarray(np.stack([theta, phi], -1))
    return ducc0.sht.synthesis_general(alm=np.ascontiguousarray(alm)[None], spin=0, lmax=_lmax(alm), loc=loc,
                                       epsilon=1e-10, nthreads=n_threads(nthreads))[0]


def _lmax(alm):
    from .sims import _lmax_of

    return _lmax_of(alm.size)
