"""Critical points: grid detection against brute force, Morse theory, Kac-Rice statistics."""
import healpy as hp
import numpy as np
import pytest

import saddlestack as ss
from saddlestack import theory
from saddlestack.critical import CriticalPoints, find_critical_points
from saddlestack.hessian import derivatives

# A sky small enough for exhaustive refinement in a few seconds: Nside 128, 40' beam,
# lmax 383 (~24,000 saddles). Its beam spans only ~1.5 pixels, so the grid misses many
# close pairs: a hard case for the refinement.
NSIDE, FWHM, LMAX = 128, np.radians(40 / 60), 383


@pytest.fixture(scope="module")
def sky(scalar_spectra):
    return ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=3, lmax=LMAX)


@pytest.fixture(scope="module")
def derivs(sky):
    return derivatives(sky)


@pytest.fixture(scope="module")
def exact(sky, derivs):
    return find_critical_points(sky, refine="exhaustive", derivs=derivs)


@pytest.fixture(scope="module")
def expected(scalar_spectra):
    return theory.point_counts(scalar_spectra, FWHM, lmax=LMAX)


def brute_minima(values, nside):
    """Pixels strictly below all their neighbours, with healpy's neighbour lists."""
    nb = hp.get_all_neighbours(nside, np.arange(values.size))
    nbv = np.where(nb >= 0, values[np.maximum(nb, 0)], np.inf)
    return np.flatnonzero(np.all(values[None, :] < nbv, axis=0))


def test_grid_method_matches_brute_force(sky, derivs):
    pts = find_critical_points(sky, derivs=derivs)
    np.testing.assert_array_equal(pts.pix, brute_minima(derivs.grad2, NSIDE))
    # Classification by det H and the Laplacian, recomputed from the derivative maps.
    det = derivs.det[pts.pix]
    lap = derivs.laplacian[pts.pix]
    assert np.all((pts.kind == "saddle") == (det < 0))
    assert np.all((pts.kind == "max") == ((det > 0) & (lap < 0)))
    assert np.all((pts.kind == "min") == ((det > 0) & (lap > 0)))
    theta, phi = hp.pix2ang(NSIDE, pts.pix)
    np.testing.assert_array_equal(pts.theta, theta)


@pytest.mark.parametrize("nside", [1, 2, 8, 32])
def test_grid_minima_with_ties_and_nan_match_brute_force(nside):
    """The grid minima on rough data (every pixel a candidate of the ring prefilter, ties,
    NaN, the polar rings of 4 pixels and the rings' wrap-around) against healpy's neighbour
    lists: strictly below every neighbour, NaN never a minimum nor below one."""
    from saddlestack.critical import _grid_minima

    v = np.round(np.random.default_rng(nside).normal(size=12 * nside * nside), 1)
    v[::7] = np.nan
    got = _grid_minima(v, nside)
    np.testing.assert_array_equal(got, brute_minima(v, nside))
    assert got.size > 0 or nside < 8  # (12 or 48 pixels may hold none)


def test_neighbour_method_matches_brute_force(sky, derivs):
    pts = find_critical_points(sky, method="neighbour", derivs=derivs)
    np.testing.assert_array_equal(np.sort(pts.select("max").pix), brute_minima(-derivs.value, NSIDE))
    np.testing.assert_array_equal(np.sort(pts.select("min").pix), brute_minima(derivs.value, NSIDE))
    assert pts.counts()["saddle"] == 0


def test_exhaustive_refinement_satisfies_morse(exact):
    # Morse theory on the sphere: N_max + N_min - N_saddle = 2 for every smooth sky.
    assert exact.euler == 2
    # Every point is a zero of the gradient: |grad f| < 1e-6 of the typical |grad f|
    # (Newton stopped at steps < 1e-9 rad).
    assert np.sqrt(exact.grad2.max()) < 1e-6 * 1e4
    assert exact.converged.all()


