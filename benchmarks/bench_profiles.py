"""Benchmark: theory profiles on a stack grid (target: a full 80 x 80 model under 1 s).

Times ``theory.model_stack`` (T, Q, U, Qr, Ur around saddles, 10' beam, lmax 3000) on the
4 deg, 80 x 80 grid of a stack: the first call (Hankel / Wigner-d kernels built) and a
repeat (kernels cached), flat and curved; the baseline, measured in the same run, is a
direct 2-D numerical Fourier integral of the flat-sky T profile on the same grid (the
brute-force route the cached Hankel transforms replace). Also: the Bessel kernels J0, J2, J4
by recurrence against scipy's jv, and ``fourier_bessel.fb_transform`` of an 80 x 80 image
(n_max 30, m_max 8, as in ``saddlestack run``), first call (nodes and Bessel kernels built)
against repeats (cached).

    python benchmarks/bench_profiles.py
"""
import math
import time

import numpy as np

import saddlestack as ss


def direct_t(spec, fwhm, x, y, lmax):
    """Flat-sky T saddle profile by brute-force 2-D quadrature over (l, phi_l)."""
    b = ss.theory.profile_biases(spec, kind="saddle", fwhm=fwhm, lmax=lmax)
    ell = np.arange(2, lmax + 1)
    k = np.sqrt(ell * (ell + 1.0))
    bl = np.exp(-0.5 * ell * (ell + 1) * (fwhm / math.sqrt(8 * math.log(2))) ** 2)
    cl = spec.tt[2:lmax + 1] * bl**2
    phil = np.linspace(0, 2 * np.pi, 128, endpoint=False)
    gx, gy = np.meshgrid(x, y)
    out = np.zeros(gx.shape)
    for kk, c, dk in zip(k, cl, np.gradient(k)):
        lx, ly = kk * np.cos(phil), kk * np.sin(phil)
        phase = np.cos(gx[..., None] * lx + gy[..., None] * ly)
        out += (phase * (lx**2 - ly**2)).mean(-1) * c * kk * dk / (2 * np.pi)
    return -b.coefficients[2] * out  # sign/scale only matter for the timing


def main():
    fwhm, lmax = math.radians(10 / 60), 3000
    spec = ss.camb_spectra("scalar", lmax=lmax)
    size, npix = math.radians(4), 80
    c = -0.5 * size + size / npix * (np.arange(npix) + 0.5)
    for flat in (True, False):
        t0 = time.perf_counter()
        ss.theory.model_stack(spec, c, c, fwhm=fwhm, lmax=lmax, flat=flat)
        t1 = time.perf_counter()
        ss.theory.model_stack(spec, c, c, fwhm=fwhm, lmax=lmax, flat=flat)
        t2 = time.perf_counter()
        print(f"model_stack 80x80, T,Q,U,Qr,Ur, {'flat' if flat else 'curved'}: first {t1 - t0:.3f} s, "
              f"cached {t2 - t1:.3f} s")
    t0 = time.perf_counter()
    direct_t(spec, fwhm, c, c, lmax)
    t_direct = time.perf_counter() - t0
    t0 = time.perf_counter()
    ss.theory.model_stack(spec, c, c, fwhm=fwhm, lmax=lmax, fields=("T",))
    t_ours = time.perf_counter() - t0
    print(f"T only: direct 2-D Fourier quadrature {t_direct:.2f} s, model_stack {t_ours:.3f} s "
          f"-> {t_direct / t_ours:.0f}x")
    bench_bin_average(spec, fwhm, lmax, c)
    bench_bessel(lmax, c)
    bench_fb(size, c)


def bench_bin_average(spec, fwhm, lmax, c):
    """The model of a pixel-sampler stack (5 x 5 sub-bins per bin, as compare_stack makes it):
    kernel sums at the Chebyshev nodes in r and the interpolant on the 400 x 400 sub-bin
    grid, against the sums at every sub-bin radius (the baseline, as before the interpolant)."""
    from saddlestack.theory import profiles

    kw = dict(fwhm=fwhm, lmax=lmax, bin_average=5)
    for flat in (True, False):
        profiles._kernel_cache.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        fast = ss.theory.model_stack(spec, c, c, flat=flat, **kw)
        t1, c1 = time.perf_counter(), time.process_time()
        gain, profiles._CHEB_GAIN = profiles._CHEB_GAIN, 10**9
        try:
            direct = ss.theory.model_stack(spec, c, c, flat=flat, **kw)
        finally:
            profiles._CHEB_GAIN = gain
        t2, c2 = time.perf_counter(), time.process_time()
        diff = max(float(np.abs(fast[f] - direct[f]).max() / np.abs(direct[f]).max()) for f in direct)
        print(f"model_stack 80x80, bin_average 5, {'flat' if flat else 'curved'}: interpolated "
              f"{t1 - t0:.3f} s ({c1 - c0:.3f} s CPU), sums at every sub-bin {t2 - t1:.2f} s "
              f"({c2 - c1:.2f} s CPU) -> {(c2 - c1) / (c1 - c0):.0f}x CPU; max |diff| / max {diff:.1e}")


def bench_bessel(lmax, c):
    """The profiles' J0, J2, J4 (upward recurrence above k r = 2) against scipy.special.jv."""
    from scipy import special

    from saddlestack.theory.profiles import _bessel

    k = np.sqrt(np.arange(lmax + 1) * np.arange(1.0, lmax + 2))
    radii = np.unique(np.hypot(*np.meshgrid(c, c)))
    t0 = time.perf_counter()
    _bessel(k, radii)
    t1 = time.perf_counter()
    z = np.multiply.outer(k, radii)
    for n in (0, 2, 4):
        special.jv(n, z)
    t2 = time.perf_counter()
    print(f"J0, J2, J4 on {z.size} points: recurrence {t1 - t0:.3f} s, jv {t2 - t1:.3f} s "
          f"-> {(t2 - t1) / (t1 - t0):.1f}x")


def bench_fb(size, c):
    """fb_transform of an 80 x 80 complex image: first call against cached repeats."""
    from saddlestack import fourier_bessel as fb

    rng = np.random.default_rng(0)
    img = rng.normal(size=(c.size, c.size)) + 1j * rng.normal(size=(c.size, c.size))
    fb._fb_kernels.cache_clear()
    fb._zeros_and_norm.cache_clear()
    t0 = time.perf_counter()
    fb.fb_transform(img, c, c, radius=size / 2, n_max=30, m_max=8)
    t1 = time.perf_counter()
    repeats = 10
    for _ in range(repeats):
        fb.fb_transform(img, c, c, radius=size / 2, n_max=30, m_max=8)
    t_rep = (time.perf_counter() - t1) / repeats
    print(f"fb_transform 80x80 (n_max 30, m_max 8): first {t1 - t0:.3f} s, repeat {t_rep:.4f} s "
          f"-> {(t1 - t0) / t_rep:.1f}x")


if __name__ == "__main__":
    main()
