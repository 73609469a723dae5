"""Ensembles: executors agree bit for bit, faults lose nothing, resume is exact, covariances are right.

All at Nside 32 with a 4° beam and 12° patches (~0.3 s per simulation on one thread).
Every process runs with SADDLESTACK_THREADS=1, so a simulation is the same computation in
the test process, in a process pool and on a Dask worker: results are compared bit for bit.
"""
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

import saddlestack as ss
from saddlestack import cli, ensemble
from saddlestack.fourier_bessel import radial_profile

# the CLI's unit conversions, so that the CLI's task is this one to the last bit
TASK = ensemble.StackTask(nside=32, fwhm=240 / cli.ARCMIN, size=12 / cli.DEG, npix=12, nbins=6)
CLI_ARGS = ["--nside", "32", "--fwhm-arcmin", "240", "--size-deg", "12", "--npix", "12", "--nbins", "6"]
ROOT, N = 7, 6


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    mp = pytest.MonkeyPatch()
    mp.setenv("SADDLESTACK_THREADS", "1")  # inherited by pool processes and Dask workers
    yield
    mp.undo()


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return out, ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), out_dir=out, progress=False)


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    with distributed.Client(cluster) as c:
        yield c
    cluster.close()


def assert_same(a, b):
    """Bit-for-bit equal aggregates."""
    assert a.n_sims == b.n_sims and a.vector_keys == b.vector_keys
    assert a.mean.keys() == b.mean.keys()
    for key in a.mean:
        np.testing.assert_array_equal(a.mean[key], b.mean[key], err_msg=key)
        np.testing.assert_array_equal(a.variance[key], b.variance[key], err_msg=key)
    np.testing.assert_array_equal(a.covariance, b.covariance)
    assert a.n_points == b.n_points
    for kind in a.hits:
        np.testing.assert_array_equal(a.hits[kind], b.hits[kind])


def kill_when_started(out, pid, n_files=1, timeout=120):
    """Kill ``pid`` with SIGKILL once ``n_files`` simulations are on disk (the others are in flight)."""
    def watch():
        t0 = time.monotonic()
        while len(list(out.glob("sim-*.npz"))) < n_files and time.monotonic() - t0 < timeout:
            time.sleep(0.02)
        os.kill(pid, signal.SIGKILL)
        thread.files_at_kill = len(list(out.glob("sim-*.npz")))

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def load(out, i):
    with np.load(out / ensemble.FILE_PATTERN.format(index=i)) as npz:
        return {k: npz[k] for k in npz.files}


def files_once(out, n):
    names = sorted(p.name for p in out.iterdir() if p.name.startswith(("sim-", ".sim-")))
    assert names == [ensemble.FILE_PATTERN.format(index=i) for i in range(n)]


