"""Benchmark: oriented stacking of all saddles against the usual per-point healpy scripts.

Target (issue 4): every saddle of a Nside 1024, 10' sky, 4 deg x 4 deg at 80 x 80, fields
T, Q, U, Qr, Ur, in <= 15 s and <= 3 GB; >= 100x faster than a loop of
``healpy.gnomview(..., return_projected_map=True)`` per point (T only, and without the spin-2
rotation, so the baseline is flattered) or bilinear ``healpy.get_interp_val`` on each
rotated 80 x 80 grid (T, Q, U). The baselines run on a subset of the same points and are
scaled per point. Every measurement is in a fresh subprocess (the numba kernel is compiled,
or loaded from its cache, by a warm-up stack on 10 points before the clock starts).

    python benchmarks/bench_stack.py [--nsides 1024 2048] [--baseline-points 200]
"""
import argparse
import json
import subprocess
import sys

STEP = r"""
import json, resource, sys, time, warnings
import numpy as np, healpy as hp
import saddlestack as ss
which, nside, nbase = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
lmax = min(3 * nside - 1, 3000)
spec = ss.camb_spectra("scalar", lmax=lmax)
sky = ss.simulate_sky(spec, nside, fwhm=np.radians(10 / 60), rng=1, lmax=lmax)
refined = which.endswith("-refined")
which = which.removesuffix("-refined")
pts = ss.find_critical_points(sky, refine=refined).select("saddle")
size, npix = np.radians(4.0), 80
out = {"n_saddles": len(pts)}
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
if which in ("pixel", "exact"):
    ss.stack(sky, pts[:10], size=size, npix=npix, method=which)  # compile / load the kernel
    sel = pts if which == "pixel" else pts[:nbase * 20]
    t = time.perf_counter()
    st = ss.stack(sky, sel, size=size, npix=npix, method=which)
    out["seconds"] = time.perf_counter() - t
    out["n"] = len(sel)
elif which == "gnomview":
    import matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
    sel = pts[:nbase]
    reso = np.degrees(size / npix) * 60
    acc = np.zeros((npix, npix))
    t = time.perf_counter()
    for th, ph, ang in zip(sel.theta, sel.phi, sel.angle):
        img = hp.gnomview(sky.maps[0], rot=(np.degrees(ph), 90 - np.degrees(th), np.degrees(ang)), xsize=npix,
                          reso=reso, return_projected_map=True, no_plot=True)
        acc += img
    out["seconds"] = time.perf_counter() - t
    out["n"] = len(sel)
    plt.close("all")
elif which == "interp":
    sel = pts[:nbase]
    c = -0.5 * size + size / npix * (np.arange(npix) + 0.5)
    x, y = np.meshgrid(c, c)
    acc = np.zeros((3, npix, npix))
    t = time.perf_counter()
    w = np.hypot(x, y).ravel()
    sx, sy = (np.sinc(w / np.pi) * x.ravel()), (np.sinc(w / np.pi) * y.ravel())
    for th, ph, ang in zip(sel.theta, sel.phi, sel.angle):
        # azimuthal-equidistant grid in the Hessian frame (x-hat at angle ang from e_theta)
        p0 = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        et = np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)])
        ep = np.array([-np.sin(ph), np.cos(ph), 0.0])
        xh, yh = np.cos(ang) * et + np.sin(ang) * ep, -np.sin(ang) * et + np.cos(ang) * ep
        vec = np.cos(w)[:, None] * p0 + sx[:, None] * xh + sy[:, None] * yh
        tt, pp = hp.vec2ang(vec)
        for k in range(3):
            acc[k] += hp.get_interp_val(sky.maps[k], tt, pp).reshape(npix, npix)
    out["seconds"] = time.perf_counter() - t
    out["n"] = len(sel)
out["peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
out["peak_before_gb"] = rss0
print(json.dumps(out))
"""


def run(which, nside, nbase):
    res = subprocess.run([sys.executable, "-c", STEP, which, str(nside), str(nbase)], check=True,
                         capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--nsides", type=int, nargs="+", default=[1024, 2048])
    p.add_argument("--baseline-points", type=int, default=200)
    args = p.parse_args()
    for nside in args.nsides:
        ours = run("pixel", nside, args.baseline_points)
        exact = run("exact", nside, args.baseline_points)
        rate = ours["seconds"] / ours["n"]
        print(f"Nside {nside}, 10' beam, 4 deg at 80x80, T,Q,U,Qr,Ur")
        print(f"  saddlestack pixel sampler: {ours['seconds']:.2f} s for all {ours['n']} grid saddles "
              f"({1e6 * rate:.1f} us/point), peak RSS {ours['peak_gb']:.2f} GB "
              f"(sky + catalogue alone {ours['peak_before_gb']:.2f} GB)")
        true = run("pixel-refined", nside, args.baseline_points)
        print(f"  saddlestack pixel sampler: {true['seconds']:.2f} s for all {true['n']} true (refined) saddles "
              f"({1e6 * true['seconds'] / true['n']:.1f} us/point), peak RSS {true['peak_gb']:.2f} GB")
        print(f"  saddlestack exact sampler: {exact['seconds']:.2f} s for {exact['n']} points "
              f"({1e6 * exact['seconds'] / exact['n']:.0f} us/point)")
        if nside <= 1024:
            for name, label in (("gnomview", "healpy.gnomview loop (T only)"),
                                ("interp", "healpy.get_interp_val on rotated grids (T,Q,U)")):
                base = run(name, nside, args.baseline_points)
                per = base["seconds"] / base["n"]
                print(f"  {label}: {1e3 * per:.1f} ms/point on {base['n']} points -> "
                      f"{per * ours['n']:.0f} s for all; pixel sampler is {per / rate:.0f}x faster")


if __name__ == "__main__":
    main()
