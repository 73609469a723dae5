"""Correctness tests of the stacker (saddlestack.stacking; paper §3.1-3.3, App. A).

Every reference here is independent of the stacker's geometry code (no test compares the
kernel with itself through one of its own options):

* a brute-force stacker written out below with explicit 3-vectors: sample directions
  n = cos ϖ p₀ + sin ϖ (cos ψ x̂ + sin ψ ŷ) built point by point, x̂ parallel-transported to n
  by a Rodrigues rotation about p₀ × n (not the stacker's closed-form γ − ψ), radial Stokes
  parameters from the convention's public definition, ``conventions.radial_stokes`` at the
  sample's ψ (not the stackers' γ in the sample's own frame), field values from
  ``ducc0.sht.synthesis_general`` at a tighter accuracy (exact sampler) or the map pixels of
  ``healpy.query_disc`` (pixel sampler), at 1° to 20°, on the poles and across the seam;
* symmetries the stack must have whatever the implementation: invariance under a rotation
  of the whole sky and its catalogue, mirror parity (E even, B odd), the m content of
  saddle stacks (theory/profiles.py), the radial profile of an axisymmetric E or B spot
  (closed form with scipy's associated Legendre functions);
* E and B stacked as their own fields versus the brute force of the scalar maps
  synthesised from their coefficients.

Tolerances are stated next to each assertion with the reason for their size.
"""
import dataclasses
import math

import ducc0
import healpy as hp
import numpy as np
import pytest
from scipy import special

import saddlestack as ss
from saddlestack.critical import CriticalPoints
from saddlestack.sky import sky_fingerprint
from saddlestack.errors import InputError
from saddlestack.sims import synthesize
from saddlestack import conventions
from saddlestack.conventions import CENTRE_EPS, RADIAL_SIGN, radial_stokes
from saddlestack.stacking import Stack, stack

FIELDS = ("T", "Q", "U", "Qr", "Ur")
DEG = math.pi / 180
ARCMIN = DEG / 60


# -- helpers: catalogues, vectors --------------------------------------------------------------
def make_points(theta, phi, angle, meta=None) -> CriticalPoints:
    """A hand-made catalogue (no nside/sky in meta, so the catalogue check is skipped)."""
    theta = np.atleast_1d(np.asarray(theta, np.float64))
    n = theta.size
    z = np.zeros(n)
    return CriticalPoints(theta=theta, phi=np.broadcast_to(np.asarray(phi, np.float64), (n,)).copy(),
                          kind=np.full(n, "saddle"), pix=np.zeros(n, np.int64), value=z, nu=z, grad2=z,
                          hessian=np.zeros((n, 3)), eigenvalues=np.zeros((n, 2)),
                          angle=np.broadcast_to(np.asarray(angle, np.float64), (n,)).copy(),
                          laplacian=z, meta={} if meta is None else meta)


def basis(theta, phi):
    """Unit vector r and the local e_θ, e_φ at (θ, φ) (arrays of shape (..., 3))."""
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    r = np.stack([st * cp, st * sp, ct], -1)
    et = np.stack([ct * cp, ct * sp, -st], -1)
    ep = np.stack([-sp, cp, np.zeros_like(sp)], -1)
    return r, et, ep


def patch_axes(theta0, phi0, angle):
    """p₀, x̂ (at ``angle`` from e_θ towards e_φ) and ŷ = p₀ × x̂ (right-handed)."""
    p0, et, ep = basis(theta0, phi0)
    xh = math.cos(angle) * et + math.sin(angle) * ep
    return p0, xh, np.cross(p0, xh)


def vec2ang(n):
    n = np.atleast_2d(n)
    return (np.arctan2(np.hypot(n[:, 0], n[:, 1]), n[:, 2]),
            np.mod(np.arctan2(n[:, 1], n[:, 0]), 2 * np.pi))


def angle_in_frame(v, theta, phi):
    """Angle of the tangent vector v from e_θ(θ, φ) towards e_φ(θ, φ)."""
    _, et, ep = basis(theta, phi)
    return np.arctan2(np.sum(v * ep, -1), np.sum(v * et, -1))


def transported_xhat(p0, xh, n):
    """x̂ parallel-transported from p₀ to each n along the geodesic: the rotation by the
    geodesic angle about k = p₀ × n / |p₀ × n| (Rodrigues' formula)."""
    cross = np.cross(p0, n)
    s = np.linalg.norm(cross, axis=-1)
    c = n @ p0
    w = np.arctan2(s, c)[:, None]
    k = cross / np.where(s > 0, s, 1.0)[:, None]
    out = xh * np.cos(w) + np.cross(k, xh) * np.sin(w) + k * (k @ xh)[:, None] * (1 - np.cos(w))
    return np.where((s > 0)[:, None], out, xh)


def patch_fields(p0, xh, n, theta, phi, x, y, t, p, sign):
    """T, Q, U, Qr, Ur in the patch frame of samples n at patch coordinates (x, y), from the
    sky's T and P = Q + iU in the (e_θ, e_φ) frame of (θ, φ)."""
    beta = angle_in_frame(transported_xhat(p0, xh, n), theta, phi)
    pp = p * np.exp(-2j * beta)
    qr, ur = radial_stokes(pp.real, pp.imag, np.arctan2(y, x), sign)
    centre = np.hypot(x, y) < CENTRE_EPS  # documented: Qr = Ur = 0 at the centre
    return {"T": t, "Q": pp.real, "U": pp.imag, "Qr": np.where(centre, 0.0, qr), "Ur": np.where(centre, 0.0, ur)}


def bin_centres(size, npix):
    return -size / 2 + size / npix * (np.arange(npix) + 0.5)


# -- brute-force reference stackers ------------------------------------------------------------
def brute_exact(sky, points, angles, size, npix, *, oversample=1, sign=1, usable=None,
                fields=FIELDS, eps=1e-12):
    """Mean of the band-limited fields over oversample² sub-bin centres per bin (hits, images)."""
    sub = npix * oversample
    c = bin_centres(size, sub)
    xg, yg = np.meshgrid(c, c)  # [iy, ix]
    x, y = xg.ravel(), yg.ravel()
    iy, ix = np.meshgrid(np.arange(sub) // oversample, np.arange(sub) // oversample, indexing="ij")
    bins = (iy * npix + ix).ravel()
    w, psi = np.hypot(x, y), np.arctan2(y, x)
    geo = []
    for th0, ph0, a in zip(points.theta, points.phi, angles):
        p0, xh, yh = patch_axes(th0, ph0, a)
        n = (np.cos(w)[:, None] * p0 + (np.sin(w) * np.cos(psi))[:, None] * xh
             + (np.sin(w) * np.sin(psi))[:, None] * yh)
        # (at a pole vec2ang gives φ = 0 whatever φ₀; β is then measured in that frame,
        # which is as right as any other: the reference has no special centre case)
        theta, phi = vec2ang(n)
        geo.append((p0, xh, n, theta, phi))
    loc = np.concatenate([np.stack([g[3], g[4]], -1) for g in geo])
    tval = ducc0.sht.synthesis_general(alm=sky.alm[:1].copy(), spin=0, lmax=sky.lmax, loc=loc, epsilon=eps)[0]
    qu = ducc0.sht.synthesis_general(alm=sky.alm[1:].copy(), spin=2, lmax=sky.lmax, loc=loc, epsilon=eps)
    sums = {f: np.zeros(npix * npix) for f in fields}
    hits = np.zeros(npix * npix, np.int64)
    ns = x.size
    for i, (p0, xh, n, theta, phi) in enumerate(geo):
        sl = slice(i * ns, (i + 1) * ns)
        v = patch_fields(p0, xh, n, theta, phi, x, y, tval[sl], qu[0, sl] + 1j * qu[1, sl], sign)
        good = np.ones(ns, bool) if usable is None else usable[hp.ang2pix(sky.nside, theta, phi)]
        hits += np.bincount(bins[good], minlength=npix * npix)
        for f in fields:
            sums[f] += np.bincount(bins[good], v[f][good], minlength=npix * npix)
    images = {f: np.where(hits > 0, sums[f] / np.maximum(hits, 1), 0.0).reshape(npix, npix) for f in fields}
    return images, hits.reshape(npix, npix)


def pixel_patch_coords(nside, theta0, phi0, angle, size, npix):
    """Pixel centres near a patch and their patch coordinates, with explicit vectors.

    Returns a dict: pix, n (vectors), theta, phi, x, y, rad (ϖ), inside (centre in the
    square), bin (flat [iy, ix] index), edge (within 1e-9 bin widths of a bin edge).
    """
    half, dx = size / 2, size / npix
    p0, xh, yh = patch_axes(theta0, phi0, angle)
    pix = hp.query_disc(nside, p0, math.sqrt(2) * half + 2 * hp.nside2resol(nside))
    n = np.array(hp.pix2vec(nside, pix)).T
    theta, phi = hp.pix2ang(nside, pix)
    xx, yy, zz = n @ xh, n @ yh, n @ p0
    s = np.hypot(xx, yy)
    rad = np.arctan2(s, zz)
    scale = np.where(s > 0, rad / np.where(s > 0, s, 1.0), 0.0)
    x, y = scale * xx, scale * yy
    ux, uy = (x + half) / dx, (y + half) / dx
    inside = (ux >= 0) & (ux < npix) & (uy >= 0) & (uy < npix)
    edge = (np.abs(ux - np.rint(ux)) < 1e-9) | (np.abs(uy - np.rint(uy)) < 1e-9)
    ix = np.floor(np.clip(ux, 0, npix - 1)).astype(np.int64)
    b = np.floor(np.clip(uy, 0, npix - 1)).astype(np.int64) * npix + ix
    return dict(p0=p0, xh=xh, pix=pix, n=n, theta=theta, phi=phi, x=x, y=y, rad=rad, inside=inside,
                bin=b, edge=edge)


def brute_pixel(sky, points, angles, size, npix, *, sign=1, usable=None, fields=FIELDS):
    """Mean over the map pixels whose centres fall in each bin.

    Returns images, hits, the pixel centres inside each patch (usable or not) and the
    number of them within 1e-9 bin widths of a bin edge (where rounding decides the bin).
    A pixel centre at the patch centre itself (catalogue points sit on pixel centres) is
    added, as documented in the kernel, to the central 2×2 bins (1 for odd npix).
    """
    sums = {f: np.zeros(npix * npix) for f in fields}
    hits = np.zeros(npix * npix, np.int64)
    n_in, n_edge = [], 0
    c_hi = npix // 2
    c_lo = c_hi - 1 if npix % 2 == 0 else c_hi
    centre_bins = [by * npix + bx for by in range(c_lo, c_hi + 1) for bx in range(c_lo, c_hi + 1)]
    for th0, ph0, a in zip(points.theta, points.phi, angles):
        g = pixel_patch_coords(sky.nside, th0, ph0, a, size, npix)
        n_edge += int(np.count_nonzero(g["inside"] & g["edge"] & (g["rad"] >= CENTRE_EPS)))
        n_in.append(int(np.count_nonzero(g["inside"])))
        keep = g["inside"] if usable is None else g["inside"] & usable[g["pix"]]
        pix, n, theta, phi, x, y, b, rad = (g[k][keep] for k in ("pix", "n", "theta", "phi", "x", "y", "bin", "rad"))
        v = patch_fields(g["p0"], g["xh"], n, theta, phi, x, y, sky.maps[0, pix],
                         sky.maps[1, pix] + 1j * sky.maps[2, pix], sign)
        cen = rad < CENTRE_EPS
        for f in fields:
            sums[f] += np.bincount(b[~cen], v[f][~cen], minlength=npix * npix)
            sums[f][centre_bins] += v[f][cen].sum()
        hits += np.bincount(b[~cen], minlength=npix * npix)
        hits[centre_bins] += int(cen.sum())
    images = {f: np.where(hits > 0, sums[f] / np.maximum(hits, 1), 0.0).reshape(npix, npix) for f in fields}
    return images, hits.reshape(npix, npix), np.array(n_in), n_edge


def field_rms(sky):
    """Sky rms of T and of the polarisation amplitude, the scale for absolute tolerances."""
    t = float(np.std(sky.maps[0]))
    p = float(np.sqrt(np.mean(sky.maps[1] ** 2 + sky.maps[2] ** 2)))
    return {"T": t, "Q": p, "U": p, "Qr": p, "Ur": p, "E": p, "B": p}


def assert_stack_close(got, ref, scale, rel, fields=FIELDS, what=""):
    for f in fields:
        err = np.max(np.abs(got[f] - ref[f])) / scale[f]
        assert err < rel, f"{what} {f}: max |Δ| = {err:.3g} × field rms (tolerance {rel:g})"


# -- skies -------------------------------------------------------------------------------------
#: The small sky of the brute-force, pole, mask, I/O and E/B tests: Nside 128 (27.5'
#: pixels), 1° beam, band limit 3 Nside − 1.
NSIDE, FWHM = 128, 60 * ARCMIN


@pytest.fixture(scope="module")
def sky(scalar_spectra):
    return ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=7)


