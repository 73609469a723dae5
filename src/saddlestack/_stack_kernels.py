"""Numba kernel of the pixel-binning stacker (:mod:`saddlestack.stacking`); sees only clean arrays.

For every point the kernel walks the HEALPix RING rings that meet the patch's bounding disc
(radius = half diagonal of the square patch) and, on each ring, the contiguous run of pixels
whose centres can lie in the patch: the disc's run (from the ring's θ, φ₀ and nphi), cut down
to the slabs |n·x̂|, |n·ŷ| <= half that hold the square (:func:`_ring_run`, :func:`_slab_hull`).
Each run gets one branch-free, SIMD-vectorisable pass that maps every pixel centre n to the
point's azimuthal-equidistant frame and its bin,

    X = n·x̂,  Y = n·ŷ,  Z = n·p₀,  ϖ = atan2(√(X²+Y²), Z),  (x, y) = ϖ (X, Y) / sin ϖ,

and (polarised stacks) rotates its Stokes parameters into the patch frame with the
parallel-transport angle β (see :func:`saddlestack.stacking.stack`) and into radial Stokes
parameters with :func:`saddlestack.conventions.radial_rotation` itself,

    (Q + iU)_patch = (Q + iU) e^{−2iβ},  e^{−2iβ} = e^{−2iγ} (X + iY)² / (X² + Y²),
    Q_r + iU_r     = sign (Q + iU) e^{−2iγ},  e^{−2iγ} = (A − iB)² / (A² + B²),

with A + iB the direction (from e_θ(n) towards e_φ(n)) of the geodesic leaving p₀ through n:
A = −p₀·e_θ(n), B = −p₀·e_φ(n), and A² + B² = X² + Y² = sin²ϖ. A scalar pass
(:func:`_accumulate_run`) then adds the pixels that fell in the patch to the accumulators
(without per-field branches for the default fields T, Q, U, Qr, Ur). No trigonometric call is
made per pixel: ϖ/sin ϖ = asin(s)/s is a polynomial of degree 6 in s² = X² + Y²
(:func:`asin_ratio_coefficients`: its Taylor series to 1e-17 for patches up to 4°, a Chebyshev
interpolant to 6e-15 for the largest, 20° patch, where ϖ <= 14.1°).

cos and sin of Δφ = φ_j − φ_point come from a table of cos, sin(2πj/nphi) per distinct ring
length (:func:`ring_layout`, 2·Nside² entries) rotated by the ring's phase: exact to rounding,
and without the loop-carried dependency of a rotation recurrence. ``benchmarks/bench_stack.py``
measures the speed.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

# Below CENTRE_EPS (radians) a pixel counts as the patch centre: ψ is undefined there, β = angle,
# and Q_r = U_r = 0 (the limit of their azimuthal average).
from .conventions import CENTRE_EPS, radial_rotation

#: Fields of the ``slots`` argument, in order: accumulator index of each (>= 1) or −1.
SLOT_ORDER = ("T", "Q", "U", "Qr", "Ur", "E", "B")

#: Floating-point flags: IEEE semantics (no reassociation, NaN/inf honoured), but fused
#: multiply-adds allowed — they only round less, and let the SIMD passes run faster.
_FASTMATH = {"contract"}

#: The one radial-Stokes formula (:mod:`saddlestack.conventions`), compiled into the kernel.
_radial_rotation = njit(inline="always")(radial_rotation)


class RingLayout(NamedTuple):
    """HEALPix RING layout of one Nside, rings sorted by θ, and the kernel's trigonometric tables.

    :func:`pixel_stack` takes it as a plain ``tuple(layout)``: numba's cache index would
    otherwise pickle this class, and a stale cache from another version of the module
    would then fail to load instead of being recompiled.
    """

    theta: np.ndarray   #: float64 (nring,): colatitude of each ring, radians
    phi0: np.ndarray    #: float64 (nring,): longitude of each ring's first pixel, radians
    nphi: np.ndarray    #: int64 (nring,): pixels in each ring
    start: np.ndarray   #: int64 (nring,): RING index of each ring's first pixel
    trig: np.ndarray    #: int64 (nring,): offset of each ring's rows in ``cos``, ``sin``
    cos: np.ndarray     #: float64 (ntab + RUN_PAD,): cos(2πj/nphi), j < nphi, for every distinct nphi, then padding
    sin: np.ndarray     #: float64 (ntab + RUN_PAD,): sin(2πj/nphi), likewise
    sin_theta: np.ndarray  #: float64 (nring,): sin θ of each ring
    cos_theta: np.ndarray  #: float64 (nring,): cos θ of each ring
    cos_phi0: np.ndarray   #: float64 (nring,): cos φ₀ of each ring
    sin_phi0: np.ndarray   #: float64 (nring,): sin φ₀ of each ring


#: The projection passes run over a ring run's length rounded up to a multiple of this, so that
#: AVX-512's vector loop (8 doubles, unrolled twice) covers the whole run instead of leaving up
#: to 15 pixels of a ~45-pixel run to its scalar remainder. The extra pixels read the next
#: entries of the tables and maps and write the scratch buffers' padding; no pass reads their
#: outputs (the accumulation stops at the run's length); the sums are bit for bit the same
#: (masked or not, points at the poles included). Measured on a Zen 5 EPYC, random points at
#: Nside 1024, interleaved pairs, CPU-ns a visit:
#: - one thread, 20k points, a fast period: the five fields 9.5-10.7 against 10.3-11.5, Q_r, U_r
#:   7.3-7.6 against 7.4-7.9, T alone 9.0-9.4 against 9.6-11.2;
#: - two threads, 40k points, a period twice as slow: the five fields 18.5-19.1 against
#:   19.5-19.8, Q_r, U_r 12.6-13.4 against 14.0-14.4, but T alone (the general path) 20.0-20.9
#:   against 19.2-19.8.
#: (On the AVX2 Zen 1 of earlier sessions, padding to 16 was slower.)
RUN_PAD = 16


@njit(cache=True, inline="always")
def _padded(n, p0, size):
    """n rounded up to a multiple of :data:`RUN_PAD`, or n itself where the padded elements from
    index ``p0`` on would run past the end of an array (a map row, a table) of ``size``."""
    npd = (n + RUN_PAD - 1) // RUN_PAD * RUN_PAD
    return npd if p0 + npd <= size else n


@functools.lru_cache(maxsize=2)
def ring_layout(nside: int) -> RingLayout:
    """The :class:`RingLayout` of ``nside`` (from ducc0's ``sht_info``)."""
    import ducc0

    info = ducc0.healpix.Healpix_Base(nside, "RING").sht_info()
    nphi = np.ascontiguousarray(info["nphi"], np.int64)
    distinct = np.unique(nphi)
    offsets = np.concatenate([[0], np.cumsum(distinct)[:-1]])
    j = np.arange(int(distinct.sum())) - np.repeat(offsets, distinct)
    ang = 2.0 * np.pi * j / np.repeat(distinct, distinct)
    # RUN_PAD entries past the last row, for the padded projection passes (their outputs there are discarded)
    ang = np.concatenate([ang, np.zeros(RUN_PAD)])
    theta = np.ascontiguousarray(info["theta"], np.float64)
    phi0 = np.ascontiguousarray(info["phi0"], np.float64)
    return RingLayout(theta=theta, phi0=phi0, nphi=nphi,
                      start=np.ascontiguousarray(info["ringstart"], np.int64),
                      trig=offsets[np.searchsorted(distinct, nphi)].astype(np.int64),
                      cos=np.cos(ang), sin=np.sin(ang), sin_theta=np.sin(theta), cos_theta=np.cos(theta),
                      cos_phi0=np.cos(phi0), sin_phi0=np.sin(phi0))


#: Length of the radial polynomial: the kernel compiles once per tuple length (35-43 s on a cold
#: cache), so every patch size shares this one.
RATIO_TERMS = 7


def asin_ratio_coefficients(s2_max: float, tol: float = 1e-17) -> tuple:
    """Coefficients of a polynomial p(s²) ≈ asin(s)/s on 0 <= s² <= ``s2_max``, highest order
    first, as a tuple of :data:`RATIO_TERMS` floats (one kernel compilation for every size).

    The Taylor series asin(s)/s = Σ c_k s^{2k} when its first :data:`RATIO_TERMS` terms reach
    ``tol`` there: a 4° patch (ϖ <= 2.83°). Beyond, the series would need up to 14 terms (20°
    patch, ϖ <= 14.1°); the degree-6 Chebyshev interpolant in s² takes its place, within
    6e-15 of asin(s)/s at 20° and 7e-16 at 6-10° (relative; a position error below 2e-15 rad,
    ~1e-12 of a bin). It is checked here against ``numpy.arcsin`` on a dense grid.
    """
    coef = []
    c = 1.0  # C(2k, k) / 4^k
    for k in range(RATIO_TERMS):
        coef.append(c / (2 * k + 1))
        if coef[-1] * s2_max**k < tol:
            break
        c *= (2 * k + 1) / (2 * k + 2)
    if coef[-1] * s2_max ** (len(coef) - 1) < tol:
        return (0.0,) * (RATIO_TERMS - len(coef)) + tuple(coef[::-1])  # leading zeros: exact in Horner
    from numpy.polynomial import Chebyshev, Polynomial

    def ratio(u):
        s = np.sqrt(u)
        return np.where(u > 0, np.arcsin(s) / np.where(u > 0, s, 1.0), 1.0)

    fit = Chebyshev.interpolate(ratio, RATIO_TERMS - 1, domain=[0.0, s2_max])
    power = fit.convert(kind=Polynomial, domain=[0.0, s2_max], window=[0.0, s2_max]).coef
    u = np.linspace(0.0, s2_max, 4001)
    err = np.max(np.abs(np.polynomial.polynomial.polyval(u, power) / ratio(u) - 1.0))
    if not err < 1e-14:
        raise ValueError(f"asin(s)/s to s² = {s2_max:g} needs more than {RATIO_TERMS} terms (error {err:.1e})")
    return tuple(float(x) for x in power[::-1])


# -- projection of one ring run -------------------------------------------------------------------
@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _frame(tc, ts, t, geom):
    """cos Δφ, sin Δφ of table row t and the pixel's X = n·x̂, Y = n·ŷ (``geom``: see :func:`pixel_stack`)."""
    cph, sph, a1, a2, st, _, ca, sa = geom
    cj = tc[t]
    sj = ts[t]
    cd = cj * cph - sj * sph     # cos Δφ
    sd = sj * cph + cj * sph     # sin Δφ
    ne_t = a1 * cd - a2          # n·e_θ(p₀)
    ne_p = st * sd               # n·e_φ(p₀)
    return cd, sd, ca * ne_t + sa * ne_p, ca * ne_p - sa * ne_t


#: A run's bins travel as float64 codes: 2^52 + 2 + bin (−1 outside the patch, −2 at its
#: centre), whose bit pattern, read as int64, is BIN_CODE + bin. The projection passes then
#: make no float -> int64 conversion, which AVX2 lacks (LLVM split it into scalar ones, with
#: 64-bit multiplies emulated): 7% off the 5-field stacks, 11% off Q_r, U_r alone, on 1 and 2
#: threads, with the same sums bit for bit (40k random points at Nside 1024, interleaved).
#: The accumulation reads the codes through an int64 view and subtracts BIN_CODE.
BIN_CODE = np.int64(0x4330000000000002)  # the bits of 2^52 + 2.0
_TWO_52 = 4503599627370496.0


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _bin(xx, yy, grid, rcoef):
    """The code (:data:`BIN_CODE`) of the flat bin of the pixel at X, Y: bin −1 outside the
    patch, −2 at its centre; exact, since bins stay far below 2^52."""
    half, inv_dx, nbin, eps2 = grid
    s2 = xx * xx + yy * yy       # sin²ϖ
    # ϖ / sin ϖ = asin(s)/s (ϖ < 15° < 90°), Horner in s² (unrolled: rcoef is a tuple)
    ratio = 0.0
    for j in range(len(rcoef)):
        ratio = ratio * s2 + rcoef[j]
    fnbin = float(nbin)
    ux = (ratio * xx + half) * inv_dx
    uy = (ratio * yy + half) * inv_dx
    inside = (ux >= 0.0) & (uy >= 0.0) & (ux < fnbin) & (uy < fnbin)
    # (int32 bins vectorised this pass too, but made the whole kernel 10-30% slower on 2
    # threads; for a value >= 0, np.floor is the truncation int() made)
    ix = np.floor(min(max(ux, 0.0), fnbin - 1.0))
    iy = np.floor(min(max(uy, 0.0), fnbin - 1.0))
    code = iy * fnbin + ix + 2.0
    code = code if inside else 1.0
    code = 0.0 if s2 <= eps2 else code
    return code + _TWO_52


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _geodesic_phase(cd, sd, xx, yy, geom):
    """cos 2γ, sin 2γ of the geodesic from p₀ through the pixel (e^{−2iγ} = (A − iB)²/(A² + B²),
    A = −p₀·e_θ(n) = a1 − a2 cos Δφ, B = −p₀·e_φ(n) = st0 sin Δφ) and 1/(X² + Y²) = 1/(A² + B²)."""
    aa = geom[2] - geom[3] * cd
    bb = geom[5] * sd
    inv = 1.0 / (xx * xx + yy * yy)
    return (aa * aa - bb * bb) * inv, 2.0 * aa * bb * inv, inv


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _project(tc, ts, t0, k0, n, geom, grid, rcoef, bidx):
    """Branch-free (SIMD) pass over ``n`` pixels of one ring (table rows t0.., outputs k0..): bin codes.

    The passes index views by the loop counter alone: numba wraps negative indices, so an
    index such as ``t0 + k`` (signed, of unknown sign) costs a test and a select per access
    and turns LLVM's vector loads and stores into single-element moves (the views made the
    stacks 16-23% faster, bit for bit; interleaved A/B, 40k saddles at Nside 1024).

    The three passes are inlined into :func:`pixel_stack`: as ordinary calls, each cost
    ~60 ns (an empty pass, called against inlined), once per ring run, and a 4° patch at
    Nside 1024 has ~130 runs of ~40 pixels. Inlined, the stacks are 2-7% faster on 2 threads
    (5 fields, Q_r, U_r alone and T alone; the same sums bit for bit; 40k random points,
    interleaved), for 6 s more on a cold cache (25 -> 31 s to compile the one signature and
    run once, in a harness). (Projecting a block of runs per call instead, the accumulation
    after it, was slower: the accumulation lost 1 ns a pixel, presumably because its stores
    no longer overlap the next run's projection.)"""
    npd = _padded(n, t0, tc.size)  # (the tables are padded, so that their last row is too: ring_layout)
    tcs, tss, bs = tc[t0:t0 + npd], ts[t0:t0 + npd], bidx[k0:k0 + npd]
    for k in range(npd):
        _, _, xx, yy = _frame(tcs, tss, k, geom)
        bs[k] = _bin(xx, yy, grid, rcoef)


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _project_stokes(tc, ts, t0, k0, n, geom, grid, rcoef, bidx, qrow, urow, p0, sign, w0, w1, w2, w3):
    """:func:`_project` plus the rotated Stokes parameters, in one pass (polarised stacks).

    For ``n`` contiguous pixels of one ring (table rows t0.., map pixels p0.., outputs k0..):
    bins, w0, w1 = (Q, U) in the patch frame and w2, w3 = (Q_r, U_r) with ``sign``.
    Not finite at the patch centre (bin −2), where the caller uses its own limit. Four 1-D
    outputs (not one 2-D array) let LLVM vectorise the loop."""
    npd = _padded(n, p0, qrow.size)
    tcs, tss, bs = tc[t0:t0 + npd], ts[t0:t0 + npd], bidx[k0:k0 + npd]
    qs, us = qrow[p0:p0 + npd], urow[p0:p0 + npd]
    v0, v1, v2, v3 = w0[k0:k0 + npd], w1[k0:k0 + npd], w2[k0:k0 + npd], w3[k0:k0 + npd]
    for k in range(npd):
        cd, sd, xx, yy = _frame(tcs, tss, k, geom)
        bs[k] = _bin(xx, yy, grid, rcoef)
        c2g, s2g, inv = _geodesic_phase(cd, sd, xx, yy, geom)
        p_r = (xx * xx - yy * yy) * inv    # e^{2iψ}
        p_i = 2.0 * xx * yy * inv
        er = c2g * p_r + s2g * p_i         # e^{−2iβ} = e^{−2iγ} e^{2iψ}
        ei = c2g * p_i - s2g * p_r
        q = qs[k]
        u = us[k]
        v0[k] = q * er - u * ei
        v1[k] = q * ei + u * er
        v2[k], v3[k] = _radial_rotation(q, u, c2g, s2g, sign)


@njit(cache=True, fastmath=_FASTMATH, error_model="numpy", inline="always")
def _project_radial(tc, ts, t0, k0, n, geom, grid, rcoef, bidx, qrow, urow, p0, sign, w2, w3):
    """:func:`_project_stokes` for the radial Stokes parameters alone (w2, w3): the patch-frame
    rotation e^{−2iβ} that Q and U need is skipped (the Q_r, U_r fast path)."""
    npd = _padded(n, p0, qrow.size)
    tcs, tss, bs = tc[t0:t0 + npd], ts[t0:t0 + npd], bidx[k0:k0 + npd]
    qs, us, v2, v3 = qrow[p0:p0 + npd], urow[p0:p0 + npd], w2[k0:k0 + npd], w3[k0:k0 + npd]
    for k in range(npd):
        cd, sd, xx, yy = _frame(tcs, tss, k, geom)
        bs[k] = _bin(xx, yy, grid, rcoef)
        c2g, s2g, _ = _geodesic_phase(cd, sd, xx, yy, geom)
        v2[k], v3[k] = _radial_rotation(qs[k], us[k], c2g, s2g, sign)


# -- the run of one ring, and its accumulation ----------------------------------------------------
#: Bound on the error of :func:`_acos_approx` (2.2e-8 measured on [−1, 1]), by which the run
#: bounds below are widened: they need only hold every pixel that can fall in the patch.
ACOS_ERR = 5e-8


@njit(cache=True, inline="always")
def _acos_approx(x):
    """acos(x) on [−1, 1] within :data:`ACOS_ERR`, without a libm call (Abramowitz & Stegun
    4.4.46: √(1 − |x|) times a degree-7 polynomial). The 3-5 acos of each ring's run took
    about half of its set-up; this made the 5-field stacks 6% and Q_r, U_r 7-8% faster on 1
    and 2 threads, with the same sums and pixel counts bit for bit (40k random points at
    Nside 1024, interleaved)."""
    ax = abs(x)
    p = -0.0012624911
    p = p * ax + 0.0066700901
    p = p * ax - 0.0170881256
    p = p * ax + 0.0308918810
    p = p * ax - 0.0501743046
    p = p * ax + 0.0889789874
    p = p * ax - 0.2145988016
    p = p * ax + 1.5707963050
    r = math.sqrt(max(1.0 - ax, 0.0)) * p
    return r if x >= 0.0 else math.pi - r


# Compile time: numba's own inlining (``inline="always"``) re-simplifies the caller's IR at every
# inlined call, and the kernel took 60-76 s to compile per signature on a cold cache. The
# scalar helpers of the ring runs and the rare central-pixel deposits are ordinary calls
# (LLVM still inlines what pays): 35-43 s, bit for bit the same stacks and the same speed
# (interleaved A/B, 30k saddles at Nside 1024, seven field/mask/weight cases: 0.93-1.08x).
# The per-pixel deposits stay inlined: as calls they made the general path 3x slower. The
# projection passes, called once per ring run, are inlined too (see :func:`_project`).
@njit(cache=True)
def _slab_hull(m, alpha, rc, h, delta):
    """Hull [u0, u1] of the Δφ in [−δ, δ] where |m cos(Δφ − α) + R| <= h (empty: u0 > u1).

    The slab |n·x̂| <= h contains the patch's |x| <= h (|n·x̂| = |x| sin ϖ / ϖ), so the hull
    is a superset of the ring pixels the patch can hold. A conservative 1e-12 widening
    keeps rounding on the safe side. ``m``, ``alpha``: amplitude and phase of the slab's
    P cos Δφ + Q sin Δφ (:func:`_slab_phases`: the phase is the same on every ring).
    """
    if m < 1e-300:
        return (-delta, delta) if abs(rc) <= h else (1.0, -1.0)
    lo = (-h - rc) / m - 1e-12
    hi = (h - rc) / m + 1e-12
    if lo > 1.0 or hi < -1.0:
        return 1.0, -1.0
    if lo <= -1.0 and hi >= 1.0:
        return -delta, delta
    c_near = max(_acos_approx(min(hi, 1.0)) - ACOS_ERR, 0.0)      # |Δφ − α| >= c_near ...
    c_far = min(_acos_approx(max(lo, -1.0)) + ACOS_ERR, math.pi)  # ... and <= c_far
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


@njit(cache=True)
def _slab_phases(ct0, ca, sa):
    """Per-point constants of the slabs: on the ring of sin θ = st, n·x̂ = st·mx cos(Δφ − αx) − ca ct st0
    and n·ŷ = st·my cos(Δφ − αy) + sa ct st0. Returns (mx, αx, my, αy), the same on every ring."""
    return (math.hypot(ca * ct0, sa), math.atan2(sa, ca * ct0),
            math.hypot(sa * ct0, ca), math.atan2(ca, -sa * ct0))


@njit(cache=True)
def _ring_run(ct_r, phi0_r, nphi, phi, geom, ct0, cos_r, half, phases):
    """First pixel (index along the ring at cos θ_r = ``ct_r``, φ₀_r) and length of the run that can hold patch pixels; length 0: none.

    The bounding disc (cos ϖ >= ``cos_r``) meets the ring in |Δφ| <= δ; the slabs
    |n·x̂|, |n·ŷ| <= half cut that down (:func:`_slab_hull`). One pixel of margin each side
    against rounding: the exact test is per pixel.
    """
    _, _, _, a2, st, st0, ca, sa = geom
    denom = st0 * st
    full = False
    delta = 0.0
    if denom < 1e-300:
        full = True
    else:
        cmin = (cos_r - ct0 * ct_r) / denom
        if cmin <= -1.0:
            full = True
        elif cmin < 1.0:
            delta = _acos_approx(cmin) + ACOS_ERR
    u_max = math.pi if full else delta
    # X = n·x̂ = ca a1 cos Δφ + sa st sin Δφ − ca a2 = st mx cos(Δφ − αx) − ca a2; Y likewise
    mx, ax, my, ay = phases
    x0, x1 = _slab_hull(st * mx, ax, -ca * a2, half, u_max)
    y0, y1 = _slab_hull(st * my, ay, sa * a2, half, u_max)
    u_lo = max(x0, y0)
    u_hi = min(x1, y1)
    if u_lo > u_hi:
        return 0, 0
    if full and u_lo <= -math.pi and u_hi >= math.pi:
        return 0, nphi
    dphi = 2.0 * math.pi / nphi
    j_lo = int(math.floor((phi + u_lo - dphi - phi0_r) / dphi))
    j_hi = int(math.ceil((phi + u_hi + dphi - phi0_r) / dphi))
    count = j_hi - j_lo + 1
    if count >= nphi:
        return 0, nphi
    return j_lo % nphi, count


@njit(cache=True, inline="always")
def _deposit(acc, b, slots, values, pw, weighted):
    """One sample into bin b of ``acc``: its hit (its weight ``pw``), each stacked field times
    ``pw`` into its slot and, for a weighted stack, a count into the last slot; with
    ``weighted`` = 2 the count sits in the middle slot and each field's plain sum follows it
    (see :func:`pixel_stack`)."""
    acc[b, 0] += pw
    for f in range(len(values)):
        if slots[f] >= 0:
            acc[b, slots[f]] += pw * values[f]
    if weighted == 1:
        acc[b, acc.shape[1] - 1] += 1.0
    elif weighted == 2:
        mid = acc.shape[1] // 2
        acc[b, mid] += 1.0
        for f in range(len(values)):
            if slots[f] >= 0:
                acc[b, mid + slots[f]] += values[f]


@njit(cache=True, inline="always")
def _dense_t_pol(acc, b, pw, t, q, u, qr, ur, weighted):
    """Fast path 1: T, Q, U, Qr, Ur in slots 1..5 (constant slots, no per-field branches:
    element by element, since a row view would cost a reference count per pixel and variable
    slot indices made this 1.7x slower), the count in 6 and the plain sums in 7..11."""
    acc[b, 0] += pw
    acc[b, 1] += pw * t
    acc[b, 2] += pw * q
    acc[b, 3] += pw * u
    acc[b, 4] += pw * qr
    acc[b, 5] += pw * ur
    if weighted:
        acc[b, 6] += 1.0
    if weighted == 2:
        acc[b, 7] += t
        acc[b, 8] += q
        acc[b, 9] += u
        acc[b, 10] += qr
        acc[b, 11] += ur


@njit(cache=True, inline="always")
def _dense_radial(acc, b, pw, qr, ur, weighted):
    """Fast path 2: Qr, Ur alone in slots 1, 2 (the birefringence stacks), likewise."""
    acc[b, 0] += pw
    acc[b, 1] += pw * qr
    acc[b, 2] += pw * ur
    if weighted:
        acc[b, 3] += 1.0
    if weighted == 2:
        acc[b, 4] += qr
        acc[b, 5] += ur


@njit(cache=True, inline="always")
def _deposit_pixel(acc, b, k, pix, w, maps, eb, slots, need_pol, centre_rot, centre_bins, pw, weighted):
    """The general path: pixel ``pix`` (run index k) into bin b >= 0, or into the central bins
    (b = −2), where ψ is undefined: (Q + iU)_patch = (Q + iU) e^{−2i angle}, Q_r = U_r = 0."""
    vq = 0.0
    vu = 0.0
    vqr = 0.0
    vur = 0.0
    if need_pol and b >= 0:
        vq, vu, vqr, vur = w[0][k], w[1][k], w[2][k], w[3][k]
    elif need_pol:
        q = maps[1, pix]
        u = maps[2, pix]
        vq = q * centre_rot[0] + u * centre_rot[1]
        vu = u * centre_rot[0] - q * centre_rot[1]
    values = (maps[0, pix] if slots[0] >= 0 else 0.0, vq, vu, vqr, vur,
              eb[0, pix] if slots[5] >= 0 else 0.0, eb[1, pix] if slots[6] >= 0 else 0.0)
    if b >= 0:
        _deposit(acc, b, slots, values, pw, weighted)
    else:
        # a pixel centre at the patch centre sits on the corner of the four
        # central bins (even nbin): it goes into all of them, keeping the symmetry
        c_lo, c_hi, nbin = centre_bins
        for by in range(c_lo, c_hi + 1):
            for bx in range(c_lo, c_hi + 1):
                _deposit(acc, by * nbin + bx, slots, values, pw, weighted)


#: :func:`_deposit_pixel` as an ordinary call, for the rare central pixel of the dense paths (see the note above)
_deposit_centre = njit(cache=True)(getattr(_deposit_pixel, "py_func", _deposit_pixel))  # (NUMBA_DISABLE_JIT: no py_func)


@njit(cache=True, inline="always")
def _accumulate_run(acc, run, bidx, w, maps, eb, usable, slots, mode, centre_rot, centre_bins, pw, weighted):
    """Add the pixels of one projected run that fell in the patch to ``acc`` (nbin², nslot),
    each with the point's weight ``pw`` (1 for an unweighted stack: x·1.0 is exact).

    ``run`` = (first pixel along the ring, length, nphi, RING index of the ring's first pixel);
    ``mode`` = (has_mask, accumulate, need_pol, dense: the fast path, see :func:`pixel_stack`);
    ``centre_rot`` = (cos, sin) of 2·angle, the patch rotation at the centre; ``centre_bins`` =
    (lowest, highest) central bin per axis, and nbin. Returns the pixels inside the patch and
    the usable ones among them. An unmasked dense stack takes its own loop (no mask test, and
    no pixel index for Q_r, U_r alone); the general loop below serves masks and coverage counts.
    """
    jj0, count, nphi, start = run
    has_mask, accumulate, need_pol, dense = mode
    w0, w1, w2, w3 = w
    cnt_in = 0
    cnt_use = 0
    # the square cuts the ring's run in one interval: find it, then work only there
    k_lo = 0
    while k_lo < count and bidx[k_lo] - BIN_CODE == -1:
        k_lo += 1
    k_hi = count - 1
    while k_hi >= k_lo and bidx[k_hi] - BIN_CODE == -1:
        k_hi -= 1
    if dense > 0 and accumulate and not has_mask:
        # the fast paths of an unmasked stack: every pixel in the patch is used, and the
        # radial path needs no pixel index (its values are in w2, w3) but at the centre
        # views from k_lo and unsigned bin and pixel indices: no wrap-around of negative
        # indices (see :func:`_project`); another 6-10% off the 5-field stacks
        m = k_hi + 1 - k_lo
        bs, v2s, v3s = bidx[k_lo:k_lo + m], w2[k_lo:k_lo + m], w3[k_lo:k_lo + m]
        v0s, v1s = w0[k_lo:k_lo + m], w1[k_lo:k_lo + m]
        trow = maps[0]
        for kk in range(m):
            b = bs[kk] - BIN_CODE
            if b == -1:
                continue
            cnt_in += 1
            if dense == 2 and b >= 0:
                _dense_radial(acc, np.uint64(b), pw, v2s[kk], v3s[kk], weighted)
                continue
            k = k_lo + kk
            jj = jj0 + k
            if jj >= nphi:
                jj -= nphi
            pix = start + jj
            if b >= 0:
                _dense_t_pol(acc, np.uint64(b), pw, trow[np.uint64(pix)], v0s[kk], v1s[kk], v2s[kk], v3s[kk],
                             weighted)
            else:
                _deposit_centre(acc, b, k, pix, w, maps, eb, slots, need_pol, centre_rot, centre_bins, pw, weighted)
        return cnt_in, cnt_in
    m = k_hi + 1 - k_lo
    bs, v0s, v1s, v2s, v3s = bidx[k_lo:k_lo + m], w0[k_lo:k_lo + m], w1[k_lo:k_lo + m], w2[k_lo:k_lo + m], w3[k_lo:k_lo + m]
    trow = maps[0]
    for kk in range(m):
        b = bs[kk] - BIN_CODE
        if b == -1:
            continue
        k = k_lo + kk
        jj = jj0 + k
        if jj >= nphi:
            jj -= nphi
        pix = start + jj
        cnt_in += 1
        if has_mask and not usable[np.uint64(pix)]:
            continue
        cnt_use += 1
        if not accumulate:
            continue
        if dense == 1 and b >= 0:
            _dense_t_pol(acc, np.uint64(b), pw, trow[np.uint64(pix)], v0s[kk], v1s[kk], v2s[kk], v3s[kk], weighted)
        elif dense == 2 and b >= 0:
            _dense_radial(acc, np.uint64(b), pw, v2s[kk], v3s[kk], weighted)
        else:
            _deposit_pixel(acc, b, k, pix, w, maps, eb, slots, need_pol, centre_rot, centre_bins, pw, weighted)
    return cnt_in, cnt_use


@njit(parallel=True, cache=True, fastmath=_FASTMATH, error_model="numpy", nogil=True)
def pixel_stack(theta0, phi0, angle, keep, rings, maps, eb, usable, slots, half, nbin, sign, rcoef,
                count_only, acc, bounds, n_in, n_use, pweight, weighted):
    """Accumulate field sums and pixel counts of the points of each chunk into its accumulator.

    Parameters
    ----------
    theta0, phi0, angle : float64 (npts,)
        Point positions and patch orientations (radians).
    keep : bool (npts,)
        Points to accumulate (all points are counted in ``n_in``/``n_use``).
    rings : tuple
        ``tuple(ring_layout(nside))``: the :class:`RingLayout` of the maps' Nside.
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
        The :data:`RATIO_TERMS` coefficients of asin(s)/s, highest order first
        (:func:`asin_ratio_coefficients`); a tuple, so that Horner's rule compiles unrolled.
    count_only : bool
        Only fill ``n_in``/``n_use`` (coverage pass).
    acc : float64 (nchunk, nbin*nbin, nslot [+ 1 if weighted] [+ nslot − 1 if weighted = 2])
        Accumulators, one per chunk of points (the chunks run in parallel), added to: [..., 0] pixel
        counts (weighted: Σ weight), [..., slot] field sums (times the weight), and for a
        weighted stack [..., nslot] the pixel counts; with ``weighted`` = 2 also
        [..., nslot + slot] the plain (unweighted) field sums, so that one pass gives both
        stacks. With ``count_only``, shape (nchunk, 1, 1).
    bounds : int64 (nchunk + 1,)
        Chunk c holds the points ``bounds[c]:bounds[c + 1]`` (increasing, within 0..npts):
        chunks can follow groups of points (:func:`saddlestack.stacking.stack_groups`).
    n_in, n_use : int64 (npts,)
        Pixels inside each patch, and usable ones among them (overwritten for the chunks' points).
    pweight : float64 (npts,)
        Weight of each point (all 1.0 when not ``weighted``).
    weighted : int
        0: plain stack; 1: keep the pixel counts in the extra last slot; 2: also the plain
        field sums after them.
    """
    nchunk = acc.shape[0]
    radius = math.sqrt(2.0) * half
    cos_r = math.cos(radius)
    grid = (half, nbin / (2.0 * half), nbin, CENTRE_EPS * CENTRE_EPS)
    s_q, s_u, s_qr, s_ur = slots[1], slots[2], slots[3], slots[4]
    need_pol = (s_q >= 0 or s_u >= 0 or s_qr >= 0 or s_ur >= 0) and not count_only
    # accumulation fast paths (:func:`_accumulate_run`): 1 = T, Q, U, Qr, Ur in slots 1..5,
    # 2 = Qr, Ur alone in slots 1, 2; 0 = the general path
    no_eb = slots[5] < 0 and slots[6] < 0 and need_pol
    dense = 0
    if no_eb and slots[0] == 1 and s_q == 2 and s_u == 3 and s_qr == 4 and s_ur == 5:
        dense = 1
    elif no_eb and slots[0] < 0 and s_q < 0 and s_u < 0 and s_qr == 1 and s_ur == 2:
        dense = 2
    c_hi = nbin // 2
    centre_bins = (c_hi - 1 if nbin % 2 == 0 else c_hi, c_hi, nbin)
    qrow = maps[1]
    urow = maps[2]
    ring_theta, ring_phi0, ring_nphi, ring_start, ring_trig, tc, ts, ring_st, ring_ct, ring_cp, ring_sp = rings
    maxn = ring_nphi.max()
    for c in prange(nchunk):
        # scratch for one ring run, with room for the projection's padding (RUN_PAD); rows padded
        # off multiples of 4 KiB (avoids 4K aliasing stalls)
        room = maxn + RUN_PAD
        bidx = np.empty(room + 40, np.int64)  # bin codes, written through a float64 view (BIN_CODE)
        bidx_f = bidx.view(np.float64)
        w = (np.empty(room + 24), np.empty(room + 56), np.empty(room + 88), np.empty(room + 120))
        lo = bounds[c]
        hi = bounds[c + 1]
        for i in range(lo, hi):
            th0 = theta0[i]
            st0 = math.sin(th0)
            ct0 = math.cos(th0)
            cp0 = math.cos(phi0[i])
            sp0 = math.sin(phi0[i])
            ca = math.cos(angle[i])
            sa = math.sin(angle[i])
            centre_rot = (ca * ca - sa * sa, 2.0 * ca * sa)
            phases = _slab_phases(ct0, ca, sa)
            mode = (usable.size > 0, keep[i] and not count_only, need_pol, dense)
            cnt_in = 0
            cnt_use = 0
            r0 = np.searchsorted(ring_theta, th0 - radius - 1e-12)
            r1 = np.searchsorted(ring_theta, th0 + radius + 1e-12, side="right")
            for r in range(r0, min(r1, ring_theta.size)):
                st = ring_st[r]
                ct = ring_ct[r]
                # Δφ = φ_j − φ_point = 2πj/nphi + phase: table rows rotated by the phase
                # (phase = φ₀_ring − φ_point: its cos, sin by the difference formulas)
                cph = ring_cp[r] * cp0 + ring_sp[r] * sp0
                sph = ring_sp[r] * cp0 - ring_cp[r] * sp0
                # n·e_θ(p₀) = a1 cos Δφ − a2, A = −p₀·e_θ(n) = a1 − a2 cos Δφ,
                # n·e_φ(p₀) = st sin Δφ, B = −p₀·e_φ(n) = st0 sin Δφ
                geom = (cph, sph, st * ct0, ct * st0, st, st0, ca, sa)
                nphi = ring_nphi[r]
                jj0, count = _ring_run(ct, ring_phi0[r], nphi, phi0[i], geom, ct0, cos_r, half, phases)
                if count == 0:
                    continue
                first = min(count, nphi - jj0)
                start = ring_start[r]
                for seg in range(2):  # the run may wrap past the ring's last pixel
                    j_seg = jj0 if seg == 0 else 0
                    k_seg = 0 if seg == 0 else first
                    n_seg = first if seg == 0 else count - first
                    if n_seg <= 0:
                        continue
                    t_seg = ring_trig[r] + j_seg
                    if dense == 2:
                        _project_radial(tc, ts, t_seg, k_seg, n_seg, geom, grid, rcoef, bidx_f, qrow, urow,
                                        start + j_seg, sign, w[2], w[3])
                    elif need_pol:
                        _project_stokes(tc, ts, t_seg, k_seg, n_seg, geom, grid, rcoef, bidx_f, qrow, urow,
                                        start + j_seg, sign, w[0], w[1], w[2], w[3])
                    else:
                        _project(tc, ts, t_seg, k_seg, n_seg, geom, grid, rcoef, bidx_f)
                n_r, u_r = _accumulate_run(acc[c], (jj0, count, nphi, start), bidx, w, maps, eb, usable, slots,
                                           mode, centre_rot, centre_bins, pweight[i], weighted)
                cnt_in += n_r
                cnt_use += u_r
            n_in[i] = cnt_in
            n_use[i] = cnt_use