# -- the task and its aggregates -----------------------------------------------------------------
def test_serial_ensemble_aggregates_are_the_files_statistics(serial):
    """Streaming Welford aggregates equal numpy's batch statistics of the per-sim files, and the
    profiles are the independent radial_profile / m = 2 projections of the stored images."""
    out, res = serial
    assert res.meta["computed"] == list(range(N)) and res.n_sims == N
    loaded = [load(out, i) for i in range(N)]
    for key in ("saddle/T", "max/Qr", "profile/min/T_m0"):
        cube = np.stack([f[key] for f in loaded])
        # summation order differs (Welford vs numpy's pairwise sums): ~1e-16 relative per step
        np.testing.assert_allclose(res.mean[key], cube.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(res.variance[key], cube.var(0, ddof=1), rtol=1e-10, atol=1e-12)
    vec = np.stack([np.concatenate([f[k] for k in res.vector_keys]) for f in loaded])
    np.testing.assert_allclose(res.covariance, np.cov(vec, rowvar=False), rtol=1e-9, atol=1e-12)
    st = res.mean_stack("saddle")
    for f in loaded:
        _, t0 = radial_profile(f["max/T"], st.x, st.y, TASK.nbins)
        np.testing.assert_allclose(f["profile/max/T_m0"], t0, rtol=1e-12, atol=1e-12)
        # m = 2 cos part by direct quadrature of the image on the stack grid is a cruder
        # estimate (bins, not circles): only its sign pattern is pinned, at the outer bins
        r, psi = st.radius(), st.azimuth()
        ring = (r > 0.5 * st.size / 2) & (r < st.size / 2)
        direct = 2 * np.mean(f["saddle/Qr"][ring] * np.cos(2 * psi[ring]))
        prof = f["profile/saddle/Qr_m2c"][TASK.nbins // 2:].mean()
        assert np.sign(direct) == np.sign(prof)
    assert res.mean_stack("max").n_points == sum(int(f["max/n_points"]) for f in loaded)
    assert res.cross_covariance("saddle", "max").shape == (5 * TASK.nbins, 3 * TASK.nbins)
    assert res.hartlap == 0.0  # 66 entries, 6 simulations: not invertible, and said so
    with pytest.raises(ss.InputError, match="needs more than 68 simulations"):
        res.precision()


def test_bad_inputs_are_refused(tmp_path):
    with pytest.raises(ss.InputError, match="kinds"):
        replace(TASK, kinds=("saddle", "bump"))
    with pytest.raises(ss.InputError, match="nbins"):
        replace(TASK, nbins=1)
    with pytest.raises(ss.InputError, match="unknown reduction"):
        replace(TASK, reductions=("profiles", "nope"))
    with pytest.raises(ss.InputError, match="SeedSequence"):
        ensemble.run(TASK, [1, 2], out_dir=tmp_path, progress=False)
    assert cli.main(["ensemble", "--nsims", "1", "--serial", "--out", str(tmp_path / "x")] + CLI_ARGS) == 2
    assert cli.main(["ensemble", "--nsims", "4", "--kinds", "saddle,bump", "--out", str(tmp_path / "x")]
                    + CLI_ARGS) == 2


def fake_alpha(task, sky, stacks):
    """A stand-in α fitter (module level, so picklable): α̂ = 1e-3 × the T stack's centre value."""
    st = stacks["max"]
    return {"alpha/max/mean": 1e-3 * float(st["T"][5, 5]), "alpha/max/std": 0.05}


def test_alpha_reduction_plugs_in(tmp_path):
    task = replace(TASK, kinds=("max",), fields=("T",), reductions=("profiles", fake_alpha))
    res = ensemble.run(task, ensemble.spawn_seeds(3, 4), out_dir=tmp_path, progress=False)
    hat = np.array([1e-3 * load(tmp_path, i)["max/T"][5, 5]
                    for i in range(4)])
    a = res.alpha["max"]
    assert a["mean"] == pytest.approx(hat.mean(), rel=1e-12)
    assert a["std"] == pytest.approx(hat.std(ddof=1), rel=1e-10)
    assert a["coverage_68"] == pytest.approx(np.mean(np.abs(hat - task.alpha) <= 0.05))
    assert res.params["reductions"][1].endswith("test_ensemble:fake_alpha")


def test_real_alpha_fits_are_the_direct_fits(tmp_path):
    """The "alpha" reduction is birefringence.fit_alpha on the simulation's own stacks."""
    from saddlestack import birefringence

    task = replace(TASK, alpha=np.radians(5.0), pol_noise=20.0, kinds=("saddle",), fields=("Qr", "Ur"),
                   reductions=("alpha",))
    seeds = ensemble.spawn_seeds(11, 2)
    res = ensemble.run(task, seeds, out_dir=tmp_path, progress=False)
    direct = []
    for seed in seeds:
        sky, stacks = task.simulate_and_stack(seed)
        direct.append(birefringence.fit_alpha(stacks["saddle"], task.spectra(), noise=task.pol_noise).mean)
    # same skies, same stacks, same fit: only the float reduction order of the mean differs
    assert res.alpha["saddle"]["mean"] == pytest.approx(np.mean(direct), rel=1e-12)
    assert np.all(np.isfinite(direct))


def test_birefringence_reduction_gives_the_alpha_covariance(tmp_path):
    """birefringence.ensemble_reduction: per-kind α̂ and compressed vectors; the aggregate's
    alpha_covariance and ensemble.collect against the same numbers read from the files."""
    from saddlestack import birefringence

    task = replace(TASK, alpha=np.radians(5.0), pol_noise=20.0, kinds=("saddle", "max", "min"),
                   fields=("Qr", "Ur"), reductions=(birefringence.ensemble_reduction,))
    n = 7
    res = ensemble.run(task, ensemble.spawn_seeds(13, n), out_dir=tmp_path, progress=False)
    hats = np.array([[load(tmp_path, i)[f"alpha/{k}/mean"] for k in task.kinds] for i in range(n)])
    assert res.alpha_kinds == task.kinds
    np.testing.assert_allclose(res.alpha_covariance, np.cov(hats, rowvar=False), rtol=1e-10)
    vectors = ensemble.collect(tmp_path, n)
    assert vectors.shape == (n, res.covariance.shape[0])
    np.testing.assert_allclose(res.covariance, np.cov(vectors, rowvar=False), rtol=1e-9, atol=1e-12)
    # the compressed vector is birefringence.compress of the simulation's own stack
    _, stacks = task.simulate_and_stack(ensemble.spawn_seeds(13, n)[0])
    np.testing.assert_allclose(load(tmp_path, 0)["profile/max/compressed"],
                               birefringence.compress(stacks["max"], n_bins=task.nbins, r_max=0.5 * task.size),
                               rtol=1e-12)


# -- resume, corruption, refusal -----------------------------------------------------------------
def test_interrupted_cli_run_resumed_equals_uninterrupted(serial, tmp_path):
    """A real `saddlestack ensemble` process is stopped with SIGTERM after 2 simulations;
    resuming gives the uninterrupted aggregate bit for bit."""
    out = tmp_path / "cli"
    proc = subprocess.Popen([sys.executable, "-m", "saddlestack", "ensemble", "--nsims", str(N), "--seed",
                             str(ROOT), "--serial", "-q", "--out", str(out)] + CLI_ARGS,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while len(list((out / "sims").glob("sim-*.npz"))) < 2 and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err  # failed during the run, as the CLI's exit codes say
    assert "Terminated" in err
    done = sorted(p.name for p in (out / "sims").iterdir() if p.name.startswith(("sim-", ".sim-")))
    assert 2 <= len(done) < N and not any(n.startswith(".") for n in done)
    res = ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), out_dir=out / "sims", progress=False)
    assert len(res.meta["reused"]) == len(done) and len(res.meta["computed"]) == N - len(done)
    assert_same(res, serial[1])
    # and the CLI on the finished folder reuses everything and writes its products
    assert cli.main(["ensemble", "--nsims", str(N), "--seed", str(ROOT), "--serial", "-q", "--out", str(out)]
                    + CLI_ARGS) == 0
    for name in ("ensemble.json", "covariance.fits", "correlation.png", "stack-mean-saddle.fits"):
        assert (out / name).exists()
    mean = ss.Stack.load(out / "stack-mean-saddle.fits")
    np.testing.assert_array_equal(mean["Qr"], serial[1].mean["saddle/Qr"])


def test_corrupt_files_are_recomputed(serial, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(serial[0], out)
    truncated = out / ensemble.FILE_PATTERN.format(index=2)
    truncated.write_bytes(truncated.read_bytes()[:1000])  # half-written
    tampered = out / ensemble.FILE_PATTERN.format(index=4)  # a valid file whose content changed
    with np.load(tampered) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["saddle/T"] = arrays["saddle/T"] + 1e-9
    with open(tampered, "wb") as fh:
        np.savez(fh, **arrays)
    (out / ".sim-00001.npz.abc.npz").write_bytes(b"left by a killed writer")
    res = ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), out_dir=out, progress=False)
    assert res.meta["corrupt"] == [2, 4] and res.meta["computed"] == [2, 4]
    assert not (out / ".sim-00001.npz.abc.npz").exists()
    assert_same(res, serial[1])


