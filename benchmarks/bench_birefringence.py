"""Benchmark: one α fit on a precomputed stack (target < 1 s at Nside 1024).

The fit depends on the stack's grid and the model's band limit, not on how many points were
stacked, so an Nside-1024 stack is stood in for by its Q_r, U_r images on the CLI's grid
(4 deg, 40 x 40) and the default 4 deg, 80 x 80 grid, with the Nside-1024 band limit
(lmax 3071). Timed: the first fit (builds the two α templates: two ``theory.model_stack``
calls), a repeat (templates cached) and a simulated-covariance fit. Baseline, measured in
the same run: one ``theory.model_stack`` of Q_r, U_r on the same grid, i.e. what one
evaluation of the model at one α costs, which a grid of N α values would pay N times
without the two-template construction.

    python benchmarks/bench_birefringence.py
"""
import math
import time

import numpy as np

import saddlestack as ss
from saddlestack import birefringence as bf


def fake_stack(npix, size=math.radians(4.0), nside=1024, seed=0):
    x = -0.5 * size + size / npix * (np.arange(npix) + 0.5)
    rng = np.random.default_rng(seed)
    meta = {"kind": "saddle", "orientation": "hessian", "fwhm": math.radians(10 / 60), "radial_sign": 1,
            "nside": nside, "catalogue_field": "T", "size": size}
    images = {"Qr": rng.normal(size=(npix, npix)) * 0.01, "Ur": rng.normal(size=(npix, npix)) * 0.01}
    return ss.Stack(images=images, x=x, y=x.copy(), hits=np.full((npix, npix), 50_000), n_points=240_000, meta=meta)


def main():
    spec = ss.camb_spectra("scalar", lmax=3071)
    for npix in (40, 80):
        st = fake_stack(npix)
        ss.theory.profiles._kernel_cache.clear()
        t0 = time.perf_counter()
        ss.theory.model_stack(spec, st.x, st.y, kind="saddle", fields=("Qr", "Ur"), fwhm=st.meta["fwhm"], lmax=3071)
        t_model = time.perf_counter() - t0
        bf._template_cache.clear()
        ss.theory.profiles._kernel_cache.clear()  # cold start: no cached Bessel kernels either
        t0 = time.perf_counter()
        bf.fit_alpha(st, spec, noise=13.4)
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        post = bf.fit_alpha(st, spec, noise=13.4)
        t_repeat = time.perf_counter() - t0
        vecs = np.random.default_rng(1).normal(size=(200, 4 * 8))
        cov = bf.SimulatedCovariance(vectors=vecs, layout=(("saddle", True),), n_bins=8, r_max=0.5 * st.size)
        t0 = time.perf_counter()
        bf.fit_alpha(st, spec, covariance=cov)
        t_sim = time.perf_counter() - t0
        print(f"{npix}x{npix}, lmax 3071: model_stack (baseline) {t_model:.3f} s; fit_alpha first {t_first:.3f} s "
              f"({t_first / t_model:.2f}x baseline), cached {t_repeat:.4f} s ({t_repeat / t_model:.3f}x), "
              f"simulated covariance {t_sim:.4f} s; grid of {post.grid.size} α values")


if __name__ == "__main__":
    main()