def test_counts_and_eigenvalues_match_kac_rice(exact, expected):
    counts = exact.counts()
    # Counts: 5 Poisson sigma, conservative (critical points are sub-Poissonian).
    for kind, n_th in (("saddle", expected.n_saddle), ("max", expected.n_max), ("min", expected.n_min)):
        assert abs(counts[kind] - n_th) < 5 * np.sqrt(n_th), (kind, counts[kind], n_th)
    # Saddle fraction 1/2 (Appendix B), not the naive 1/sqrt(3) = 0.577.
    frac = counts["saddle"] / len(exact)
    assert abs(frac - expected.saddle_fraction) < 5 * np.sqrt(0.25 / len(exact))
    assert abs(frac - expected.saddle_fraction_naive) > 0.05
    # Mean Hessian eigenvalues per kind under the |det H| weighting: 5 standard errors.
    for kind in ("saddle", "max", "min"):
        eig = exact.select(kind).eigenvalues
        mean, err = eig.mean(0), eig.std(0) / np.sqrt(len(eig))
        th = np.array(expected.mean_eigenvalues[kind])
        assert np.all(np.abs(mean - th) < 5 * err), (kind, mean, th, err)


def test_default_refinement(sky, derivs, exact):
    grid = find_critical_points(sky, derivs=derivs)
    fast = find_critical_points(sky, refine=True, derivs=derivs)
    # All refined points are zeros of the gradient.
    assert np.sqrt(fast.grad2.max()) < 1e-2
    # ... and a subset of the exact catalogue (matched within 1e-6 rad).
    from scipy.spatial import cKDTree

    def unit(p):
        return hp.ang2vec(p.theta, p.phi)

    dist, j = cKDTree(unit(exact)).query(unit(fast))
    assert np.all(dist < 1e-6)
    # Complete by Morse's count on this hard sky (1.5 pixels per beam), after the
    # Poincaré-Hopf checks: the first pass alone ends at Euler -96 here.
    assert fast.euler == 2
    assert fast.meta["newton"]["search"][0]["euler"] != 2
    # One-to-one with the exhaustive search for 99.8% of its points (measured 99.83%: the
    # rest are saddle-extremum pairs closer than ~0.3 pixel inside one cell).
    assert np.unique(j).size == len(fast) and len(fast) >= 0.998 * len(exact)
    # ... and no root found twice: the default path merges as it adds roots, not at its end
    from saddlestack import refine

    radius = refine.MERGE_RADIUS * hp.nside2resol(sky.nside)
    assert refine._merge(fast.theta, fast.phi, radius, fast.hessian.T).size == len(fast)
    # Same kinds; Hessians evaluated at the roots themselves by the same evaluator, so they
    # differ only by |dH/ds| times the two searches' position difference (< 2e-9 rad):
    # measured 8e-7 of max |lambda| at worst here, bound 1e-5.
    assert np.array_equal(fast.kind, exact.kind[j])
    err = np.abs(fast.hessian - exact.hessian[j]).max(1) / np.abs(fast.eigenvalues).max(1)
    assert err.max() < 1e-5
    assert fast.meta["n_grid_not_zeros"] > 0
    assert grid.meta["refine"] is False and fast.meta["refine"] is True


def test_newton_by_blocks_is_newton_at_once(sky, derivs, monkeypatch):
    # Newton steps each point from its own derivatives, so iterating the seeds block by
    # block (refine.NEWTON_BLOCK; a single block at this Nside) must give the same catalogue
    # to the last bit: blocks of 1000 (over 20 of them in the first pass) against one block.
    from saddlestack import refine

    monkeypatch.setattr(refine, "NEWTON_BLOCK", 1 << 40)
    whole = find_critical_points(sky, refine=True, derivs=derivs)
    monkeypatch.setattr(refine, "NEWTON_BLOCK", 1000)
    blocks = find_critical_points(sky, refine=True, derivs=derivs)
    assert whole.meta["newton"]["seeds"] > 20 * 1000
    for name in ("theta", "phi", "hessian"):
        np.testing.assert_array_equal(getattr(blocks, name), getattr(whole, name))


