"""Benchmark: the main job, ``saddlestack run``, stage by stage against issue 10's budget.

Runs ``saddlestack run`` in a cold subprocess (Nside 1024, 10' beam by default), reads the
per-step wall times the pipeline writes to ``summary.json`` (``timings_s``), the wall time of
the whole process and its peak RSS (``resource.getrusage(RUSAGE_CHILDREN)``). Then, in a
second subprocess on the same sky and the same points, the baselines:

* the ducc0 transforms ``hessian.derivatives`` is made of (three spin-0 ``alm2leg`` on every
  ring and six ``leg2map``), timed alone, and ``derivatives`` itself, in the same process: the
  ratio the budget bounds (<= 1.3x); beside them the four spin-route syntheses (spin 0, 1, 0,
  2) that ``derivatives`` used before its Legendre route;
* healpy's successive derivatives: ``alm2map_der1``, then ``map2alm`` of each gradient map
  and ``alm2map_der1`` again (the usual route to second derivatives);
* stacking by a bilinear ``healpy.get_interp_val`` loop (T, Q, U on each rotated 80 x 80
  grid) on a sample of saddles, extrapolated to every stacked point.

Options: ``--nside 2048 --fwhm-arcmin 5 --lmax 6000`` for the Planck-resolution budget
(<= 3 min, <= 12 GB); ``--map-only`` also runs the job on a copy of the sky without a_lm,
with its least-squares analysis of T timed against healpy's ``map2alm`` (iter=3) of the same
map. The machine's load average is printed, since on a shared machine every absolute time is
only indicative: compare ratios.

    python benchmarks/bench_run.py [--nside 1024] [--fwhm-arcmin 10] [--lmax L] [--threads 2]
                                   [--map-only] [--sample 100] [--out DIR]
"""
import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BASELINES = r"""
import json, sys, time
import numpy as np, healpy as hp, ducc0
import saddlestack as ss
from saddlestack.errors import lmax_of_alm
from saddlestack.hessian import derivatives
out, nthreads, sample, map_only = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
sky = ss.read_sky(f"{out}/sky.fits")
res = {}
if map_only:  # the same maps without a_lm, for the map2alm route
    from dataclasses import replace
    ss.io.write_sky(replace(sky, alm=None), f"{out}/sky-maps-only.fits")
alm = np.ascontiguousarray(sky.alm[0])
lmax, nside = lmax_of_alm(alm.size), sky.nside
npix = 12 * nside**2

def clock(f):
    t, c = time.perf_counter(), time.process_time()
    f()
    return time.perf_counter() - t, time.process_time() - c

info = ducc0.healpix.Healpix_Base(nside, "RING").sht_info()
def syntheses():
    for spin in (0, 1, 0, 2):
        m = np.empty((1 if spin == 0 else 2, npix))
        ducc0.sht.synthesis(alm=alm[None], map=m, spin=spin, lmax=lmax, nthreads=nthreads,
                            **({"mode": "GRAD_ONLY"} if spin else {}), **info)
from saddlestack.hessian import _sin_dtheta_alm
ell = np.arange(lmax + 1.0)
d_alm, d_mstart = _sin_dtheta_alm(alm, lmax)
lap_alm = hp.almxfl(alm, -ell * (ell + 1))
def own_transforms():
    geo = dict(nphi=info["nphi"], phi0=info["phi0"], ringstart=info["ringstart"], nthreads=nthreads)
    f = ducc0.sht.alm2leg(alm=alm[None], lmax=lmax, theta=info["theta"], spin=0, nthreads=nthreads)
    ducc0.sht.leg2map(leg=f, **geo)
    d = ducc0.sht.alm2leg(alm=d_alm[None], lmax=lmax + 1, theta=info["theta"], spin=0, nthreads=nthreads,
                          mval=np.arange(lmax + 1, dtype=np.uintp), mstart=d_mstart)
    four = np.concatenate([d, f, f, d])
    del f, d
    ducc0.sht.leg2map(leg=four[:2], **geo)
    ducc0.sht.leg2map(leg=four[2:], **geo)
    del four
    ducc0.sht.leg2map(leg=ducc0.sht.alm2leg(alm=lap_alm[None], lmax=lmax, theta=info["theta"], spin=0,
                                            nthreads=nthreads), **geo)
# interleaved, twice each: the shared machine's load drifts
for rep in range(2):
    res.setdefault("syntheses", []).append(clock(syntheses))
    res.setdefault("own_transforms", []).append(clock(own_transforms))
    res.setdefault("derivatives", []).append(clock(lambda: derivatives(sky, nthreads=nthreads)))

def healpy_route():
    _, gt, gp = hp.alm2map_der1(alm, nside, lmax=lmax)
    hp.alm2map_der1(hp.map2alm(gt, lmax=lmax), nside, lmax=lmax)
    hp.alm2map_der1(hp.map2alm(gp, lmax=lmax), nside, lmax=lmax)
res["healpy_derivatives"] = clock(healpy_route)
if map_only:  # the usual analysis of a map: healpy's map2alm with its 3 Jacobi iterations, T only
    res["healpy_map2alm"] = clock(lambda: hp.map2alm(sky.maps[0], lmax=int(2.5 * nside), iter=3))

pts = ss.CriticalPoints.load(f"{out}/points.fits").select("saddle")
sel = pts[np.random.default_rng(0).choice(len(pts), min(sample, len(pts)), replace=False)]
size, npix_side = np.radians(4.0), 80
c = -0.5 * size + size / npix_side * (np.arange(npix_side) + 0.5)
x, y = np.meshgrid(c, c)
w = np.hypot(x, y).ravel()
sx, sy = np.sinc(w / np.pi) * x.ravel(), np.sinc(w / np.pi) * y.ravel()
acc = np.zeros((3, npix_side, npix_side))
def interp_loop():
    for th, ph, ang in zip(sel.theta, sel.phi, sel.angle):
        p0 = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        et = np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)])
        ep = np.array([-np.sin(ph), np.cos(ph), 0.0])
        xh, yh = np.cos(ang) * et + np.sin(ang) * ep, -np.sin(ang) * et + np.cos(ang) * ep
        tt, pp = hp.vec2ang(np.cos(w)[:, None] * p0 + sx[:, None] * xh + sy[:, None] * yh)
        for k in range(3):
            acc[k] += hp.get_interp_val(sky.maps[k], tt, pp).reshape(npix_side, npix_side)
res["interp_per_point"] = [v / len(sel) for v in clock(interp_loop)]
res["interp_sample"] = len(sel)
print(json.dumps(res))
"""

