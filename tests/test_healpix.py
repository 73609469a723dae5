"""saddlestack._healpix against healpy: the same results bit for bit (``array_equal``, no tolerance).

The run's path uses these functions in place of healpy's to skip healpy's import; a one-ulp
difference in a seed's position would change the roots Newton returns in their last bits, so
the comparison is exact. Odd Nside (3, 5) take the RING-only paths.
"""
import subprocess
import sys

import healpy as hp
import numpy as np
import pytest

from saddlestack import _healpix as hpx

NSIDES = (1, 2, 3, 5, 16, 64, 256)


def _angles(rng, n=200_000):
    theta = np.arccos(rng.uniform(-1, 1, n))
    theta[:6] = [0.0, np.pi, 0.5 * np.pi, 1e-300, np.pi - 1e-15, np.arccos(2 / 3)]
    phi = rng.uniform(-7.0, 14.0, n)  # both signs and beyond 2π: healpy wraps φ
    phi[:3] = [0.0, 2 * np.pi, 1e-300]
    return theta, phi


@pytest.mark.parametrize("nside", NSIDES)
def test_pixel_centres_and_angles(nside):
    rng = np.random.default_rng(nside)
    pix = np.arange(12 * nside * nside)
    for ours, theirs in zip(hpx.pix2ang(nside, pix), hp.pix2ang(nside, pix)):
        assert np.array_equal(ours, theirs)
    for ours, theirs in zip(hpx.pix2vec(nside, pix), hp.pix2vec(nside, pix)):
        assert np.array_equal(ours, theirs)
    theta, phi = _angles(rng)
    assert np.array_equal(hpx.ang2pix(nside, theta, phi), hp.ang2pix(nside, theta, phi))
    assert hpx.ang2pix(nside, 0.3, 0.2) == hp.ang2pix(nside, 0.3, 0.2)
    # (The one difference found was φ = −1e-300 on the equator: the corner (z = 0, φ = 0) of
    # four pixels, where healpy's wrap of φ into [0, 2π) and ducc0's break the tie differently.
    # The run's angles are all in [0, 2π): pix2ang, vec2ang and Newton's moves give them.)
    assert np.array_equal(hpx.ang2vec(theta, phi), hp.ang2vec(theta, phi))
    vec = hp.ang2vec(theta, phi) * rng.uniform(0.5, 2.0, (theta.size, 1))  # not unit: vec2ang normalises
    for ours, theirs in zip(hpx.vec2ang(vec), hp.vec2ang(vec)):
        assert np.array_equal(ours, theirs)
    npix = 12 * nside * nside
    assert hpx.npix2nside(npix) == hp.npix2nside(npix)
    assert hpx.nside2resol(nside) == hp.nside2resol(nside)
    assert hpx.nside2pixarea(nside) == hp.nside2pixarea(nside)


@pytest.mark.parametrize("nside", [n for n in NSIDES if n & (n - 1) == 0])
def test_orderings_faces_neighbours_boundaries(nside):
    rng = np.random.default_rng(100 + nside)
    npix = 12 * nside * nside
    pix = np.arange(npix)
    assert np.array_equal(hpx.ring2nest(nside, pix), hp.ring2nest(nside, pix))
    assert np.array_equal(hpx.nest2ring(nside, pix), hp.nest2ring(nside, pix))
    theta, phi = _angles(rng, 20_000)
    assert np.array_equal(hpx.ang2pix(nside, theta, phi, nest=True), hp.ang2pix(nside, theta, phi, nest=True))
    x, y, f = hp.pix2xyf(nside, pix)
    for ours, theirs in zip(hpx.pix2xyf(nside, pix), (x, y, f)):
        assert np.array_equal(ours, theirs)
    assert np.array_equal(hpx.xyf2pix(nside, x, y, f), pix)
    assert np.array_equal(hpx.get_all_neighbours(nside, pix), hp.get_all_neighbours(nside, pix))
    some = rng.integers(0, npix, 200)
    for step in (1, 3, 16):
        assert np.array_equal(hpx.boundaries(nside, some, step=step), hp.boundaries(nside, some, step=step))
    assert np.array_equal(hpx.boundaries(nside, int(some[0]), step=2), hp.boundaries(nside, int(some[0]), step=2))
    nest_map = rng.normal(size=(3, npix))
    assert np.array_equal(hpx.reorder_n2r(nest_map), hp.reorder(nest_map, n2r=True))
    mask = rng.uniform(size=npix) > 0.5
    assert hpx.reorder_n2r(mask).dtype == bool
    assert np.array_equal(hpx.reorder_n2r(mask), hp.reorder(mask.astype(float), n2r=True) > 0.5)


def test_counts_alm_indices_and_beams():
    for npix in (1, 11, 12, 13, 48, 49, 12 * 1023**2, 12 * 1024**2, 12 * 1024**2 + 12):
        assert hpx.isnpixok(npix) == hp.isnpixok(npix)
    assert not hpx.isnpixok(0)  # healpy says 0 is a valid map size (Nside 0); no map has it
    with pytest.raises(ValueError, match="not a valid number of HEALPix pixels"):
        hpx.npix2nside(50)
    assert all(hpx.alm_getlmax(n) == hp.Alm.getlmax(n) for n in range(0, 5000))
    for lmax in (0, 1, 7, 3009):
        ell, m = hp.Alm.getlm(lmax)
        ours = hpx.alm_getlm(lmax)
        assert np.array_equal(ours[0], ell) and np.array_equal(ours[1], m)
        assert np.array_equal(hpx.alm_getidx(lmax, ell, m), hp.Alm.getidx(lmax, ell, m))
    for fwhm in (0.0, np.radians(5 / 60), np.radians(10 / 60), np.radians(1.0)):
        assert np.array_equal(hpx.gauss_beam(fwhm, lmax=3000), hp.gauss_beam(fwhm, lmax=3000))
        assert np.array_equal(hpx.gauss_beam(fwhm, lmax=300, pol=True), hp.gauss_beam(fwhm, lmax=300, pol=True))
    assert hpx.UNSEEN == hp.UNSEEN


def test_the_run_path_does_not_import_healpy():
    # the point of the module: importing the command and its pipeline leaves healpy (and the
    # matplotlib it imports) out of the main process
    code = ("import sys, saddlestack, saddlestack.cli, saddlestack.pipeline, saddlestack.refine, saddlestack.stacking,"
            " saddlestack.io, saddlestack.theory;"
            " print(sorted(m for m in ('healpy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