def test_winding_counts_match_the_exhaustive_catalogue(sky, exact):
    # Two independent counts of the critical points in each pixel of an Nside-4 grid: the
    # exhaustive Newton search (Euler 2 on this sky) against the winding of the exact ∇f along
    # the pixel's boundary (Poincaré-Hopf). The windings add up to the sphere's Euler
    # characteristic; they agree with the catalogue in every pixel but where a root lies
    # between the curved pixel edge and the polygon's chord (≲ 1e-5 rad at 64 points per side;
    # on this sky one saddle: ang2pix and the polygon put it on opposite sides), which makes a
    # ±1 pair of neighbours, net zero.
    from saddlestack import refine
    from saddlestack.hessian import field_alm
    from saddlestack.torus import TorusEvaluator

    ev = TorusEvaluator(field_alm(sky, field="T"))
    wind = refine.region_indices(ev, 4, per_side=64)
    assert wind.sum() == 2
    sign = np.where(exact.kind == "saddle", -1, 1)
    counts = np.bincount(hp.ang2pix(4, exact.theta, exact.phi), weights=sign, minlength=wind.size)
    diff = wind - counts
    assert np.count_nonzero(diff) <= 2 and diff.sum() == 0
    assert refine._net_groups(4, diff).size == 0
    bad = np.flatnonzero(diff)
    if bad.size:
        assert bad[1] in hp.get_all_neighbours(4, bad[0])
    # ... and the sub-pixel counts used to localise a disagreement are the same counts
    some = np.arange(0, 192, 17)
    np.testing.assert_array_equal(refine.region_indices(ev, 4, per_side=64, pixels=some), wind[some])
    # the whole-sky windings evaluate each shared side once, on the polygons healpy.boundaries
    # gives (the same vertices, bit for bit) and with the same ∇f there as the explicit route
    np.testing.assert_array_equal(refine.region_indices(ev, 4, per_side=64, pixels=np.arange(192)), wind)
    pts, grad = refine._shared_boundaries(ev, 4, 64)
    np.testing.assert_array_equal(pts, np.transpose(hp.boundaries(4, np.arange(192), step=64), (0, 2, 1)))
    np.testing.assert_array_equal(grad, refine._tangent(ev, pts.reshape(-1, 3), ordered=True))


def test_default_refinement_carries_its_certificate(sky, derivs):
    # The default's final check: in every coarse pixel the roots' index sum equals the
    # winding of ∇f (regions_wrong 0), so N_max + N_min - N_saddle = 2 is certified, not hoped.
    fast = find_critical_points(sky, refine=True, derivs=derivs)
    last = fast.meta["newton"]["completion"][-1]
    assert last["regions_wrong"] == 0 and last["euler"] == 2 == fast.euler
    assert fast.meta["newton"]["windings"]["sum"] == 2


