"""Benchmark: derivatives and critical points against healpy's successive alm2map_der1 route.

Baseline (the paper's recipe, measured in the same run): alm2map_der1 for the gradient,
map2alm + alm2map_der1 of each gradient map for the second derivatives, and a numpy
comparison of |grad T|^2 with healpy's neighbour lists. Prints wall times, ratios and
peak memory (each step in a fresh subprocess). With refinement, also the cost of one exact
evaluation at arbitrary points (``PointEvaluator``: value, gradient, Hessian), against 10^3
and 10^6 points: the refinement's per-iteration cost, nearly independent of the count.

    python benchmarks/bench_points.py [--nsides 1024 2048] [--no-refine]
"""
import argparse
import json
import subprocess
import sys

STEP = r"""
import json, resource, sys, time
import numpy as np, healpy as hp
import saddlestack as ss
which, nside = sys.argv[1], int(sys.argv[2])
lmax = min(3 * nside - 1, 3000)
spec = ss.camb_spectra("scalar", lmax=lmax)
sky = ss.simulate_sky(spec, nside, fwhm=np.radians(10 / 60), rng=1, lmax=lmax)
out = {}
t = time.perf_counter()
if which == "saddlestack":
    d = ss.derivatives(sky)
    out["derivatives"] = time.perf_counter() - t; t = time.perf_counter()
    pts = ss.find_critical_points(sky, derivs=d)
    out["detection"] = time.perf_counter() - t
    out["n_grid"] = len(pts)
elif which == "refine":
    d = ss.derivatives(sky)
    t = time.perf_counter()
    pts = ss.find_critical_points(sky, derivs=d, refine=True)
    out["refine_total"] = time.perf_counter() - t
    out["n_refined"] = len(pts); out["euler"] = pts.euler
    from saddlestack.hessian import PointEvaluator
    ev = PointEvaluator(sky.alm[0])
    rng = np.random.default_rng(0)
    for n in (1000, 1000000):
        th, ph = np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * np.pi, n)
        for part in ("value", "gradient", "hessian"):
            t = time.perf_counter(); getattr(ev, part)(th, ph)
            out[f"{part}_{n}"] = time.perf_counter() - t
else:
    _, gt, gp = hp.alm2map_der1(sky.alm[0], nside, lmax=lmax)
    _, gtt, gtp = hp.alm2map_der1(hp.map2alm(gt, lmax=lmax, iter=0), nside, lmax=lmax)
    _, gpt, gpp = hp.alm2map_der1(hp.map2alm(gp, lmax=lmax, iter=0), nside, lmax=lmax)
    out["derivatives"] = time.perf_counter() - t; t = time.perf_counter()
    g2 = gt**2 + gp**2
    cand = []
    for lo in range(0, g2.size, 1 << 21):
        p = np.arange(lo, min(lo + (1 << 21), g2.size))
        nb = hp.get_all_neighbours(nside, p)
        nbv = np.where(nb >= 0, g2[np.maximum(nb, 0)], np.inf)
        cand.append(p[np.all(g2[p][None] < nbv, axis=0)])
    out["detection"] = time.perf_counter() - t
    out["n_grid"] = int(sum(c.size for c in cand))
out["peak_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
print(json.dumps(out))
"""


def run(which, nside):
    res = subprocess.run([sys.executable, "-c", STEP, which, str(nside)], check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--nsides", type=int, nargs="+", default=[1024, 2048])
    p.add_argument("--no-refine", action="store_true")
    args = p.parse_args()
    for nside in args.nsides:
        ours, base = run("saddlestack", nside), run("healpy", nside)
        print(f"Nside {nside} (10' beam, lmax {min(3 * nside - 1, 3000)})")
        print(f"  derivatives: saddlestack {ours['derivatives']:.2f} s, healpy der1 route {base['derivatives']:.2f} s"
              f" -> {base['derivatives'] / ours['derivatives']:.1f}x")
        print(f"  detection:   saddlestack {ours['detection']:.2f} s, numpy+healpy neighbours {base['detection']:.2f} s"
              f" -> {base['detection'] / ours['detection']:.1f}x  ({ours['n_grid']} vs {base['n_grid']} grid points)")
        print(f"  peak memory: saddlestack {ours['peak_gb']:.2f} GB, healpy route {base['peak_gb']:.2f} GB")
        if not args.no_refine:
            ref = run("refine", nside)
            print(f"  refine=True: {ref['refine_total']:.1f} s, {ref['n_refined']} exact points, Euler {ref['euler']},"
                  f" peak {ref['peak_gb']:.2f} GB")
            for n in (1000, 1000000):
                print(f"  one exact evaluation at {n:>7} points: value {ref[f'value_{n}']:.2f} s (spin 0), gradient"
                      f" {ref[f'gradient_{n}']:.2f} s (spin 1), Hessian {ref[f'hessian_{n}']:.2f} s (spin 0 + spin 2;"
                      f" the refinement's last iteration skips it)")


if __name__ == "__main__":
    main()
