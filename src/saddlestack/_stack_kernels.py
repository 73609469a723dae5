"""Numba kernel of the pixel-binning stacker (:mod:`saddlestack.stacking`); sees only clean arrays.

For every point the kernel walks the HEALPix RING rings that meet the patch's bounding disc
(radius = half diagonal of the square patch) and, on each ring, the contiguous run of pixels
whose centres can lie in the patch: the disc's run (from the ring's θ, φ₀ and nphi), cut down
to the slabs |n·x̂|, |n·ŷ| <= half that hold the square (:func:`_slab_hull`, ~64% of the disc's
run). Each run gets one branch-free, SIMD-vectorisable pass that maps every pixel centre n to
the point's azimuthal-equidistant frame and its bin,

    X = n·x̂,  Y = n·ŷ,  Z = n·p₀,  ϖ = atan2(√(X²+Y²), Z),  (x, y) = ϖ (X, Y) / sin ϖ,

and (polarised stacks) rotates its Stokes parameters into the patch frame with the
parallel-transport angle β (see :func:`saddlestack.stacking.stack`),

    (Q + iU)_patch = (Q + iU) e^{−2iβ},  e^{−2iβ} = [(A − iB)(X + iY)]² / ((A² + B²)(X² + Y²)),
    Q_r + iU_r     = sign (Q + iU) (A − iB)² / (A² + B²),

with A + iB the direction (from e_θ(n) towards e_φ(n)) of the geodesic leaving p₀ through n:
A = −p₀·e_θ(n), B = −p₀·e_φ(n), and A² + B² = X² + Y² = sin²ϖ. A scalar pass then adds the
pixels that fell in the patch to the accumulators (without per-field branches for the default
fields T, Q, U, Qr, Ur). No trigonometric call is made per pixel: ϖ/sin ϖ = asin(s)/s is a
Taylor polynomial in s² = X² + Y² (ϖ <= 14.2° for the largest, 20° patch, where 14 terms
reach 1e-17).

cos and sin of Δφ = φ_j − φ_point come from a table of cos, sin(2πj/nphi) per distinct ring
length (:func:`ring_tables`, 2·Nside² entries) rotated by the ring's phase: exact to rounding,
and without the loop-carried dependency of a rotation recurrence.

Measured at Nside 1024, 4° at 80 × 80, one thread: ~14 µs per point of per-ring set-up
(~100 rings), ~3 ns per pixel for the projection and rotation pass, ~5 ns per pixel for the
accumulation (~4,900 pixels per patch).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Below CENTRE_EPS (radians) a pixel counts as the patch centre: ψ is undefined there, β = angle,
# and Q_r = U_r = 0 (the limit of their azimuthal average).
from .conventions import CENTRE_EPS

#: Fields of the ``slots`` argument, in order: accumulator index of each (>= 1) or −1.
SLOT_ORDER = ("T", "Q", "U", "Qr", "Ur", "E", "B")



#: Floating-point flags: IEEE semantics (no reassociation, NaN/inf honoured), but fused
#: multiply-adds allowed — they only round less, and make the SIMD passes ~30% faster.
_FASTMATH = {"contract"}


def ring_tables(nphi: np.ndarray):
    """Offsets (per ring) into tables of cos(2πj/n) and sin(2πj/n), j < n, for each distinct n in ``nphi``."""
    nphi = np.asarray(nphi, np.int64)
    distinct = np.unique(nphi)
    offsets = np.concatenate([[0], np.cumsum(distinct)[:-1]])
    ring_offset = offsets[np.searchsorted(distinct, nphi)]
    j = np.arange(int(distinct.sum())) - np.repeat(offsets, distinct)
    ang = 2.0 * np.pi * j / np.repeat(distinct, distinct)
    return ring_offset.astype(np.int64), np.cos(ang), np.sin(ang)


def asin_ratio_coefficients(s2_max: float, tol: float = 1e-17) -> tuple:
    """Taylor coefficients of asin(s)/s = Σ c_k s^{2k}, highest order first, as a tuple.

    Enough terms for a truncation error below ``tol`` at s² <= ``s2_max``; the terms fall
    like s^{2k}/k^{3/2}, so a 4° patch (ϖ <= 2.83°) needs 7 and a 20° patch (ϖ <= 14.2°) 14.
    """
    coef = []
    c = 1.0  # C(2k, k) / 4^k
    k = 0
    while True:
        coef.append(c / (2 * k + 1))
        if coef[-1] * s2_max**k < tol or k >= 40:
            break
        c *= (2 * k + 1) / (2 * k + 2)
        k += 1
    return tuple(coef[::-1])


@njit(cache=True, inline="always")
def _deposit(acc, c, b, s_t, s_q, s_u, s_qr, s_ur, s_e, s_b, vt, vq, vu, vqr, vur, ve, vb):
    acc[c, b, 0] += 1.0
    if s_t >= 0:
        acc[c, b, s_t] += vt
    if s_q >= 0:
        acc[c, b, s_q] += vq
    if s_u >= 0:
        acc[c, b, s_u] += vu
    if s_qr >= 0:
        acc[c, b, s_qr] += vqr
    if s_ur >= 0:
        acc[c, b, s_ur] += vur
    if s_e >= 0:
        acc[c, b, s_e] += ve
    if s_b >= 0:
        acc[c, b, s_b] += vb


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _bin(cd, sd, a1, a2, st, ca, sa, half, inv_dx, nbin, eps2, rcoef):
    """Flat bin of the pixel at (cos Δφ, sin Δφ) on a ring: −1 outside the patch, −2 at its centre."""
    ne_t = a1 * cd - a2
    ne_p = st * sd
    xx = ca * ne_t + sa * ne_p   # X = n·x̂
    yy = ca * ne_p - sa * ne_t   # Y = n·ŷ
    s2 = xx * xx + yy * yy       # sin²ϖ
    # ϖ / sin ϖ = asin(s)/s (ϖ < 15° < 90°), Horner in s² (unrolled: rcoef is a tuple)
    ratio = 0.0
    for j in range(len(rcoef)):
        ratio = ratio * s2 + rcoef[j]
    fnbin = float(nbin)
    ux = (ratio * xx + half) * inv_dx
    uy = (ratio * yy + half) * inv_dx
    inside = (ux >= 0.0) & (uy >= 0.0) & (ux < fnbin) & (uy < fnbin)
    ix = int(min(max(ux, 0.0), fnbin - 1.0))
    iy = int(min(max(uy, 0.0), fnbin - 1.0))
    b = iy * nbin + ix
    b = b if inside else -1
    return -2 if s2 <= eps2 else b


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy")
def _project(tc, ts, t0, k0, n, cph, sph, a1, a2, st, ca, sa, half, inv_dx, nbin, eps2, rcoef, bidx):
    """Branch-free (SIMD) pass over ``n`` pixels of one ring (table rows t0.., outputs k0..): bins."""
    for k in range(n):
        cj = tc[t0 + k]
        sj = ts[t0 + k]
        cd = cj * cph - sj * sph     # cos Δφ
        sd = sj * cph + cj * sph     # sin Δφ
        bidx[k0 + k] = _bin(cd, sd, a1, a2, st, ca, sa, half, inv_dx, nbin, eps2, rcoef)


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy")
def _project_stokes(tc, ts, t0, k0, n, cph, sph, a1, a2, st, st0, ca, sa, half, inv_dx, nbin, eps2, rcoef, bidx,
                    qrow, urow, p0, sign, w0, w1, w2, w3):
    """:func:`_project` plus the rotated Stokes parameters, in one pass (polarised stacks).

    For ``n`` contiguous pixels of one ring (table rows t0.., map pixels p0.., outputs k0..):
    bins, and w0, w1 = (Q, U) in the patch frame, w2, w3 = sign·(Q_r, U_r), from
    (Q + iU) e^{−2iβ} and sign (Q + iU) e^{−2iγ} with e^{−2iγ} = (A − iB)² / sin²ϖ and
    e^{−2iβ} = e^{−2iγ} e^{2iψ}. Not finite at the patch centre (bin −2), where the caller
    uses its own limit. Four 1-D outputs (not one 2-D array) let LLVM vectorise the loop."""
    for k in range(n):
        cj = tc[t0 + k]
        sj = ts[t0 + k]
        cd = cj * cph - sj * sph
        sd = sj * cph + cj * sph
        bidx[k0 + k] = _bin(cd, sd, a1, a2, st, ca, sa, half, inv_dx, nbin, eps2, rcoef)
        ne_t = a1 * cd - a2
        ne_p = st * sd
        xx = ca * ne_t + sa * ne_p
        yy = ca * ne_p - sa * ne_t
        aa = a1 - a2 * cd
        bb = st0 * sd
        inv = 1.0 / (xx * xx + yy * yy)
        w_r = (aa * aa - bb * bb) * inv
        w_i = -2.0 * aa * bb * inv
        p_r = (xx * xx - yy * yy) * inv
        p_i = 2.0 * xx * yy * inv
        er = w_r * p_r - w_i * p_i
        ei = w_r * p_i + w_i * p_r
        q = qrow[p0 + k]
        u = urow[p0 + k]
        w0[k0 + k] = q * er - u * ei
        w1[k0 + k] = q * ei + u * er
        w2[k0 + k] = sign * (q * w_r - u * w_i)
        w3[k0 + k] = sign * (q * w_i + u * w_r)


@njit(cache=True, inline="always")
def _slab_hull(pc, qc, rc, h, delta):
    """Hull [u0, u1] of the Δφ in [−δ, δ] where |P cos Δφ + Q sin Δφ + R| <= h (empty: u0 > u1).

    The slab |n·x̂| <= h contains the patch's |x| <= h (|n·x̂| = |x| sin ϖ / ϖ), so the hull
    is a superset of the ring pixels the patch can hold. A conservative 1e-12 widening
    keeps rounding on the safe side.
    """
    m = math.hypot(pc, qc)
    if m < 1e-300:
        return (-delta, delta) if abs(rc) <= h else (1.0, -1.0)
    lo = (-h - rc) / m - 1e-12
    hi = (h - rc) / m + 1e-12
    if lo > 1.0 or hi < -1.0:
        return 1.0, -1.0
    if lo <= -1.0 and hi >= 1.0:
        return -delta, delta
    alpha = math.atan2(qc, pc)
    c_near = math.acos(min(hi, 1.0))   # |Δφ − α| >= c_near ...
    c_far = math.acos(max(lo, -1.0))   # ... and <= c_far
    u0 = 1e300
    u1 = -1e300
    twopi = 2.0 * math.pi
    # the two arcs ±[c_near, c_far] about α, each tried at the three 2π shifts that can meet [−δ, δ]
    for arc in range(2):
        if arc == 0:
            s0, s1 = alpha + c_near, alpha + c_far
        else:
            s0, s1 = alpha - c_far, alpha - c_near
        for sh in range(-1, 2):
            a0 = max(s0 + sh * twopi, -delta)
            a1 = min(s1 + sh * twopi, delta)
            if a0 <= a1:
                u0 = min(u0, a0)
                u1 = max(u1, a1)
    return u0, u1


@njit(parallel=True, cache=True, fastmath=_FASTMATH, error_model="numpy")
def pixel_stack(theta0, phi0, angle, keep, ring_theta, ring_phi0, ring_nphi, ring_start, ring_trig, tc, ts,
                maps, eb, usable, slots, half, nbin, sign, rcoef, nchunk, count_only, acc, n_in, n_use,
                trim=True):
    """Accumulate field sums and pixel counts of every point into per-chunk accumulators.

    Parameters
    ----------
    theta0, phi0, angle : float64 (npts,)
        Point positions and patch orientations (radians).
    keep : bool (npts,)
        Points to accumulate (all points are counted in ``n_in``/``n_use``).
    ring_* : arrays (nring,)
        HEALPix RING layout (ducc0 ``sht_info``), rings sorted by θ; ``ring_trig`` is the
        offset of each ring's rows in ``tc``, ``ts`` (:func:`ring_tables`).
    tc, ts : float64 (ntab,)
        cos, sin of 2πj/nphi, j = 0..nphi−1, for every distinct nphi.
    maps : float64 (3, npix)
        T, Q, U in µK.
    eb : float64 (2, npix) or (0, 0)
        Scalar E, B maps (only read when their slot is >= 0).
    usable : bool (npix,) or (0,)
        Pixel mask, True = usable; empty for none.
    slots : int64 (7,)
        Accumulator index (>= 1) of T, Q, U, Qr, Ur, E, B, or −1; index 0 holds the hits.
    half : float
        Half side of the patch, radians.
    nbin : int
        Bins per side.
    sign : float
        Radial Stokes sign convention (+1: Q_r > 0 radial).
    rcoef : tuple of float
        Taylor coefficients of asin(s)/s, highest order first (:func:`asin_ratio_coefficients`);
        a tuple so that each length compiles to an unrolled polynomial.
    nchunk : int
        Number of point chunks (one accumulator each).
    count_only : bool
        Only fill ``n_in``/``n_use`` (coverage pass).
    acc : float64 (nchunk, nbin*nbin, nslot)
        Accumulators, added to: [..., 0] pixel counts, [..., slot] field sums.
    n_in, n_use : int64 (npts,)
        Pixels inside each patch, and usable ones among them (overwritten).
    trim : bool
        Cut each ring's run of the bounding disc down to the slabs |n·x̂|, |n·ŷ| <= half,
        which hold the square patch (~40% fewer pixels to project at the same result;
        False is kept for the test that checks the results are identical).
    """
    npts = theta0.size
    nring = ring_theta.size
    radius = math.sqrt(2.0) * half
    cos_r = math.cos(radius)
    inv_dx = nbin / (2.0 * half)
    has_mask = usable.size > 0
    s_t, s_q, s_u, s_qr, s_ur, s_e, s_b = slots[0], slots[1], slots[2], slots[3], slots[4], slots[5], slots[6]
    need_pol = (s_q >= 0 or s_u >= 0 or s_qr >= 0 or s_ur >= 0) and not count_only
    dense = s_t == 1 and s_q == 2 and s_u == 3 and s_qr == 4 and s_ur == 5 and s_e < 0 and s_b < 0 and need_pol
    eps2 = CENTRE_EPS * CENTRE_EPS
    twopi = 2.0 * math.pi
    c_hi = nbin // 2
    c_lo = c_hi - 1 if nbin % 2 == 0 else c_hi
    qrow = maps[1]
    urow = maps[2]
    maxn = 0
    for r in range(nring):
        maxn = max(maxn, ring_nphi[r])
    for c in prange(nchunk):
        # scratch for one ring run; rows padded off multiples of 4 KiB (avoids 4K aliasing stalls)
        bidx = np.empty(maxn + 40, np.int64)
        w0 = np.empty(maxn + 24)
        w1 = np.empty(maxn + 56)
        w2 = np.empty(maxn + 88)
        w3 = np.empty(maxn + 120)
        lo = (npts * c) // nchunk
        hi = (npts * (c + 1)) // nchunk
        for i in range(lo, hi):
            th0 = theta0[i]
            st0 = math.sin(th0)
            ct0 = math.cos(th0)
            ca = math.cos(angle[i])
            sa = math.sin(angle[i])
            # at the centre ψ is undefined: (Q + iU)_patch = (Q + iU) e^{-2i angle}, Q_r = U_r = 0
            c2a = ca * ca - sa * sa
            s2a = 2.0 * ca * sa
            accumulate = keep[i] and not count_only
            cnt_in = 0
            cnt_use = 0
            r0 = np.searchsorted(ring_theta, th0 - radius - 1e-12)
            r1 = np.searchsorted(ring_theta, th0 + radius + 1e-12, side="right")
            for r in range(r0, min(r1, nring)):
                th = ring_theta[r]
                st = math.sin(th)
                ct = math.cos(th)
                nphi = ring_nphi[r]
                dphi = twopi / nphi
                denom = st0 * st
                full = False
                delta = 0.0
                if denom < 1e-300:
                    full = True
                else:
                    cmin = (cos_r - ct0 * ct) / denom
                    if cmin <= -1.0:
                        full = True
                    elif cmin < 1.0:
                        delta = math.acos(cmin)
                # n·e_θ(p₀) = a1 cos Δφ − a2, A = −p₀·e_θ(n) = a1 − a2 cos Δφ,
                # n·e_φ(p₀) = st sin Δφ, B = −p₀·e_φ(n) = st0 sin Δφ
                a1 = st * ct0
                a2 = ct * st0
                u_lo = -math.pi if full else -delta
                u_hi = -u_lo
                if trim:
                    # X = n·x̂ = ca a1 cos Δφ + sa st sin Δφ − ca a2; Y = n·ŷ likewise
                    x0, x1 = _slab_hull(ca * a1, sa * st, -ca * a2, half, u_hi)
                    y0, y1 = _slab_hull(-sa * a1, ca * st, sa * a2, half, u_hi)
                    u_lo = max(x0, y0)
                    u_hi = min(x1, y1)
                    if u_lo > u_hi:
                        continue
                    full = full and u_lo <= -math.pi and u_hi >= math.pi
                if full:
                    j_lo = 0
                    count = nphi
                else:
                    # one pixel of margin against rounding; the exact test is per pixel
                    j_lo = int(math.floor((phi0[i] + u_lo - dphi - ring_phi0[r]) / dphi))
                    j_hi = int(math.ceil((phi0[i] + u_hi + dphi - ring_phi0[r]) / dphi))
                    count = j_hi - j_lo + 1
                    if count >= nphi:
                        j_lo = 0
                        count = nphi
                jj0 = j_lo % nphi
                # Δφ = φ_j − φ_point = 2πj/nphi + phase: table rows rotated by the phase
                phase = ring_phi0[r] - phi0[i]
                cph = math.cos(phase)
                sph = math.sin(phase)
                tab = ring_trig[r]
                first = min(count, nphi - jj0)
                start = ring_start[r]
                for seg in range(2):  # the run may wrap past the ring's last pixel
                    j_seg = jj0 if seg == 0 else 0
                    k_seg = 0 if seg == 0 else first
                    n_seg = first if seg == 0 else count - first
                    if n_seg <= 0:
                        continue
                    if need_pol:
                        _project_stokes(tc, ts, tab + j_seg, k_seg, n_seg, cph, sph, a1, a2, st, st0, ca, sa, half,
                                        inv_dx, nbin, eps2, rcoef, bidx, qrow, urow, start + j_seg, sign,
                                        w0, w1, w2, w3)
                    else:
                        _project(tc, ts, tab + j_seg, k_seg, n_seg, cph, sph, a1, a2, st, ca, sa, half, inv_dx, nbin,
                                 eps2, rcoef, bidx)
                # the square cuts the ring's run in one interval: find it, then work only there
                k_lo = 0
                while k_lo < count and bidx[k_lo] == -1:
                    k_lo += 1
                k_hi = count - 1
                while k_hi >= k_lo and bidx[k_hi] == -1:
                    k_hi -= 1
                if k_lo > k_hi:
                    continue
                for k in range(k_lo, k_hi + 1):
                    b = bidx[k]
                    if b == -1:
                        continue
                    jj = jj0 + k
                    if jj >= nphi:
                        jj -= nphi
                    pix = start + jj
                    cnt_in += 1
                    if has_mask and not usable[pix]:
                        continue
                    cnt_use += 1
                    if not accumulate:
                        continue
                    if dense and b >= 0:
                        # the default fields T, Q, U, Qr, Ur in slots 1..5: no per-field branches
                        row = acc[c, b]
                        row[0] += 1.0
                        row[1] += maps[0, pix]
                        row[2] += w0[k]
                        row[3] += w1[k]
                        row[4] += w2[k]
                        row[5] += w3[k]
                        continue
                    vt = maps[0, pix] if s_t >= 0 else 0.0
                    ve = eb[0, pix] if s_e >= 0 else 0.0
                    vb = eb[1, pix] if s_b >= 0 else 0.0
                    vq = 0.0
                    vu = 0.0
                    vqr = 0.0
                    vur = 0.0
                    if need_pol:
                        if b >= 0:
                            vq = w0[k]
                            vu = w1[k]
                            vqr = w2[k]
                            vur = w3[k]
                        else:
                            q = qrow[pix]
                            u = urow[pix]
                            vq = q * c2a + u * s2a
                            vu = u * c2a - q * s2a
                    if b >= 0:
                        _deposit(acc, c, b, s_t, s_q, s_u, s_qr, s_ur, s_e, s_b, vt, vq, vu, vqr, vur, ve, vb)
                    else:
                        # a pixel centre at the patch centre sits on the corner of the four
                        # central bins (even nbin): it goes into all of them, keeping the symmetry
                        for by in range(c_lo, c_hi + 1):
                            for bx in range(c_lo, c_hi + 1):
                                _deposit(acc, c, by * nbin + bx, s_t, s_q, s_u, s_qr, s_ur, s_e, s_b,
                                         vt, vq, vu, vqr, vur, ve, vb)
            n_in[i] = cnt_in
            n_use[i] = cnt_use