def test_thread_count_is_honoured_and_changes_no_result(scalar_spectra, monkeypatch):
    """``nthreads`` (or $SADDLESTACK_THREADS) sets the numba kernels' threads too, not only
    ducc0's: an ensemble worker told to use one thread must not launch every kernel on all
    cores. Every kernel works point by point, so the catalogue is the same up to the rounding
    of ducc0's synthesis_general (the exact evaluator of points near the poles and of the
    catalogue's final values and Hessians), whose sums depend on its thread count: 3.5e-16
    relative between 1 and 2 threads, measured on 50 polar points at lmax 191."""
    import numba

    from saddlestack import refine, threads

    sky = ss.simulate_sky(scalar_spectra, 64, fwhm=np.radians(1.5), rng=5, lmax=191)  # small: 3 refinements

    seen = []
    newton = refine.newton_update

    def spy(*args):
        seen.append(numba.get_num_threads())
        return newton(*args)

    monkeypatch.setattr(refine, "newton_update", spy)
    before = numba.get_num_threads()
    one = find_critical_points(sky, refine=True, nthreads=1)
    assert set(seen) == {1} and numba.get_num_threads() == before  # restored afterwards
    seen.clear()
    monkeypatch.setenv("SADDLESTACK_THREADS", "1")
    find_critical_points(sky, refine=True)
    assert set(seen) == {1}
    with threads.numba_threads(1):
        assert numba.get_num_threads() == 1
    monkeypatch.delenv("SADDLESTACK_THREADS")
    if numba.config.NUMBA_NUM_THREADS < 2:
        return
    seen.clear()
    two = find_critical_points(sky, refine=True, nthreads=2)
    assert set(seen) == {2}
    np.testing.assert_array_equal(one.kind, two.kind)
    # (a 1-ulp rounding difference moves a Newton root by ~1e-16 rad, a value by ~1e-16 of it)
    np.testing.assert_allclose(one.theta, two.theta, rtol=0, atol=1e-14)
    np.testing.assert_allclose(one.phi, two.phi, rtol=0, atol=1e-13)
    for name in ("value", "hessian"):
        scale = np.abs(getattr(one, name)).max()
        np.testing.assert_allclose(getattr(one, name), getattr(two, name), rtol=0, atol=1e-12 * scale)


def test_mask_and_thresholds(sky, derivs):
    theta, _ = hp.pix2ang(NSIDE, np.arange(hp.nside2npix(NSIDE)))
    mask = np.abs(np.cos(theta)) > 0.2  # a +-11.5 deg Galactic-like cut
    pts = find_critical_points(sky, derivs=derivs, mask=mask)
    nb = hp.get_all_neighbours(NSIDE, pts.pix)
    assert mask[pts.pix].all() and mask[nb[nb >= 0]].all()
    full = find_critical_points(sky, derivs=derivs)
    assert 0.7 * len(full) < len(pts) < 0.85 * len(full)
    # sigma_f measured on the usable sky only.
    assert pts.meta["sigma"] == pytest.approx(np.std(derivs.value[mask]))
    hot = find_critical_points(sky, derivs=derivs, nu_min=1.0, nu_max=3.0)
    assert np.all((hot.nu >= 1.0) & (hot.nu <= 3.0)) and len(hot) > 0
    np.testing.assert_allclose(hot.nu, hot.value / hot.meta["sigma"])
    # Coverage: points near the cut lose their 5-degree discs.
    covered = find_critical_points(sky, derivs=derivs, mask=mask, min_disc_usable=0.99,
                                   disc_radius=np.radians(5))
    lat = 90 - np.degrees(covered.theta)
    assert len(covered) < len(pts) and np.all(np.abs(lat) > 11.5 + 4.0)
    # the former names still work for one release, with a DeprecationWarning
    with pytest.deprecated_call(match="min_disc_usable"):
        old = find_critical_points(sky, derivs=derivs, mask=mask, min_coverage=0.99, disc_radius=np.radians(5))
    np.testing.assert_array_equal(old.pix, covered.pix)
    with pytest.raises(ss.InputError, match="unexpected keyword"):
        find_critical_points(sky, derivs=derivs, min_cover=0.9)


def test_save_load_and_empty(tmp_path, sky, derivs):
    pts = find_critical_points(sky, derivs=derivs)
    pts.save(tmp_path / "p.fits")
    back = CriticalPoints.load(tmp_path / "p.fits")
    for name in ("theta", "phi", "kind", "pix", "value", "nu", "grad2", "hessian", "eigenvalues", "angle"):
        np.testing.assert_array_equal(getattr(back, name), getattr(pts, name))
    assert back.meta == pts.meta
    empty = find_critical_points(sky, derivs=derivs, nu_min=50)
    assert isinstance(empty, CriticalPoints) and len(empty) == 0
    empty.save(tmp_path / "e.fits")
    assert len(CriticalPoints.load(tmp_path / "e.fits")) == 0
    assert len(empty.select("saddle")) == 0