@pytest.fixture(scope="module")
def saddles(sky):
    """100 saddles spread over the sky (the catalogue is sorted by pixel, so take a stride)."""
    pts = ss.find_critical_points(sky).select("saddle")
    return pts[np.linspace(0, len(pts) - 1, 100).astype(int)]


#: The simulation of the m-mode and pixel-vs-exact tests: Nside 256, 40' beam (the beam spans
#: 3 pixels, so the grid finds the saddles cleanly), ~25,000 saddles.
@pytest.fixture(scope="module")
def sim256(scalar_spectra):
    sky = ss.simulate_sky(scalar_spectra, 256, fwhm=40 * ARCMIN, rng=5)
    return sky, ss.find_critical_points(sky).select("saddle")


# -- 1. rotating the sky and its catalogue ------------------------------------------------------
def rotate_catalogue(points, rot, meta=None):
    """Positions p → R p, and the λ₊ direction x̂ → R x̂ re-expressed as an angle from the
    new point's e_θ towards its e_φ."""
    p0, et, ep = basis(points.theta, points.phi)
    xh = np.cos(points.angle)[:, None] * et + np.sin(points.angle)[:, None] * ep
    theta, phi = vec2ang(p0 @ rot.T)
    return make_points(theta, phi, angle_in_frame(xh @ rot.T, theta, phi), meta=meta)


def euler_zyz(psi, theta, phi):
    """Active rotation matrix R = R_z(φ) R_y(θ) R_z(ψ) (ducc0.sht.rotate_alm's angles)."""
    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    ry = np.array([[math.cos(theta), 0, math.sin(theta)], [0, 1, 0], [-math.sin(theta), 0, math.cos(theta)]])
    return rz(phi) @ ry @ rz(psi)


def test_rotation_invariance(sky, saddles):
    angles = (1.9, 2.1, 0.7)
    rot = euler_zyz(*angles)
    # ducc0 rotates the alm in ~1 ms where healpy.Rotator.rotate_alm takes ~13 s at lmax 383;
    # they are the same operation (checked on a truncated alm). T, E, B are rotation scalars.
    alm = ducc0.sht.rotate_alm(sky.alm.copy(), sky.lmax, *angles)
    small = np.array(hp.resize_alm(sky.alm, sky.lmax, sky.lmax, 20, 20))
    by_healpy = small.copy()
    hp.rotator.rotate_alm(by_healpy, matrix=rot)  # what healpy.Rotator.rotate_alm calls
    np.testing.assert_allclose(ducc0.sht.rotate_alm(small, 20, *angles), by_healpy,
                               atol=1e-10 * np.abs(small).max())
    rsky = ss.Sky(maps=synthesize(alm, NSIDE), fwhm=sky.fwhm, alm=alm)
    # the convention, pinned: the rotated sky at R n is the original at n
    vec = np.array(hp.pix2vec(NSIDE, saddles.pix[:20])).T
    t_rot = ducc0.sht.synthesis_general(alm=alm[:1].copy(), spin=0, lmax=sky.lmax,
                                        loc=np.stack(vec2ang(vec @ rot.T), -1), epsilon=1e-12)[0]
    np.testing.assert_allclose(t_rot, sky.T[saddles.pix[:20]], atol=1e-9 * sky.T.std())
    # The 100 saddles, plus points that the rotation takes exactly onto the poles and the seam.
    targets = np.array([[0, 0, 1], [0, 0, -1], basis(1.0, 1e-3)[0], basis(2.0, 2 * math.pi - 1e-3)[0],
                        basis(4 * DEG, 3.0)[0]])
    theta, phi = vec2ang(targets @ rot)  # R⁻¹ = Rᵀ
    extra = make_points(theta, phi, [0.3, -1.2, 1.5, 0.0, 2.0])
    pts = make_points(np.r_[saddles.theta, extra.theta], np.r_[saddles.phi, extra.phi],
                      np.r_[saddles.angle, extra.angle], meta=saddles.meta)
    rpts = rotate_catalogue(pts, rot, meta={"nside": NSIDE, "sky": sky_fingerprint(rsky)})
    np.testing.assert_allclose(rpts.theta[-5:-3], [0, math.pi], atol=1e-12)

    size, npix = 8 * DEG, 8
    kw = dict(size=size, npix=npix, fields=FIELDS)
    # Exact sampler: R maps every sample direction onto its rotated twin, so the stacks agree
    # up to ducc0's epsilon = 1e-10 (of the field rms) and rotate_alm's rounding (~1e-13);
    # measured max 2e-14..7e-14 of the rms. A frame or spin-2 error under rotation is O(1).
    ex0 = stack(sky, pts, method="exact", oversample=2, **kw)
    ex1 = stack(rsky, rpts, method="exact", oversample=2, **kw)
    assert_stack_close(ex1, ex0, field_rms(sky), 1e-8, what="exact, rotated vs original")
    # Pixel sampler: the rotated pixel grid samples each bin at other points, so the stacks
    # differ by the pixelisation error. Measure that error on the original sky against the
    # area average (exact sampler, 8² samples per bin): e₀ = rms(pixel − exact). The rotated
    # stack carries an independent error of the same size, so |Δ| ≈ √2 e₀; allow 2.5 e₀
    # (measured 1.15-1.5 e₀). Not rotating the orientation angles gives |Δ| = 4.9-8.6 e₀
    # (asserted > 3.5 e₀ below), so this comparison can fail.
    area = stack(sky, pts, method="exact", oversample=8, **kw)
    px0 = stack(sky, pts, **kw)
    px1 = stack(rsky, rpts, **kw)
    unrotated_angles = stack(rsky, make_points(rpts.theta, rpts.phi, pts.angle), **kw)

    def rms(a):
        return float(np.sqrt(np.mean(a**2)))

    for f in FIELDS:
        e0 = rms(px0[f] - area[f])
        # the pixelisation error is below the signal (1° bins hold ~5 pixels; measured
        # e₀ = 0.15-0.26 of the stack rms; a spin-2 or frame error makes it > 1)
        assert e0 < 0.5 * rms(area[f]), f
        assert rms(px1[f] - px0[f]) < 2.5 * e0, f"pixel, rotated vs original {f}"
        assert rms(unrotated_angles[f] - px0[f]) > 3.5 * e0, f