def test_other_parameters_or_seeds_are_refused(serial):
    out = serial[0]
    before = sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir())
    with pytest.raises(ss.InputError, match=r"other parameters \(fwhm: .*; nside: 32 there, 64 here\)"):
        ensemble.run(replace(TASK, nside=64, fwhm=2 * TASK.fwhm), ensemble.spawn_seeds(ROOT, N), out_dir=out,
                     progress=False)
    with pytest.raises(ss.InputError, match="another root seed"):
        ensemble.run(TASK, ensemble.spawn_seeds(ROOT + 1, N), out_dir=out, progress=False)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in out.iterdir()) == before  # nothing touched


# -- executors and faults ------------------------------------------------------------------------
def test_process_pool_survives_a_killed_worker(serial, tmp_path):
    """SIGKILL one process of a process pool mid-run: the pool breaks, a new one finishes the
    missing indices, each index is written once, and the aggregate is the serial one."""
    # spawn, not fork: the test process already runs OpenMP (numba, ducc0), which fork would break
    pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"))
    pool.submit(int, 0).result()  # start the processes so their pids exist
    victim = next(iter(pool._processes))
    watcher = kill_when_started(tmp_path, victim)
    try:
        res = ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), executor=pool, out_dir=tmp_path, progress=False)
    finally:
        pool.shutdown(wait=False)
    watcher.join()
    assert watcher.files_at_kill < N  # the worker died in the middle of the run
    assert res.meta["computed"] == list(range(N))
    files_once(tmp_path, N)
    assert_same(res, serial[1])