#: (label, pipeline steps summed, target in s at Nside 1024) in the issue's order.
BUDGET = [
    ("spectra (cached)", ("spectra",), 0.5),
    ("simulate", ("simulate", "polarization"), 4.0),
    ("read the sky", ("read_sky",), None),
    ("analysis of maps without a_lm", ("analysis",), None),
    ("writing the sky", ("write_sky",), 1.0),
    ("derivatives", ("derivatives",), None),
    ("critical points", ("critical_points",), 10.0),
    ("writing the points", ("write_points",), None),
    ("stacks", ("eb_maps", "stacks", "stacks_neighbour"), 10.0),
    ("theory, FB, chi2, figures, summary", ("theory_kernels", "write_stacks_and_figures", "theory", "figures"), 2.0),
]


def run_job(args, out, sky=None):
    """One cold ``saddlestack run``: (wall s, summary dict, peak RSS of the largest child so far, GB)."""
    cmd = [sys.executable, "-m", "saddlestack", "run", "-q", "--out", str(out)]
    if sky is None:
        cmd += ["--nside", str(args.nside), "--fwhm-arcmin", str(args.fwhm_arcmin)]
        cmd += ["--lmax", str(args.lmax)] if args.lmax else []
    else:
        cmd += ["--sky", str(sky)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env(args), stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KB -> GB (Linux)
    return wall, json.loads((Path(out) / "summary.json").read_text()), peak


def env(args):
    e = dict(os.environ, SADDLESTACK_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
    src = Path(__file__).resolve().parents[1] / "src"
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(src), e.get("PYTHONPATH")]))
    return e