# -- 2. brute force ----------------------------------------------------------------------------
def test_exact_sampler_matches_brute_force(sky, saddles):
    size, npix, ov = 8 * DEG, 16, 2
    ref, ref_hits = brute_exact(sky, saddles, saddles.angle, size, npix, oversample=ov)
    got = stack(sky, saddles, size=size, npix=npix, method="exact", oversample=ov, fields=FIELDS)
    assert got.n_points == len(saddles) and got.meta["method"] == "exact"
    np.testing.assert_array_equal(got.hits, ref_hits)
    assert np.all(got.hits == ov * ov * len(saddles))
    # Both evaluate the same band-limited field; they differ by ducc0's interpolation error
    # (the stacker asks for epsilon = 1e-10 relative to the alm norm ~ field rms, the
    # reference 1e-12) plus rounding in the two geometries (~1e-15). 1e-8 × rms leaves a
    # factor 100 over epsilon (measured: max 7e-14..9e-14 of the rms); a frame or spin-2
    # error would be O(1).
    assert_stack_close(got, ref, field_rms(sky), 1e-8, what="exact vs brute force")


@pytest.mark.parametrize("orientation", ["hessian", "natural"])
def test_pixel_sampler_matches_brute_force(sky, saddles, orientation):
    size, npix = 8 * DEG, 16
    angles = saddles.angle if orientation == "hessian" else np.zeros(len(saddles))
    ref, ref_hits, n_in, n_edge = brute_pixel(sky, saddles, angles, size, npix)
    got = stack(sky, saddles, size=size, npix=npix, orientation=orientation, fields=FIELDS)
    if orientation == "hessian":
        # generic angles: no pixel centre on a bin edge, so exactly the same pixels per bin
        assert n_edge == 0
        np.testing.assert_array_equal(got.hits, ref_hits)
    # Every catalogue point sits on a pixel centre, which goes into the 4 central bins.
    assert got.hits.sum() == n_in.sum() + 3 * len(saddles)
    assert_pixel_match(got, ref, ref_hits, n_edge, field_rms(sky), f"pixel vs brute force, {orientation}")


def assert_pixel_match(got, ref, ref_hits, n_edge, scale, what, fields=FIELDS):
    """Same pixels in the same bins, except pixel centres lying on a bin edge to rounding
    (the stacker gets x, y from an asin series, the reference from atan2), which may land
    on either side: each such pixel moves one hit between two neighbouring bins. (With
    orientation "natural", a point on a pixel centre or at φ = 0 has the pixels of its
    meridian on the y = 0 edge.) In the bins not touching a changed bin the means agree to
    rounding: sums of ~50 terms with phases computed two ways, ~1e-14 of the field rms;
    1e-11 is a safe bound that any wrong pixel, bin or phase exceeds by orders of magnitude."""
    diff = np.abs(got.hits - ref_hits)
    assert diff.sum() <= 2 * n_edge, f"{what}: {diff.sum()} hits differ, only {n_edge} pixels on bin edges"
    same = ~_touches_edge(diff)
    assert same.mean() > 0.5, f"{what}: too few clean bins to compare"
    for f in fields:
        err = np.max(np.abs(got[f] - ref[f])[same]) / scale[f]
        assert err < 1e-11, f"{what} {f}: max |Δ| = {err:.3g} × field rms"


def _touches_edge(diff):
    """Bins whose hits differ and their 4 neighbours (a bin that lost an edge pixel to a
    neighbour and gained another from its other side keeps its hits but not its pixels)."""
    bad = diff > 0
    out = bad.copy()
    out[1:] |= bad[:-1]
    out[:-1] |= bad[1:]
    out[:, 1:] |= bad[:, :-1]
    out[:, :-1] |= bad[:, 1:]
    return out


def test_pixel_sampler_off_grid_points_and_hits(sky):
    """Random points off the pixel grid, random angles: no centre pixel, no edge cases, so
    the hits are exactly the pixel centres inside the patches."""
    rng = np.random.default_rng(3)
    n = 60
    pts = make_points(np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * np.pi, n), rng.uniform(-1.5, 1.5, n))
    size, npix = 6 * DEG, 13   # odd npix: a central bin exists
    ref, ref_hits, n_in, n_edge = brute_pixel(sky, pts, pts.angle, size, npix, sign=-1)
    got = stack(sky, pts, size=size, npix=npix, radial_sign=-1)
    assert n_edge == 0
    np.testing.assert_array_equal(got.hits, ref_hits)
    assert got.hits.sum() == n_in.sum()
    assert_stack_close(got, ref, field_rms(sky), 1e-11, what="pixel vs brute force (off grid)")


# -- 3. pure E and pure B patterns: symmetry and sign ----------------------------------------------
SPOT_NSIDE, SPOT_LMAX, SPOT_SIGMA = 64, 191, 2 * DEG


def spot_coefficients(lmax=SPOT_LMAX, sigma=SPOT_SIGMA):
    """a_ℓ0 > 0 of an axisymmetric Gaussian spot of width σ about the north pole."""
    ell = np.arange(lmax + 1)
    a = np.sqrt((2 * ell + 1) / (4 * np.pi)) * np.exp(-0.5 * ell * (ell + 1) * sigma**2)
    a[:2] = 0  # E and B start at ℓ = 2
    return a


def spot_profile(theta, lmax=SPOT_LMAX):
    """−Σ a_ℓ0 ₂Y_ℓ0(θ), ₂Y_ℓ0 = √((2ℓ+1)/4π (ℓ−2)!/(ℓ+2)!) P_ℓ²(cos θ) (scipy's P_ℓ^m).

    For an a_E(ℓ, 0) spot this is Q in the (e_θ, e_φ) frame around the north pole, where e_θ
    points away from the centre: the radial Stokes Q_r (U = 0); for an a_B spot it is U = U_r
    (Q = 0). With a_ℓ0 > 0 it is negative near the centre: tangential polarisation.
    """
    ell = np.arange(2, lmax + 1)
    norm = np.sqrt((2 * ell + 1) / (4 * np.pi) / ((ell - 1.0) * ell * (ell + 1) * (ell + 2)))
    x = np.cos(np.asarray(theta, np.float64))[..., None]
    return -np.sum(spot_coefficients(lmax)[2:] * norm * special.lpmv(2, ell, x), axis=-1)


def spot_sky(kind, rot=None):
    alm = np.zeros((3, hp.Alm.getsize(SPOT_LMAX)), np.complex128)
    alm[{"E": 1, "B": 2}[kind], hp.Alm.getidx(SPOT_LMAX, np.arange(SPOT_LMAX + 1), 0)] = spot_coefficients()
    if rot is not None:
        alm = ducc0.sht.rotate_alm(alm, SPOT_LMAX, *rot)
    return ss.Sky(maps=synthesize(alm, SPOT_NSIDE), fwhm=0.0, alm=alm)


def test_spot_profile_matches_healpy_convention():
    """The closed form, and so the sign (Q_r < 0 around a positive E spot), is healpy's."""
    for kind, row in (("E", 1), ("B", 2)):
        alm = np.zeros((3, hp.Alm.getsize(SPOT_LMAX)), np.complex128)
        alm[row, hp.Alm.getidx(SPOT_LMAX, np.arange(SPOT_LMAX + 1), 0)] = spot_coefficients()
        t, q, u = hp.alm2map(alm, SPOT_NSIDE, lmax=SPOT_LMAX, pol=True)
        pix = hp.query_disc(SPOT_NSIDE, [0, 0, 1], 10 * DEG)
        theta, _ = hp.pix2ang(SPOT_NSIDE, pix)
        prof = spot_profile(theta)
        # healpy's transforms are accurate to ~1e-12 of the amplitude for a band-limited input
        on, off = (q, u) if kind == "E" else (u, q)
        np.testing.assert_allclose(on[pix], prof, atol=1e-9 * np.abs(prof).max())
        np.testing.assert_allclose(off[pix], 0, atol=1e-9 * np.abs(prof).max())
    assert spot_profile(0.5 * DEG) < 0  # tangential near a positive spot