def test_dask_cluster_equals_serial(serial, client, tmp_path):
    res = ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), executor=client, out_dir=tmp_path, progress=False)
    assert_same(res, serial[1])  # bit for bit: same code, one thread, index-ordered aggregation
    files_once(tmp_path, N)


def test_dask_workers_computing_their_own_spectra_equal_serial(serial, client, tmp_path):
    """Workers that run CAMB themselves (an empty spectra cache, nothing memoised) under Dask's
    OMP_NUM_THREADS=1: the same aggregates bit for bit. CAMB's EE and BB once depended on its
    OpenMP thread count, so such workers stacked other Q, U than the serial run (CI, stop 37)."""
    def own_spectra(cache):
        os.environ["SADDLESTACK_CACHE"] = cache
        ensemble._SPECTRA_CACHE.clear()

    old = os.environ["SADDLESTACK_CACHE"]
    client.run(own_spectra, str(tmp_path / "camb"))
    try:
        res = ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), executor=client, out_dir=tmp_path / "run",
                           progress=False)
    finally:
        client.run(own_spectra, old)
    assert list((tmp_path / "camb").glob("camb-scalar-*.npz"))  # the workers did compute them
    assert_same(res, serial[1])


def test_dask_survives_a_killed_worker(serial, client, tmp_path):
    pid = next(iter(client.run(os.getpid).values()))
    watcher = kill_when_started(tmp_path, pid)
    res = ensemble.run(TASK, ensemble.spawn_seeds(ROOT, N), executor=client, out_dir=tmp_path, progress=False)
    watcher.join()
    assert watcher.files_at_kill < N  # the worker died in the middle of the run
    assert res.meta["computed"] == list(range(N))
    files_once(tmp_path, N)
    assert_same(res, serial[1])


# -- the covariance against an independent estimate ----------------------------------------------
def test_profile_covariance_matches_an_independent_ensemble(client, tmp_path):
    """Covariance of the T radial profile of hot-spot stacks: the ensemble's (Welford, root 11)
    against a brute-force pair-difference estimate Σ (d_2k − d_2k+1)(…)ᵀ / 2M on an independent
    ensemble (root 12), its profiles recomputed from the stored images by radial_profile.

    Threshold: for Gaussian profiles ln σ̂² scatters by √(2/ν) (ν = N − 1 for the ensemble,
    M for the pair estimate), so each bin's log ratio is compared with 4 of its standard
    deviations (a correct code fails with probability < 1e-3 over the 6 bins). Correlations of
    neighbouring bins: Fisher z = atanh ρ̂ scatters by 1/√(ν − 2), compared at 4σ too.
    """
    n = 40
    task = replace(TASK, kinds=("max",), fields=("T",))
    a = ensemble.run(task, ensemble.spawn_seeds(11, n), executor=client, out_dir=tmp_path / "a", progress=False)
    ensemble.run(task, ensemble.spawn_seeds(12, n), executor=client, out_dir=tmp_path / "b", progress=False)
    st = a.mean_stack("max")
    prof = np.stack([radial_profile(load(tmp_path / "b", i)["max/T"],
                                    st.x, st.y, task.nbins)[1] for i in range(n)])
    diff = prof[0::2] - prof[1::2]
    m = diff.shape[0]
    cov_b = diff.T @ diff / (2 * m)
    cov_a = a.cross_covariance("max", "max")[: task.nbins, : task.nbins]  # the T_m0 block
    assert a.vector_keys[0] == "profile/max/T_m0"
    z = np.log(np.diag(cov_a) / np.diag(cov_b)) / np.sqrt(2 / (n - 1) + 2 / m)
    assert np.all(np.abs(z) < 4), z
    rho = lambda c: np.diag(c, 1) / np.sqrt(np.diag(c)[:-1] * np.diag(c)[1:])  # noqa: E731
    zr = (np.arctanh(rho(cov_a)) - np.arctanh(rho(cov_b))) / np.sqrt(1 / (n - 3) + 1 / (m - 2))
    assert np.all(np.abs(zr) < 4), zr
    # Not a degenerate comparison: neighbouring bins of a 4° beam at 1° spacing are strongly
    # correlated. One ρ̂ from 40 sims scatters by ~(1 − ρ²)/√40 ≈ 0.1, so the guard is on the
    # mean of the 5 neighbouring pairs (0.73 on this ensemble), not on each pair.
    assert rho(cov_a).mean() > 0.5