def table(title, wall, summary, peak, args, base=None):
    t = summary["timings_s"]
    print(f"\n{title}")
    print(f"{'stage':38s} {'time s':>8s} {'target':>8s}  baseline (same run)")
    for label, steps, target in BUDGET:
        have = [s for s in steps if s in t]
        if not have:
            continue
        v = sum(t[s] for s in have)
        tgt = f"<= {target:g}" if target is not None and args.nside == 1024 else ""
        note = ""
        if base and label == "derivatives":
            own = min(w for w, _ in base["own_transforms"])
            syn = min(w for w, _ in base["syntheses"])
            der = min(w for w, _ in base["derivatives"])
            own_cpu = min(c for _, c in base["own_transforms"])
            der_cpu = min(c for _, c in base["derivatives"])
            tgt = "<= 1.3x"
            note = (f"its ducc0 transforms (3 alm2leg, 6 leg2map) {own:.2f} s; derivatives() alone {der:.2f} s -> "
                    f"{der / own:.2f}x wall, {der_cpu / own_cpu:.2f}x CPU; the spin route's 4 syntheses {syn:.2f} s "
                    f"({syn / der:.1f}x); healpy successive alm2map_der1 {base['healpy_derivatives'][0]:.2f} s "
                    f"-> {base['healpy_derivatives'][0] / v:.1f}x slower")
        if base and label == "analysis of maps without a_lm" and "healpy_map2alm" in base:
            hp_wall = base["healpy_map2alm"][0]
            note = (f"{summary['provenance']['analysis']['iterations']} iterations to "
                    f"{summary['provenance']['analysis']['epsilon']:g}; healpy map2alm (iter=3) of T "
                    f"{hp_wall:.2f} s -> {hp_wall / v:.1f}x")
        if label == "writing the points" and "write_points_background" in t:
            note = f"the wait for it; written in a background thread in {t['write_points_background']:.2f} s"
        if label == "simulate" and "polarization_background" in t:
            note = (f"the a_lm, and the wait for Q, U after the critical points: synthesised in a background "
                    f"thread at idle priority in {t['polarization_background']:.2f} s beside them")
        if label == "writing the sky" and "write_sky_background" in t:
            note = (f"the wait for it; written in a background thread in {t['write_sky_background']:.2f} s while "
                    "the next steps ran")
        if label.startswith("theory") and "theory_kernels" in t:
            note = (f"of which the radial kernels {t['theory_kernels']:.2f} s, built while the run waited for "
                    "Q, U (the simulate row's wait is shorter by as much)")
        if base and label == "stacks":
            n = sum(s["n_points"] for s in summary["stacks"].values())
            extra = base["interp_per_point"][0] * n
            note = (f"get_interp_val loop {1e3 * base['interp_per_point'][0]:.1f} ms/point x {n} points "
                    f"= {extra:.0f} s (from {base['interp_sample']}) -> {extra / v:.0f}x slower")
            if "stacks_neighbour_background" in t:
                note += (f"; the neighbour-method stacks ran on one thread beside the critical points, "
                         f"{t['stacks_neighbour_background']:.2f} s")
        print(f"{label:38s} {v:8.2f} {tgt:>8s}  {note}")
    other = sorted(set(t) - {s for _, steps, _ in BUDGET for s in steps}
                   - {"write_sky_background", "stacks_neighbour_background", "write_points_background",
                      "polarization_background"})
    for s in other:
        print(f"{s:38s} {t[s]:8.2f}")
    total_target = {1024: "<= 30", 2048: "<= 180"}.get(args.nside, "")
    mem_target = {1024: "<= 4", 2048: "<= 12"}.get(args.nside, "")
    path = sum(v for k, v in t.items() if not k.endswith("_background"))
    print(f"{'total wall, cold process':38s} {wall:8.2f} {total_target:>8s}  (steps on the critical path {path:.2f} s)")
    print(f"{'peak memory (GB)':38s} {peak:8.2f} {mem_target:>8s}")
    print(f"{'threads':38s} {args.threads:8d}")
    pts = summary["points"]
    print(f"points: {pts.get('saddle')} saddles, Euler {pts.get('euler')}; stacked "
          + ", ".join(f"{k} {s['n_points']}" for k, s in summary["stacks"].items()))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nside", type=int, default=1024)
    p.add_argument("--fwhm-arcmin", type=float, default=10.0)
    p.add_argument("--lmax", type=int, default=None)
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--map-only", action="store_true", help="also run on the sky's maps without a_lm")
    p.add_argument("--sample", type=int, default=100, help="points in the get_interp_val baseline")
    p.add_argument("--out", default=None, help="keep the run folders here (default: a temporary folder)")
    args = p.parse_args()
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-run-"))
    try:
        print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
        wall, summary, peak = run_job(args, root / "run")
        res = subprocess.run([sys.executable, "-c", BASELINES, str(root / "run"), str(args.threads),
                              str(args.sample), "1" if args.map_only else "0"],
                             capture_output=True, text=True, env=env(args))
        if res.returncode:
            sys.exit(f"the baselines failed:\n{res.stderr}")
        base = json.loads(res.stdout.strip().splitlines()[-1])
        table(f"saddlestack run, Nside {args.nside}, {args.fwhm_arcmin:g}' beam, "
              f"lmax {summary['band_limit']['lmax']}", wall, summary, peak, args, base)
        if args.map_only:
            wall2, summary2, peak2 = run_job(args, root / "maps-only", sky=root / "run" / "sky-maps-only.fits")
            table("the same sky as maps only (the analysis comes first)", wall2, summary2, peak2, args, base)
        print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    finally:
        if not args.out:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