@pytest.mark.parametrize("where", ["north pole", "rotated"])
@pytest.mark.parametrize("kind", ["E", "B"])
def test_axisymmetric_spot(kind, where):
    """A pure E (B) spot centred on the pole or, rotated, anywhere, against its closed form:
    Q_r = sign·profile(ϖ), U_r = 0 (E) or U_r = sign·profile(ϖ), Q_r = 0 (B), and in the patch
    frame Q + iU = (Q_r + iU_r)|_{sign=+1} e^{2iψ}, for both ``radial_sign`` values."""
    if where == "north pole":
        sky = spot_sky(kind)
        theta0, phi0 = 0.0, 0.8  # e_θ, e_φ at the pole are those of the meridian φ₀
    else:
        rot = (0.4, 1.1, 2.3)
        sky = spot_sky(kind, rot)
        theta0, phi0 = (float(v[0]) for v in vec2ang(euler_zyz(*rot) @ np.array([0.0, 0.0, 1.0])))
    phase = 1.0 if kind == "E" else 1j   # Q_r + iU_r = phase × profile (sign +1)
    amp = np.abs(spot_profile(np.linspace(0, 8 * DEG, 50))).max()
    size, npix = 10 * DEG, 20

    def expected(rad, psi, sign):
        radial = phase * spot_profile(rad)
        patch = radial * np.exp(2j * psi)
        return {"T": np.zeros_like(rad), "Q": patch.real, "U": patch.imag,
                "Qr": sign * radial.real, "Ur": sign * radial.imag}

    for orientation, angle in (("hessian", 0.4), ("natural", 0.0)):
        pts = make_points([theta0], [phi0], [angle])
        g = pixel_patch_coords(SPOT_NSIDE, theta0, phi0, angle, size, npix)
        b = g["bin"][g["inside"]]
        hits = np.bincount(b, minlength=npix * npix)
        for sign in (1, -1):
            kw = dict(size=size, npix=npix, orientation=orientation, radial_sign=sign)
            # Exact sampler, one sample per bin at its centre: the closed form there. Error:
            # ducc0's epsilon 1e-10 of the alm norm (~ the amplitude), so 1e-8 × amplitude.
            ex = stack(sky, pts, method="exact", **kw)
            assert ex.meta["radial_sign"] == sign
            ref = expected(ex.radius(), ex.azimuth(), sign)
            for f in FIELDS:
                np.testing.assert_allclose(ex[f], ref[f], atol=1e-8 * amp, err_msg=f"exact {f}, sign {sign}")
            if kind == "E":
                assert np.all(sign * ex["Qr"][ex.radius() < SPOT_SIGMA] < 0), "a positive E spot is ringed tangentially"
            # Pixel sampler: every pixel's values are the closed form at its centre (maps
            # synthesised at the pixel centres, ~1e-13 of the amplitude), so each bin is the
            # mean of the closed form over its pixels, to rounding: 1e-11 × amplitude.
            px = stack(sky, pts, **kw)
            assert px.meta["radial_sign"] == sign
            np.testing.assert_array_equal(px.hits.ravel(), hits)
            ref = expected(g["rad"][g["inside"]], np.arctan2(g["y"], g["x"])[g["inside"]], sign)
            for f in FIELDS:
                mean = np.bincount(b, ref[f], minlength=npix * npix) / np.maximum(hits, 1)
                np.testing.assert_allclose(px[f].ravel(), mean, atol=1e-11 * amp, err_msg=f"pixel {f}, sign {sign}")
    assert RADIAL_SIGN == 1


def test_radial_stokes_function():
    rng = np.random.default_rng(0)
    q, u, psi = rng.normal(size=(3, 100))
    # written out: the polarisation rotated into the radial frame at ψ
    qr = q * np.cos(2 * psi) + u * np.sin(2 * psi)
    ur = -q * np.sin(2 * psi) + u * np.cos(2 * psi)
    got = radial_stokes(q, u, psi)
    np.testing.assert_allclose(got, (qr, ur), atol=1e-14)
    np.testing.assert_allclose(radial_stokes(q, u, psi, sign=-1), (-qr, -ur), atol=1e-14)
    # radial polarisation (Q > 0 along x, ψ = 0; Q < 0 along y, ψ = π/2) has Q_r > 0
    assert radial_stokes(1.0, 0.0, 0.0)[0] > 0 and radial_stokes(-1.0, 0.0, np.pi / 2)[0] > 0
    with pytest.raises(InputError):
        radial_stokes(q, u, psi, sign=2)


def test_mirror_parity_pure_b_sky(scalar_spectra):
    """Deterministic parity: a T sky with an uncorrelated pure-B polarisation, stacked on its
    T saddles, and its mirror image φ → −φ stacked on the mirrored saddles (angle → −angle).
    The mirror maps the patch (x, y) to (x, −y) and flips U (COSMO): a_T → a_T*, a_E → a_E*,
    a_B → −a_B* (B is a pseudo-scalar). So T, Q, Q_r are even and U, U_r, B odd. A sign slip
    between the B and E parts of the spin-2 synthesis or rotation, or a mirror-asymmetric
    pixel walk, breaks it."""
    nside = 64
    t_sky = ss.simulate_sky(scalar_spectra, nside, fwhm=2 * DEG, rng=21)
    b_alm = 3 * ss.simulate_sky(scalar_spectra, nside, fwhm=2 * DEG, rng=22).alm[1]  # uncorrelated with T
    alm = np.array([t_sky.alm[0], np.zeros_like(b_alm), b_alm])
    sky = ss.Sky(maps=synthesize(alm, nside), fwhm=2 * DEG, alm=alm)
    mirror_alm = np.array([np.conj(alm[0]), np.zeros_like(b_alm), -np.conj(alm[2])])
    mirror = ss.Sky(maps=synthesize(mirror_alm, nside), fwhm=2 * DEG, alm=mirror_alm)
    pts = ss.find_critical_points(sky).select("saddle")
    pts = pts[np.linspace(0, len(pts) - 1, 40).astype(int)]
    mpts = make_points(pts.theta, np.mod(-pts.phi, 2 * np.pi), -pts.angle)
    fields = FIELDS + ("B",)
    parity = {"T": 1, "Q": 1, "U": -1, "Qr": 1, "Ur": -1, "B": -1}
    scale = field_rms(sky)
    for method, tol in (("exact", 1e-8), ("pixel", 1e-10)):
        # exact: ducc0's epsilon 1e-10 (of the rms) on both sides; pixel: the mirrored pixel
        # grid is the same grid (φ_j → −φ_j maps ring pixel centres onto each other), so
        # only rounding of the synthesised maps (~1e-13) separates the two
        a = stack(sky, pts, size=10 * DEG, npix=10, method=method, fields=fields)
        b = stack(mirror, mpts, size=10 * DEG, npix=10, method=method, fields=fields)
        np.testing.assert_array_equal(b.hits, a.hits[::-1])
        for f in fields:
            err = np.abs(b[f] - parity[f] * a[f][::-1]).max() / scale[f]
            assert err < tol, f"{method} {f}: mirror relation off by {err:.3g} × rms"
            assert np.abs(a[f]).max() > 1e-3 * scale[f]  # not trivially zero


# -- 4. m-mode content of saddle stacks -----------------------------------------------------------
def ring_moments(img, x, ms, nring):
    """c_m(r_k) = mean over the bins of annulus k of img e^{−imψ}; returns (c (len(ms), nring),
    bins per annulus).

    The bins of an annulus of a centred square grid form a set invariant under the square's
    8 symmetries, so the discrete sums are exactly orthogonal between the m = 2 pattern
    cos 2ψ and m = 0, ±4 (it is odd under the 90° rotation, they are even), and between
    sin 4ψ and m = 0, ±2 (odd under x → −x): aliasing of the grid only moves power by
    multiples of 4 in m to m ≡ 2 mod 4 (m = ±6, not tested), never into the modes tested
    to be empty.
    """
    r = np.hypot(x[None, :], x[:, None])
    psi = np.arctan2(x[:, None], x[None, :])
    edges = np.linspace(0, x.max() + 0.5 * (x[1] - x[0]), nring + 1)
    c = np.zeros((len(ms), nring), np.complex128)
    count = np.zeros(nring)
    for k in range(nring):
        sel = (r >= edges[k]) & (r < edges[k + 1])
        count[k] = sel.sum()
        for j, m in enumerate(ms):
            c[j, k] = np.mean(img[sel] * np.exp(-1j * m * psi[sel]))
    return c, count


