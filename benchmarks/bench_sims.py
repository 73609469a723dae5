"""Benchmark: simulate_sky (ducc0) against healpy.synfast, same spectra, beam and band limit.

Prints wall times, their ratio, and peak resident memory of each step (measured in a fresh
subprocess per step, so one does not inherit the other's peak).

    python benchmarks/bench_sims.py [--nsides 1024 2048]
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
lmax = min(3 * nside - 1, 6000)
spec = ss.camb_spectra("scalar", lmax=lmax)
fwhm = np.radians(10 / 60)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
if which == "saddlestack":
    ss.simulate_sky(spec, nside, fwhm=fwhm, rng=1, lmax=lmax)
else:
    np.random.seed(1)
    hp.synfast(spec.as_array(), nside, lmax=lmax, mmax=lmax, fwhm=fwhm, pol=True, new=True)
dt = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"time": dt, "peak_gb": peak / 2**20, "base_gb": base / 2**20}))
"""


def run(which, nside):
    out = subprocess.run([sys.executable, "-c", STEP, which, str(nside)], check=True, capture_output=True,
                         text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--nsides", type=int, nargs="+", default=[1024, 2048])
    args = p.parse_args()
    print(f"{'nside':>6} {'saddlestack [s]':>16} {'synfast [s]':>12} {'speed-up':>9} "
          f"{'peak ss [GB]':>13} {'peak synfast [GB]':>18}")
    for nside in args.nsides:
        ours, base = run("saddlestack", nside), run("synfast", nside)
        print(f"{nside:>6} {ours['time']:>16.2f} {base['time']:>12.2f} {base['time'] / ours['time']:>8.1f}x "
              f"{ours['peak_gb']:>13.2f} {base['peak_gb']:>18.2f}")


if __name__ == "__main__":
    main()