def test_bad_input(sky, derivs, tmp_path):
    with pytest.raises(ss.InputError, match="unknown method"):
        find_critical_points(sky, method="watershed")
    with pytest.raises(ss.InputError, match="unknown kind"):
        find_critical_points(sky, derivs=derivs).select("ridge")
    with pytest.raises(ss.InputError, match="refine"):
        find_critical_points(sky, method="neighbour", refine=True)
    with pytest.raises(ss.InputError, match="nside 64"):
        find_critical_points(sky, mask=np.ones(hp.nside2npix(64), bool))
    maps = sky.maps.copy()
    maps[0, 10] = hp.UNSEEN
    with pytest.raises(ss.InputError, match="UNSEEN/NaN"):
        find_critical_points(ss.Sky(maps=maps))
    t_only = ss.Sky(maps=np.stack([sky.maps[0], 0 * sky.maps[0], 0 * sky.maps[0]]), meta={"has_pol": False})
    with pytest.raises(ss.InputError, match="temperature-only"):
        find_critical_points(t_only, field="E")
    with pytest.raises(ss.InputError, match="nu_min"):
        find_critical_points(sky, derivs=derivs, nu_min=2, nu_max=1)
    # a constant field has no isolated critical points (the refinement used to return an
    # empty catalogue of Euler characteristic 0 for it, the grid method every pixel)
    flat = ss.Sky(maps=np.zeros_like(sky.maps), alm=None if sky.alm is None else np.zeros_like(sky.alm))
    for refine in (False, True):
        with pytest.raises(ss.InputError, match="T field is constant"):
            find_critical_points(flat, refine=refine)
    with pytest.raises(ss.InputError, match="not a saddlestack catalogue|cannot read"):
        ss.write_sky(sky, tmp_path / "sky.fits")
        CriticalPoints.load(tmp_path / "sky.fits")


def test_refining_under_a_beam_of_under_two_pixels_warns(scalar_spectra, monkeypatch):
    """A beam narrower than two pixels crowds the critical points at the pixel scale and
    slows the complete search (Nside 512, 10′: 44 s against 25 s at Nside 1024): from Nside
    256 on, the refinement says so, names the beam and suggests the 2-pixel beam. The search
    itself is not run here (the sky's usable(), called right after the check, stops it): the
    suite's narrow-beam skies at Nside <= 128 cost seconds and must not warn (the pytest
    configuration turns any warning into an error)."""
    from saddlestack.critical import FINE_BEAM_MIN_NSIDE, FINE_BEAM_PIXELS
    from saddlestack.errors import PerformanceWarning

    class Stop(Exception):
        pass

    def stop(self, mask=None):
        raise Stop

    assert (FINE_BEAM_PIXELS, FINE_BEAM_MIN_NSIDE) == (2.0, 256)
    skies = {(nside, px): ss.simulate_sky(scalar_spectra, nside, fwhm=px * hp.nside2resol(nside), rng=1, lmax=95)
             for nside, px in ((256, 1.5), (256, 2.5), (128, 1.5))}
    monkeypatch.setattr(ss.Sky, "usable", stop)
    with pytest.warns(PerformanceWarning, match=r"spans 1\.5 pixels of Nside 256.*2 pixels or more \(27\.5′"):
        with pytest.raises(Stop):
            find_critical_points(skies[256, 1.5], refine=True)
    for key, refine in (((256, 1.5), False), ((256, 2.5), True), ((128, 1.5), True)):
        with pytest.raises(Stop):  # (an unexpected warning would be raised as an error first)
            find_critical_points(skies[key], refine=refine)
