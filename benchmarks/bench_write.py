"""Benchmark: writing a sky file with and without dropping its pages behind (saddlestack.io._drop_behind).

Each trial is a fresh subprocess that writes the same Nside sky (T, Q, U and a_lm; 555 MB at
Nside 1024) with ``write_sky``, once as the package does (after each 24 MB block, what is on
disk is dropped from the page cache) and once through the page cache alone (``_drop_behind``
replaced by a no-op). It prints wall and system CPU of the write, and their ratios, for
interleaved trials: on a virtual machine whose fresh pages are slow, the page cache costs CPU
in the kernel.

    python benchmarks/bench_write.py [--nside 1024] [--trials 3] [--out DIR]
"""
import argparse
import json
import subprocess
import sys
import tempfile

TRIAL = r"""
import json, os, sys, time
import numpy as np
import saddlestack as ss
from saddlestack import io
mode, nside, path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
lmax = min(3 * nside - 1, 3000)
rng = np.random.default_rng(0)
nalm = (lmax + 1) * (lmax + 2) // 2
alm = rng.normal(size=(3, nalm)) + 1j * rng.normal(size=(3, nalm))
alm[:, :lmax + 1] = alm[:, :lmax + 1].real
sky = ss.Sky(maps=rng.normal(size=(3, 12 * nside * nside)), alm=alm)
if mode == "page-cache":
    io._drop_behind = lambda out: None
t0, c0 = time.perf_counter(), os.times()
io.write_sky(sky, path)
c1 = os.times()
print(json.dumps({"wall": time.perf_counter() - t0, "sys": c1.system - c0.system, "user": c1.user - c0.user,
                  "mb": os.path.getsize(path) / 1e6}))
os.unlink(path)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nside", type=int, default=1024)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--out", default=None, help="directory to write in (default: a temporary one)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.out) as tmp:
        rows = {"drop-behind": [], "page-cache": []}
        for _ in range(args.trials):
            for mode in rows:
                res = subprocess.run([sys.executable, "-c", TRIAL, mode, str(args.nside), f"{tmp}/sky.fits"],
                                     check=True, capture_output=True, text=True)
                rows[mode].append(json.loads(res.stdout))
    print(f"write_sky, Nside {args.nside}, {rows['drop-behind'][0]['mb']:.0f} MB, {args.trials} interleaved trials")
    for mode, rs in rows.items():
        print(f"  {mode:12s} wall " + " ".join(f"{r['wall']:.2f}" for r in rs) + " s, system CPU "
              + " ".join(f"{r['sys']:.2f}" for r in rs) + " s")
    for key in ("wall", "sys"):
        ratios = [a[key] / b[key] for a, b in zip(rows["drop-behind"], rows["page-cache"]) if b[key] > 0]
        print(f"  drop-behind / page cache, {key}: " + " ".join(f"{r:.2f}" for r in ratios))


if __name__ == "__main__":
    main()