def test_saddle_stack_m_modes(sim256):
    """All ~25,000 saddles of a Nside-256, 40'-beam sky (oriented, pixel sampler): T is
    m = ±2 (with the λ₊ axis along x: a cos 2ψ pattern, positive along x), Q_r + iU_r is
    m = ±2, U is m = ±4 and Q is m = 0, ±4 (theory/profiles.py: for saddles without a ν cut
    b_ν = b_κ = 0, leaving only the ε (quadrupole) terms, and no TB)."""
    sky, sad = sim256
    k = 8
    # noise from the scatter of 8 stacks on disjoint sky regions (the catalogue is in RING
    # order, so contiguous blocks are latitude bands): var(mean) = Σ(S_j − S̄)²/(K(K − 1))
    subsets = [stack(sky, sad[i * len(sad) // k:(i + 1) * len(sad) // k], size=10 * DEG, npix=20)
               for i in range(k)]
    x = subsets[0].x
    ms = np.arange(-4, 5)
    nring = 10
    images = {"T": [s["T"] for s in subsets], "P": [s["Qr"] + 1j * s["Ur"] for s in subsets],
              "U": [s["U"] for s in subsets], "Q": [s["Q"] for s in subsets]}
    allowed = {"T": (-2, 2), "P": (-2, 2), "U": (-4, 4), "Q": (-4, 0, 4)}
    forbidden = {"T": (-4, 0, 4), "P": (-4, 0, 4), "U": (-2, 0, 2), "Q": (-2, 2)}
    for name, imgs in images.items():
        imgs = np.array(imgs)
        mean = imgs.mean(axis=0)
        c, count = ring_moments(mean, x, ms, nring)
        power = np.sum(np.abs(c) ** 2 * count, axis=1)  # ~ ∫ |f_m(r)|² r dr
        noise = sum(np.sum(np.abs(ring_moments(im - mean, x, ms, nring)[0]) ** 2 * count, axis=1)
                    for im in imgs) / (k * (k - 1))
        ratio = dict(zip(ms.tolist(), power / noise))
        # An empty mode's power over its noise estimate is ~F(d, 7d) with d ~ 10 annuli
        # (fewer if neighbouring annuli correlate): P(> 6) ~ 1e-6 at d = 10, 2e-4 at d = 5.
        # Measured: <= 0.9. Allowed modes are measured at 250-3000 times their noise.
        for m in forbidden[name]:
            assert ratio[m] < 6, f"{name}: m = {m} power is {ratio[m]:.3g} × its noise"
        for m in allowed[name]:
            assert ratio[m] > 100, f"{name}: m = {m} power is only {ratio[m]:.3g} × its noise"
        if name == "T":
            # orientation: the quadrupole is cos 2ψ (Re c₂ > 0: T rises along the λ₊ axis x),
            # its sin 2ψ part (Im c₂) is noise
            j2 = list(ms).index(2)
            c2 = c[j2]
            n2 = np.array([ring_moments(im - mean, x, ms, nring)[0][j2] for im in imgs])
            assert c2[1].real > 0 and c2[1].real > 20 * np.abs(c2[1:].imag).max()
            noise_im = np.sum(n2.imag ** 2 * count, axis=1).sum() / (k * (k - 1))
            assert np.sum(c2.imag ** 2 * count) < 6 * noise_im


# -- 5. poles and the φ = 0 / 2π seam --------------------------------------------------------------
RES = hp.nside2resol(NSIDE)
SPECIAL_POINTS = {  # (θ, φ): the poles, within a pixel of them, and on / across the seam
    "north pole": (0.0, 1.0), "south pole": (math.pi, 2.0),
    "0.4 px from N": (0.4 * RES, 4.0), "0.8 px from S": (math.pi - 0.8 * RES, 0.3),
    "pole in patch": (3 * DEG, 5.5),
    "phi = 0": (1.2, 0.0), "phi = 1e-9": (0.7, 1e-9), "phi = 2pi - 1e-9": (2.2, 2 * math.pi - 1e-9),
    "phi = -0.3 px": (1.6, -0.3 * RES), "phi = 2pi - 0.3 px": (1.6, 2 * math.pi - 0.3 * RES),
}


@pytest.mark.parametrize("npix", [12, 9])
@pytest.mark.parametrize("orientation", ["hessian", "natural"])
def test_poles_and_seam(sky, orientation, npix):
    """Each special point alone, both samplers, against the brute force. npix = 9 puts a
    sample (exact) at the patch centre, the pole itself for the polar points."""
    size = 10 * DEG
    scale = field_rms(sky)
    for name, (th, ph) in SPECIAL_POINTS.items():
        pts = make_points([th], [ph], [0.9])
        angles = pts.angle if orientation == "hessian" else np.zeros(1)
        kw = dict(size=size, npix=npix, orientation=orientation, fields=FIELDS)
        # Tolerances as in the brute-force tests above (one point: ducc0's epsilon
        # 1e-10 is not averaged down, still 100× below 1e-8).
        ref, ref_hits = brute_exact(sky, pts, angles, size, npix)
        got = stack(sky, pts, method="exact", **kw)
        np.testing.assert_array_equal(got.hits, ref_hits)
        assert_stack_close(got, ref, scale, 1e-8, what=f"exact at {name}, {orientation}, npix {npix}")
        ref, ref_hits, n_in, n_edge = brute_pixel(sky, pts, angles, size, npix)
        got = stack(sky, pts, **kw)
        assert got.hits.sum() == n_in.sum() > 0  # no point on a pixel centre here
        if orientation == "hessian":
            assert n_edge == 0
            np.testing.assert_array_equal(got.hits, ref_hits, err_msg=name)
        assert_pixel_match(got, ref, ref_hits, n_edge, scale, f"pixel at {name}, {orientation}, npix {npix}")


def test_seam_longitude_is_periodic(sky):
    """φ and φ + 2π, and φ < 0, are the same point for both samplers (to rounding)."""
    a = make_points([1.1, 0.4], [0.002, 2 * math.pi - 0.002], [0.3, -0.8])
    b = make_points([1.1, 0.4], [0.002 + 2 * math.pi, -0.002], [0.3, -0.8])
    for method in ("pixel", "exact"):
        sa = stack(sky, a, size=6 * DEG, npix=12, method=method)
        sb = stack(sky, b, size=6 * DEG, npix=12, method=method)
        np.testing.assert_array_equal(sa.hits, sb.hits)
        # φ ± 2π changes cos, sin φ by ~1e-15, which can only move values by rounding
        assert_stack_close(sa, sb, field_rms(sky), 1e-10, what=f"{method} φ vs φ + 2π")


# -- 6. pixel vs exact sampler on a simulation ------------------------------------------------------
def test_pixel_and_exact_samplers_agree(sim256):
    """3000 random saddles, 10° patch, 20 bins (30', ~5 Nside-256 pixels per bin). The pixel
    sampler averages the pixel centres in a bin, the exact one 2² sub-bin centres: two
    samplings of the same bin average whose difference is a sub-bin sampling error that is
    a fraction of the point-to-point scatter. Measured: rms(pixel − exact) = 0.27 µK for T
    against a split-half noise of 1.2 µK (ratio 0.24; 0.18-0.29 for Q, U, Qr, Ur); with 4²
    sub-bins the ratio is 0.20. A half-bin shift of the pixel binning or a spin-2 error
    makes the ratio > 1."""
    sky, sad = sim256
    sel = sad[np.random.default_rng(0).permutation(len(sad))[:3000]]
    kw = dict(size=10 * DEG, npix=20, fields=FIELDS)
    exact = stack(sky, sel, method="exact", oversample=2, **kw)
    pixel = stack(sky, sel, **kw)
    half_a, half_b = stack(sky, sel[:1500], **kw), stack(sky, sel[1500:], **kw)
    for f in FIELDS:
        diff = np.sqrt(np.mean((pixel[f] - exact[f]) ** 2))
        noise = np.sqrt(np.mean(((half_a[f] - half_b[f]) / 2) ** 2))  # noise of the 3000-point mean
        assert diff < 0.5 * noise, f"{f}: rms(pixel − exact) = {diff:.3g} µK, split-half noise {noise:.3g} µK"
        # and the stack is a detection, so the comparison is not of two noise maps
        assert np.sqrt(np.mean(exact[f] ** 2)) > 2 * noise


# -- 7. masks and hits ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def masked_case(sky):
    """A mask with a 12°-radius hole and 10% random holes; 30 random points, one at the
    centre of the big hole (its 8° patch, 5.7° half-diagonal, is fully masked) and two on
    the hole's rim (partly masked)."""
    rng = np.random.default_rng(11)
    usable = rng.uniform(size=sky.npix) > 0.1
    hole = basis(1.0, 2.0)[0]
    usable[hp.query_disc(NSIDE, hole, 12 * DEG)] = False
    n = 30
    theta = np.r_[np.arccos(rng.uniform(-1, 1, n)), 1.0, 1.0 - 12 * DEG, 1.0 + 11 * DEG]
    phi = np.r_[rng.uniform(0, 2 * np.pi, n), 2.0, 2.0, 2.0]
    pts = make_points(theta, phi, rng.uniform(-1.5, 1.5, n + 3))
    return usable, pts


def test_mask_pixel_sampler(sky, masked_case):
    usable, pts = masked_case
    size, npix = 8 * DEG, 16
    ref, ref_hits, n_in, n_edge = brute_pixel(sky, pts, pts.angle, size, npix, usable=usable)
    assert n_edge == 0
    # NaN in the masked pixels: a masked pixel that were read would poison its bin
    nan_sky = ss.Sky(maps=np.where(usable, sky.maps, np.nan), fwhm=sky.fwhm, alm=sky.alm)
    for got in (stack(sky, pts, size=size, npix=npix, mask=usable),
                stack(sky.with_mask(usable), pts, size=size, npix=npix),
                stack(nan_sky, pts, size=size, npix=npix, mask=usable.astype(float)),
                stack(sky.with_mask(usable | (np.arange(sky.npix) % 2 == 0)), pts, size=size, npix=npix,
                      mask=usable | (np.arange(sky.npix) % 2 == 1))):  # sky mask & mask argument
        assert got.meta["masked"] and got.n_points == len(pts) and got.meta["n_dropped"] == 0
        np.testing.assert_array_equal(got.hits, ref_hits)  # masked pixels are not hits
        assert_stack_close(got, ref, field_rms(sky), 1e-11, what="masked pixel stack")
    full = stack(sky, pts, size=size, npix=npix)
    assert got.hits.sum() < full.hits.sum() == n_in.sum()  # unmasked: every pixel centre inside
    with pytest.raises(InputError, match="NaN"):
        stack(nan_sky, pts, size=size, npix=npix)

    # coverage = usable pixels / pixels in the patch, brute force; the hole's centre has 0
    coverage = np.array(list(_coverage(sky, pts, size, npix, usable)))
    assert coverage[30] == 0 and 0.2 < coverage[31] < 0.8 and 0.2 < coverage[32] < 0.8
    for min_cov in (0.5, 0.85):
        keep = coverage >= min_cov
        got = stack(sky, pts, size=size, npix=npix, mask=usable, min_patch_usable=min_cov)
        assert got.meta["min_patch_usable"] == min_cov
        assert got.n_points == keep.sum() and got.meta["n_dropped"] == (~keep).sum() >= 1
        kept = make_points(pts.theta[keep], pts.phi[keep], pts.angle[keep])
        ref_k, hits_k, _, _ = brute_pixel(sky, kept, kept.angle, size, npix, usable=usable)
        np.testing.assert_array_equal(got.hits, hits_k)
        assert_stack_close(got, ref_k, field_rms(sky), 1e-11, what=f"min_patch_usable={min_cov}")


def test_min_patch_usable_on_an_unmasked_sky(sky, masked_case):
    """Without a mask every pixel is usable, so the coverage rule only drops patches that hold no
    pixel centre; the stack skips its coverage pass there and must give the same result."""
    import healpy as hp

    _, pts = masked_case
    size, npix = 8 * DEG, 16
    plain = stack(sky, pts, size=size, npix=npix)
    got = stack(sky, pts, size=size, npix=npix, min_patch_usable=0.9)
    assert got.n_points == plain.n_points == len(pts) and got.meta["n_dropped"] == 0
    np.testing.assert_array_equal(got.hits, plain.hits)
    for f in plain.fields:
        np.testing.assert_array_equal(got[f], plain[f])
    # the smallest patch (0.1 deg, a fifth of this sky's pixel), half a pixel from the nearest
    # centres, holds none: dropped by the rule (as a masked sky's coverage pass would), counted
    # without it; its partner, on a pixel centre, holds that one
    res = hp.nside2resol(sky.nside)
    th, ph = hp.pix2ang(sky.nside, 1000)
    empty_patch = make_points([th, th + 0.5 * res], [ph, ph], [0.0, 0.0])
    tiny = np.radians(0.1)
    assert tiny < 0.25 * res
    got = stack(sky, empty_patch, size=tiny, npix=8, min_patch_usable=0.5)
    assert got.n_points == 1 and got.meta["n_dropped"] == 1
    assert stack(sky, empty_patch, size=tiny, npix=8).n_points == 2


def _coverage(sky, pts, size, npix, usable):
    for th, ph, a in zip(pts.theta, pts.phi, pts.angle):
        g = pixel_patch_coords(sky.nside, th, ph, a, size, npix)
        yield usable[g["pix"][g["inside"]]].mean()


def test_mask_exact_sampler(sky, masked_case):
    usable, pts = masked_case
    size, npix = 8 * DEG, 8
    # a sample is usable when the pixel holding it is (healpy's ang2pix in the reference)
    ref, ref_hits = brute_exact(sky, pts, pts.angle, size, npix, oversample=2, usable=usable)
    got = stack(sky, pts, size=size, npix=npix, method="exact", oversample=2, mask=usable)
    np.testing.assert_array_equal(got.hits, ref_hits)
    assert_stack_close(got, ref, field_rms(sky), 1e-8, what="masked exact stack")
    # the fully masked patch has coverage 0: dropped by any min_patch_usable > 0
    got = stack(sky, pts, size=size, npix=npix, method="exact", oversample=2, mask=usable, min_patch_usable=0.01)
    assert got.meta["n_dropped"] >= 1 and got.n_points == len(pts) - got.meta["n_dropped"]
    # all points dropped: a warning and an empty stack, not an error
    hole = make_points([1.0], [2.0], [0.0])
    for method in ("pixel", "exact"):
        with pytest.warns(RuntimeWarning, match="min_patch_usable"):
            empty = stack(sky, hole, size=size, npix=npix, method=method, mask=usable, min_patch_usable=0.5)
        assert empty.n_points == 0 and empty.meta["n_dropped"] == 1 and not empty.hits.any()


# -- 8. bad input ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def t_only_sky(sky):
    """Temperature only: Q = U = 0 and no polarisation alm."""
    alm = sky.alm.copy()
    alm[1:] = 0
    maps = sky.maps.copy()
    maps[1:] = 0
    return ss.Sky(maps=maps, fwhm=sky.fwhm, alm=alm)


BAD_INPUT = {
    "catalogue from another nside": (lambda s, p, t: stack(s, dataclasses.replace(p, meta=p.meta | {"nside": 64})),
                                     "nside"),
    "catalogue from another sky": (lambda s, p, t: stack(t, p, fields=("T",)), "another sky"),
    "size > 20 deg": (lambda s, p, t: stack(s, p, size=20.5 * DEG), "size"),
    "size < 0.1 deg": (lambda s, p, t: stack(s, p, size=0.09 * DEG), "size"),
    "size in degrees": (lambda s, p, t: stack(s, p, size=4.0), "size"),
    "npix < 8": (lambda s, p, t: stack(s, p, npix=7), "npix"),
    "npix not an integer": (lambda s, p, t: stack(s, p, npix=10.5), "npix"),
    "unknown field": (lambda s, p, t: stack(s, p, fields=("T", "P")), "field"),
    "no fields": (lambda s, p, t: stack(s, p, fields=()), "fields"),
    "duplicate field": (lambda s, p, t: stack(s, p, fields=("T", "T")), "duplicates"),
    "Q on a T-only sky": (lambda s, p, t: stack(t, _strip(p), fields=("T", "Q")), "polarisation"),
    "E on a T-only sky": (lambda s, p, t: stack(t, _strip(p), fields=("E",)), "polarisation"),
    "mask of wrong size": (lambda s, p, t: stack(s, p, mask=np.ones(12 * 64**2, bool)), "mask"),
    "oriented with orientation": (lambda s, p, t: stack(s, p, oriented=False, orientation="random"),
                                  "orientation=.*oriented="),
    "oriented with the same orientation": (lambda s, p, t: stack(s, p, oriented=True, orientation="hessian"),
                                           "orientation=.*oriented="),
    "unknown orientation": (lambda s, p, t: stack(s, p, orientation="north"), "orientation"),
    "the old name none": (lambda s, p, t: stack(s, p, orientation="none"), "orientation"),
    "exact without alm": (lambda s, p, t: stack(dataclasses.replace(s, alm=None), p, method="exact"), "alm"),
    "unknown method": (lambda s, p, t: stack(s, p, method="nearest"), "method"),
    "oversample 0": (lambda s, p, t: stack(s, p, method="exact", oversample=0), "oversample"),
    "radial_sign 0": (lambda s, p, t: stack(s, p, radial_sign=0), "radial_sign"),
    "min_patch_usable > 1": (lambda s, p, t: stack(s, p, min_patch_usable=1.5), "min_patch_usable"),
    "min_coverage with min_patch_usable": (lambda s, p, t: stack(s, p, min_coverage=0.5, min_patch_usable=0.5),
                                           "min_patch_usable=.*min_coverage="),
    "maps instead of a Sky": (lambda s, p, t: stack(s.maps, p), "Sky"),
    "array instead of points": (lambda s, p, t: stack(s, p.theta), "CriticalPoints"),
}


def _strip(points):
    return dataclasses.replace(points, meta={})


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_raises_input_error(sky, saddles, t_only_sky, case):
    call, match = BAD_INPUT[case]
    with pytest.raises(InputError, match=match) as info:
        call(sky, saddles[:5], t_only_sky)
    assert isinstance(info.value, ValueError)


def test_temperature_only_sky_stacks_t(t_only_sky, saddles):
    got = stack(t_only_sky, _strip(saddles[:5]), fields=("T",))
    assert got.fields == ("T",) and got.n_points == 5


@pytest.mark.parametrize("method", ["pixel", "exact"])
def test_empty_selection_warns_and_returns_zeros(sky, saddles, method):
    with pytest.warns(RuntimeWarning, match="empty"):
        got = stack(sky, saddles[:0], size=5 * DEG, npix=10, method=method)
    assert got.n_points == 0 and got.meta["n_dropped"] == 0
    assert got.fields == FIELDS and got.hits.shape == (10, 10) and not got.hits.any()
    assert all(not got[f].any() for f in FIELDS)


# -- 9. the Stack object: I/O, indexing, grid, random orientations ---------------------------------
def test_save_load_round_trip(sky, saddles, tmp_path):
    st = stack(sky, saddles[:20], size=6 * DEG, npix=12, fields=FIELDS + ("E", "B"), min_patch_usable=0.5)
    path = tmp_path / "stack.fits"
    st.save(path)
    back = Stack.load(path)
    assert back.fields == st.fields and back.n_points == st.n_points == 20
    for f in st.fields:
        np.testing.assert_array_equal(back[f], st[f])  # float64 in FITS: bit-exact
    np.testing.assert_array_equal(back.hits, st.hits)
    np.testing.assert_array_equal(back.x, st.x)
    np.testing.assert_array_equal(back.y, st.y)
    assert back.meta == st.meta
    assert back.size == pytest.approx(6 * DEG, rel=1e-15)
    with pytest.raises(InputError, match="exists"):
        st.save(path, overwrite=False)
    with pytest.raises(InputError):
        Stack.load(tmp_path / "missing.fits")


def test_stack_indexing_and_grid(sky, saddles):
    st = stack(sky, saddles[:10], size=5 * DEG, npix=10, fields=("T", "Qr"))
    assert st["T"] is st.images["T"] and "Qr" in st and "U" not in st
    with pytest.raises(KeyError, match="U"):
        st["U"]
    # bin centres: symmetric about 0, spacing size/npix, inside ±size/2
    for c in (st.x, st.y):
        np.testing.assert_allclose(c, -c[::-1], atol=1e-15)
        np.testing.assert_allclose(np.diff(c), 0.5 * DEG, rtol=1e-12)
        assert c[0] == pytest.approx(-2.25 * DEG) and c[-1] == pytest.approx(2.25 * DEG)
    np.testing.assert_allclose(st.radius(), np.hypot(st.x[None, :], st.y[:, None]))
    assert st.azimuth()[5, 9] == pytest.approx(np.arctan2(st.y[5], st.x[9]))
    assert st.meta["kind"] == "saddle" and st.meta["orientation"] == "hessian"


def test_orientations(sky, saddles):
    """orientation="hessian" (the default) uses the points' angles, "natural" the (e_θ, e_φ)
    frame; the deprecated oriented=True/False means the same, with a DeprecationWarning."""
    pts = saddles[:30]
    kw = dict(size=6 * DEG, npix=12)
    for orientation, angles in (("hessian", pts.angle), ("natural", np.zeros(len(pts)))):
        given = {} if orientation == "hessian" else dict(orientation=orientation)
        got = stack(sky, pts, **given, **kw)
        assert got.meta["orientation"] == orientation
        assert got.meta["oriented"] == (orientation == "hessian")  # read by plots and pipeline
        ref, ref_hits, _, n_edge = brute_pixel(sky, pts, angles, 6 * DEG, 12)
        assert_pixel_match(got, ref, ref_hits, n_edge, field_rms(sky), f"orientation={orientation}")
        with pytest.deprecated_call(match="orientation="):
            old = stack(sky, pts, oriented=orientation == "hessian", **kw)
        assert old.meta["orientation"] == orientation
        assert_pixel_match(old, ref, ref_hits, n_edge, field_rms(sky), f"oriented={orientation == 'hessian'}")


@pytest.mark.parametrize("method", ["pixel", "exact"])
def test_progress_bar(sky, saddles, capsys, method):
    """progress=True draws a tqdm bar (on stderr) and the stack is unchanged in kind: the
    brute force still matches (tolerances of the brute-force tests above)."""
    pts = saddles[:30]
    got = stack(sky, pts, size=6 * DEG, npix=12, method=method, progress=True)
    assert "stack" in capsys.readouterr().err
    if method == "pixel":
        ref, ref_hits, _, n_edge = brute_pixel(sky, pts, pts.angle, 6 * DEG, 12)
        assert_pixel_match(got, ref, ref_hits, n_edge, field_rms(sky), "pixel, progress bar")
    else:
        ref, ref_hits = brute_exact(sky, pts, pts.angle, 6 * DEG, 12)
        np.testing.assert_array_equal(got.hits, ref_hits)
        assert_stack_close(got, ref, field_rms(sky), 1e-8, what="exact, progress bar")


def test_min_coverage_is_a_deprecated_alias(sky, masked_case):
    usable, pts = masked_case
    with pytest.deprecated_call(match="min_patch_usable="):
        got = stack(sky, pts, size=8 * DEG, npix=16, mask=usable, min_coverage=0.85)
    assert got.meta["min_patch_usable"] == 0.85 and got.meta["n_dropped"] >= 1


def test_random_orientation(sky, saddles):
    pts = saddles[:30]
    kw = dict(size=6 * DEG, npix=12, orientation="random")
    a = stack(sky, pts, rng=5, **kw)
    b = stack(sky, pts, rng=np.random.default_rng(5), **kw)
    c = stack(sky, pts, rng=6, **kw)
    for f in FIELDS:
        np.testing.assert_array_equal(a[f], b[f])  # same seed, same angles, same stack
    assert not np.allclose(a["T"], c["T"])
    assert a.meta["orientation"] == "random" and not a.meta["oriented"]
    # the documented draw: uniform angles in [0, 2π) from default_rng(rng), one per point
    angles = np.random.default_rng(5).uniform(0, 2 * np.pi, len(pts))
    ref, ref_hits, _, n_edge = brute_pixel(sky, pts, angles, 6 * DEG, 12)
    assert_pixel_match(a, ref, ref_hits, n_edge, field_rms(sky), "random orientation")


# -- 10. E and B fields -----------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["pixel", "exact"])
def test_e_and_b_fields_match_brute_force_of_their_maps(sky, saddles, method):
    """Stacking "E" ("B") is the brute-force stack of the scalar map synthesised from the E (B)
    coefficients (put in the T slot of a sky, which the brute force reads as T)."""
    pts = saddles[:40]
    size, npix = 6 * DEG, 12
    got = stack(sky, pts, size=size, npix=npix, method=method, fields=("E", "B", "T"))
    for name, row in (("E", 1), ("B", 2)):
        alm = np.zeros_like(sky.alm)
        alm[0] = sky.alm[row]
        as_t = ss.Sky(maps=synthesize(alm, NSIDE), fwhm=sky.fwhm, alm=alm)
        scale = {"T": as_t.T.std()}  # the scalar map's own rms (lensing B is ~100× below E)
        mine = {"T": got[name]}
        if method == "exact":
            ref, ref_hits = brute_exact(as_t, pts, pts.angle, size, npix, fields=("T",))
            np.testing.assert_array_equal(got.hits, ref_hits)
            # as in test_exact_sampler_matches_brute_force: ducc0's epsilon 1e-10 against 1e-12
            assert_stack_close(mine, ref, scale, 1e-8, fields=("T",), what=f"exact {name}")
        else:
            ref, ref_hits, _, n_edge = brute_pixel(as_t, pts, pts.angle, size, npix, fields=("T",))
            assert n_edge == 0  # generic Hessian angles
            np.testing.assert_array_equal(got.hits, ref_hits)
            # the same pixels of a map synthesised the same way: rounding only (see assert_pixel_match)
            assert_stack_close(mine, ref, scale, 1e-11, fields=("T",), what=f"pixel {name}")
        assert np.abs(got[name]).max() > 0.05 * scale["T"]
    assert np.abs(got["E"] - got["T"]).max() > 0.05 * field_rms(sky)["T"]  # E is not T


def test_e_maps_made_once_give_the_same_stacks(sky, saddles):
    """The main job synthesises the E map once (stacking.eb_maps) and passes it to each of its
    stacks as ``_eb``: every sum must be the one the stack makes for itself, bit for bit (same
    synthesis, same kernel). A map of another sky's size is refused, not stacked."""
    from saddlestack.stacking import eb_maps

    pts = saddles[:40]
    fields = ("E", "Q", "U", "Qr", "Ur")
    own = stack(sky, pts, size=6 * DEG, npix=12, fields=fields)
    given = stack(sky, pts, size=6 * DEG, npix=12, fields=fields, _eb=eb_maps(sky, fields))
    for f in fields:
        np.testing.assert_array_equal(given[f], own[f])
    np.testing.assert_array_equal(given.hits, own.hits)
    # the given map is the one stacked (not recomputed): twice the map, twice the E stack
    # (a power of 2: exact in floating point)
    doubled = stack(sky, pts, size=6 * DEG, npix=12, fields=fields, _eb=2 * eb_maps(sky, fields))
    np.testing.assert_array_equal(doubled["E"], 2 * own["E"])
    np.testing.assert_array_equal(doubled["Q"], own["Q"])
    with pytest.raises(InputError, match="shape"):
        stack(sky, pts, size=6 * DEG, npix=12, fields=fields, _eb=np.zeros((2, 12)))


def test_e_without_alm_uses_map_analysis(sky, saddles):
    """A sky without alm gets E, B by analysing Q, U (sims.analyse, to 2.5 Nside = 320). This sky
    has power to ℓ = 383, which that analysis cannot hold: its E map is off by 8.7% of its rms
    (up to 40% in single pixels). The stack averages that down (measured: max 3.0% of the E rms,
    the same with ducc0's LSMR before); 5% catches a wrong sign, B for E, or a missing beam."""
    pts = saddles[:40]
    kw = dict(size=6 * DEG, npix=12, fields=("E",))
    with_alm = stack(sky, pts, **kw)
    without = stack(dataclasses.replace(sky, alm=None), pts, **kw)
    assert np.abs(without["E"] - with_alm["E"]).max() < 5e-2 * field_rms(sky)["E"]
    assert np.abs(with_alm["E"]).max() > 0.2 * field_rms(sky)["E"]


def awkward_points(n=300, seed=11):
    """Random points plus the cases a ring walk can get wrong: on and within a pixel of the
    poles (a 20° patch holds whole rings there), on and beside the φ = 0 / 2π seam, and
    orientations along and between the axes (the slabs |n·x̂|, |n·ŷ| <= half that cut each
    ring's run are then parallel or diagonal to the rings)."""
    rng = np.random.default_rng(seed)
    theta = np.arccos(rng.uniform(-1, 1, n))
    theta[:6] = [0.0, 1e-3, 0.02, np.pi, np.pi - 2e-3, np.pi - 0.05]
    phi = rng.uniform(0, 2 * np.pi, n)
    phi[6:12] = [0.0, 1e-9, 2 * np.pi - 1e-9, 0.5 * np.pi + 1e-3, np.pi - 1e-3, 1.5 * np.pi + 2e-3]
    angle = rng.uniform(-np.pi, np.pi, n)
    angle[:4] = angle[12:16] = [0.0, 0.25 * np.pi, 0.5 * np.pi, -0.25 * np.pi]
    return make_points(theta, phi, angle)


@pytest.mark.parametrize("size_deg", [1.0, 4.0, 20.0])
def test_pixel_sampler_brute_force_sizes_poles_seam(sky, size_deg):
    """Pixel sampler against the brute force at the smallest, default and largest patch
    sizes, on the poles, the seam and axis-aligned orientations (:func:`awkward_points`):
    the same pixels in the same bins, and the same means to rounding (1e-11, see
    :func:`assert_pixel_match`). A ring run cut too short loses pixels (hits differ); one
    cut in the wrong place loses or misplaces them."""
    pts = awkward_points()
    size, npix = size_deg * DEG, 40
    ref, ref_hits, n_in, n_edge = brute_pixel(sky, pts, pts.angle, size, npix)
    got = stack(sky, pts, size=size, npix=npix)
    assert n_in.min() > 0 and n_edge == 0
    assert got.hits.sum() == n_in.sum()
    np.testing.assert_array_equal(got.hits, ref_hits)
    assert_stack_close(got, ref, field_rms(sky), 1e-11, what=f"pixel vs brute force, {size_deg} deg")


@pytest.mark.parametrize("fields", [FIELDS, ("Qr", "Ur"), ("Ur", "T", "Qr")])
@pytest.mark.parametrize("sign", [1, -1])
def test_radial_stokes_of_both_samplers_follow_the_convention(sky, sign, fields):
    """Q_r, U_r of both samplers equal :func:`conventions.radial_stokes` applied by the brute
    force to its own patch-frame Q, U at each sample's ψ, for both signs and for the three
    paths of the pixel kernel (the default fields, Qr and Ur alone, any other set). The kernel and the exact
    sampler compile or call :func:`conventions.radial_rotation` itself, not a copy."""
    from saddlestack import _stack_kernels

    assert _stack_kernels._radial_rotation.py_func is conventions.radial_rotation
    pts = awkward_points(60, seed=4)
    size, npix = 6 * DEG, 13
    ref, ref_hits, _, n_edge = brute_pixel(sky, pts, pts.angle, size, npix, sign=sign, fields=fields)
    got = stack(sky, pts, size=size, npix=npix, radial_sign=sign, fields=fields)
    assert n_edge == 0 and got.meta["radial_sign"] == sign
    np.testing.assert_array_equal(got.hits, ref_hits)
    assert_stack_close(got, ref, field_rms(sky), 1e-11, fields=fields, what=f"pixel, sign {sign}")
    ref, ref_hits = brute_exact(sky, pts, pts.angle, size, npix, sign=sign, fields=fields)
    got = stack(sky, pts, size=size, npix=npix, radial_sign=sign, fields=fields, method="exact")
    np.testing.assert_array_equal(got.hits, ref_hits)
    # as in test_exact_sampler_matches_brute_force: ducc0's epsilon 1e-10 against 1e-12
    assert_stack_close(got, ref, field_rms(sky), 1e-8, fields=fields, what=f"exact, sign {sign}")


def test_module_and_function_names():
    """saddlestack.stacking is the module, ss.stack its function (no name shadows a module)."""
    import importlib
    import types

    module = importlib.import_module("saddlestack.stacking")
    assert isinstance(module, types.ModuleType) and module.stack is ss.stack and module.Stack is ss.Stack
    assert callable(ss.stack) and not isinstance(ss.stack, types.ModuleType)


@pytest.mark.parametrize("size_deg", [0.5, 4.0, 4.5, 6.0, 10.0, 20.0])
def test_radial_polynomial_is_asin_ratio_at_every_size(size_deg):
    """One polynomial length for every patch size (one kernel compilation): its value against
    numpy's arcsin(s)/s over the patch's whole range of s² = sin²ϖ. Up to 4° it is the Taylor
    series (7 terms to 1e-17: agreement to rounding, 2 ulp); beyond, the degree-6 Chebyshev
    interpolant, measured within 6e-15 at 20° and 7e-16 at 6-10°: the bounds below leave a
    factor 1.7-2.3 for the rounding of the reference itself."""
    from saddlestack._stack_kernels import RATIO_TERMS, asin_ratio_coefficients

    s2_max = math.sin(math.sqrt(0.5) * math.radians(size_deg)) ** 2
    coef = asin_ratio_coefficients(s2_max)
    assert isinstance(coef, tuple) and len(coef) == RATIO_TERMS
    u = np.linspace(0.0, s2_max, 20001)[1:]
    horner = np.zeros_like(u)
    for c in coef:  # the kernel's evaluation order
        horner = horner * u + c
    s = np.sqrt(u)
    rel = np.max(np.abs(horner / (np.arcsin(s) / s) - 1.0))
    assert rel < (5e-16 if size_deg <= 4.0 else 1.2e-15 if size_deg <= 10.0 else 1e-14), rel



def test_ring_run_arccos_is_within_its_stated_bound():
    """The ring runs bound their Δφ ranges with a polynomial arccos widened by ACOS_ERR: the
    runs stay supersets of the patch's pixels only if the polynomial is within ACOS_ERR of
    arccos everywhere on [−1, 1]. Against numpy's arccos on 2·10⁵ points, the ends, both
    sides of 0 and the neighbourhoods of ±1 (where √(1 − |x|) is steepest); measured 2.2e-8,
    the bound 5e-8 (the brute-force tests above would also miss any pixel left out)."""
    from saddlestack._stack_kernels import ACOS_ERR, _acos_approx

    x = np.concatenate([np.linspace(-1.0, 1.0, 200001), [-0.0, 0.0, 5e-324, -5e-324],
                        1.0 - np.logspace(-16, -1, 300), -1.0 + np.logspace(-16, -1, 300)])
    approx = np.array([_acos_approx(v) for v in x])
    err = np.max(np.abs(approx - np.arccos(x)))
    assert err < ACOS_ERR, err
    assert err > 1e-9  # it is an approximation: the widening is needed, and it is what is tested
    assert _acos_approx(1.0) == 0.0 and abs(_acos_approx(-1.0) - math.pi) < ACOS_ERR


def test_projection_padding_stays_inside_its_arrays():
    """The projection passes run to a multiple of RUN_PAD pixels: the trigonometric tables carry
    RUN_PAD entries past their last row, and a run whose padding would pass the end of a map row
    keeps its own length (the last rings at the south pole). Reads past an array's end would not
    change a sum (the extra outputs are never read), so this pins the rule itself."""
    from saddlestack._stack_kernels import RUN_PAD, _padded, ring_layout

    layout = ring_layout(16)
    ntab = int(np.unique(layout.nphi).sum())
    assert layout.cos.size == layout.sin.size == ntab + RUN_PAD
    assert np.all(np.isfinite(layout.cos)) and np.all(np.isfinite(layout.sin))  # (the padding: cos, sin of 0)
    # every ring's table row, padded, stays inside the tables
    assert np.all(layout.trig + layout.nphi + RUN_PAD - 1 <= layout.cos.size)
    npix = 12 * 16**2
    assert _padded(45, 0, npix) == 48 and _padded(48, 0, npix) == 48 and _padded(1, 0, npix) == RUN_PAD
    assert _padded(4, npix - 4, npix) == 4          # the last ring: 4 pixels, no room for padding
    assert _padded(3, npix - RUN_PAD, npix) == RUN_PAD  # padding that ends exactly at the row's end
    assert _padded(3, npix - RUN_PAD + 1, npix) == 3

@pytest.mark.parametrize("fields", [FIELDS, ("Qr", "Ur"), ("Ur", "T", "Qr")])
def test_weighted_and_plain_pair_equals_two_stacks(sky, saddles, fields):
    """One pass for the weighted and the plain stack (the kernel's third weighting mode, on
    each of its three accumulation paths) gives both exactly as two separate calls do: the
    same sums in the same order, so equality is bit for bit (the third field set takes the
    general path). Random orientations from equal rng states are the same angles."""
    from saddlestack.stacking import stack_weighted_and_plain

    pts = saddles
    w = np.random.default_rng(5).uniform(0.1, 3.0, len(pts))
    kw = {"size": 6 * DEG, "npix": 24, "fields": fields}
    for orientation in ("hessian", "random"):
        pair = stack_weighted_and_plain(sky, pts, w, orientation=orientation, rng=3, **kw)
        weighted = ss.stack(sky, pts, weights=w, orientation=orientation, rng=3, **kw)
        plain = ss.stack(sky, pts, orientation=orientation, rng=3, **kw)
        for got, ref in zip(pair, (weighted, plain)):
            np.testing.assert_array_equal(got.hits, ref.hits)
            for f in fields:
                np.testing.assert_array_equal(got[f], ref[f])
            assert got.n_points == ref.n_points and got.meta == ref.meta
    with pytest.raises(InputError, match="pixel sampler"):
        stack_weighted_and_plain(sky, pts, w, method="exact", **kw)
    with pytest.raises(InputError, match="weights are required"):
        stack_weighted_and_plain(sky, pts, None, **kw)


@pytest.mark.parametrize("case", ["hessian", "random-seed", "random-generator", "masked", "weighted"])
def test_stack_groups_equals_one_stack_per_group(sky, saddles, masked_case, case):
    """stack_groups (one pass, chunks that follow the groups) against one stack() call per group,
    the reference that the jackknife regions used before. The points of a group meet the same
    pixels in the same order either way; only the sums of a group split over several chunks
    could be added in another order, so the images agree to 1e-12 of the field rms (rounding of
    sums of ~10³ terms is ~1e-14 relative) and the hits exactly."""
    from saddlestack.stacking import stack_groups

    usable, masked_pts = masked_case
    pts = masked_pts if case == "masked" else saddles
    labels = np.array([3, 7, 40, 41])[np.random.default_rng(2).integers(0, 4, len(pts))]
    kw = {"size": 6 * DEG, "npix": 24, "orientation": "random" if case.startswith("random") else "hessian"}
    if case == "masked":
        kw.update(mask=usable, min_patch_usable=0.85)
    if case == "weighted":
        kw["weights"] = np.random.default_rng(5).uniform(0.1, 3.0, len(pts))
    for progress in (False, True):
        rng = 11 if case != "random-generator" else np.random.default_rng(11)
        got = stack_groups(sky, pts, labels, rng=rng, progress=progress, **kw)
        assert list(got) == [3, 7, 40, 41]
        ref_rng = np.random.default_rng(11)  # the Generator case: drawn in turn, label order
        for g, st in got.items():
            members = labels == g
            one = dict(kw, weights=kw["weights"][members]) if case == "weighted" else kw
            stream = np.random.default_rng((11, g)) if case == "random-seed" else ref_rng
            ref = stack(sky, pts[members], rng=stream, **one)
            np.testing.assert_array_equal(st.hits, ref.hits)
            assert st.n_points == ref.n_points and st.meta == ref.meta
            for f in ref.fields:
                np.testing.assert_allclose(st[f], ref[f], rtol=0, atol=1e-12 * field_rms(sky)[f],
                                           err_msg=f"{case}, group {g}, {f}")
    if case == "masked":  # the rule dropped points, so the case tested the coverage pass
        assert sum(st.meta["n_dropped"] for st in got.values()) >= 1


def test_stack_groups_bad_input(sky, saddles):
    from saddlestack.stacking import stack_groups

    with pytest.raises(InputError, match="one integer label per point"):
        stack_groups(sky, saddles, np.zeros(len(saddles) - 1, int))
    with pytest.raises(InputError, match="one integer label per point"):
        stack_groups(sky, saddles, np.zeros(len(saddles)))
    assert stack_groups(sky, saddles[:0], np.zeros(0, int)) == {}
