"""Ensemble throughput: simulations per minute, serial vs a 2-process pool vs a 2-worker Dask LocalCluster.

    python benchmarks/bench_ensemble.py                       # Nside 256 and 1024, 6 simulations each
    python benchmarks/bench_ensemble.py --nside 256 --nsims 4

Each executor runs the same StackTask (10' beam at Nside >= 512, else 2.5 pixels; 4° patch,
80 bins; saddles, maxima, minima) on fresh seeds; every worker gets SADDLESTACK_THREADS=1,
and the serial baseline too, so the ratios measure the parallelism of the executors. Pool and
cluster start-up (process spawn, imports) are timed separately and not counted in the
throughput. The peak resident memory of one simulation per worker process is reported
(ru_maxrss of the process that ran it). Ratios are against the serial run of the same Nside,
measured in this run.
"""
from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

os.environ["SADDLESTACK_THREADS"] = "1"

import healpy as hp  # noqa: E402

from saddlestack import ensemble  # noqa: E402


def task_for(nside: int) -> ensemble.StackTask:
    fwhm = math.radians(10 / 60) if nside >= 512 else 2.5 * hp.nside2resol(nside)
    return ensemble.StackTask(nside=nside, fwhm=fwhm, size=math.radians(4), npix=80)


def timed(task, seeds, executor, tmp):
    t0 = time.perf_counter()
    res = ensemble.run(task, seeds, executor=executor, out_dir=tmp, progress=False)
    return time.perf_counter() - t0, res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nside", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--nsims", type=int, nargs="+", default=[6],
                    help="simulations per executor: one number, or one per --nside")
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()

    rows = []
    nsims = dict(zip(args.nside, args.nsims if len(args.nsims) == len(args.nside) else args.nsims * len(args.nside)))
    for nside in args.nside:
        task = task_for(nside)
        ensemble.run(task, ensemble.spawn_seeds(999, 1), out_dir=tempfile.mkdtemp(), progress=False)  # warm caches
        root = 1000 * nside
        results = {}
        with tempfile.TemporaryDirectory() as tmp:
            dt, res = timed(task, ensemble.spawn_seeds(root + 1, nsims[nside]), None, f"{tmp}/serial")
            results["serial"] = (dt, 0.0, res)
            t0 = time.perf_counter()
            pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"))
            list(pool.map(int, range(2)))
            start = time.perf_counter() - t0
            dt, res = timed(task, ensemble.spawn_seeds(root + 2, nsims[nside]), pool, f"{tmp}/pool")
            pool.shutdown()
            results["2-process pool"] = (dt, start, res)
            print(f"nside {nside}: serial {results['serial'][0]:.1f} s, 2-process pool {dt:.1f} s "
                  f"for {nsims[nside]} simulations", flush=True)
            if not args.no_dask:
                from dask.distributed import Client, LocalCluster

                t0 = time.perf_counter()
                cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
                client = Client(cluster)
                start = time.perf_counter() - t0
                dt, res = timed(task, ensemble.spawn_seeds(root + 3, nsims[nside]), client, f"{tmp}/dask")
                client.close()
                cluster.close()
                results["2-worker LocalCluster"] = (dt, start, res)
        base = results["serial"][0]
        for name, (dt, start, res) in results.items():
            rows.append((nside, name, nsims[nside] / dt * 60, base / dt, start, res.meta["peak_rss_mb_max"],
                         res.meta["seconds_per_sim_mean"]))
        print(f"nside {nside}: lmax {task.lmax}, points per sky "
              + ", ".join(f"{k} {v / nsims[nside]:.0f}" for k, v in results["serial"][2].n_points.items()), flush=True)

    print(f"\n{'nside':>6} {'executor':<22} {'sims/min':>9} {'vs serial':>10} {'start-up s':>11} "
          f"{'peak MB/worker':>15} {'s/sim in worker':>16}")
    for nside, name, rate, ratio, start, peak, per in rows:
        print(f"{nside:>6} {name:<22} {rate:>9.2f} {ratio:>10.2f} {start:>11.1f} {peak:>15.0f} {per:>16.2f}")
    print(f"\n{os.cpu_count()} cores; SADDLESTACK_THREADS=1 everywhere; simulations per executor {nsims}")


if __name__ == "__main__":
    main()
