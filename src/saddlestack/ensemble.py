"""Ensembles of simulated skies over any executor: per-simulation files, resume, streaming aggregates.

One simulation is a :class:`StackTask` called with a seed: simulate a sky (µK) → exact
(Newton-refined) critical points → stacks on saddles (oriented, Hessian frame) and on
maxima / minima (random orientations) → reductions (compressed radial profiles; α fits
plug in here, see :data:`REDUCTIONS`). :func:`run` maps the task over seeds spawned from one
root (``numpy.random.SeedSequence(root).spawn(n)``), so simulation ``i`` depends only on
(root, i), never on the executor, the number of workers, their order or retries.

Executors follow emcee's pattern: the module never imports a cluster library. ``executor``
is None (serial, in this process), an int N (an embedded
:class:`concurrent.futures.ProcessPoolExecutor` of N processes, owned by :func:`run`), or
any object with ``.submit`` (a ``concurrent.futures`` executor, a ``dask.distributed.Client``
or ``client.get_executor()``) or only ``.map`` (emcee-style pools).

Files. The driver (never a worker, so workers need no shared disk) writes ``sim-%05d.npz``
atomically as each simulation finishes. Besides the arrays it holds a JSON header: the
task's parameters, the seed (entropy, spawn key), the package version and a SHA-256
checksum of the arrays. On resume a file counts as done only if it reads, its checksum
matches and its parameters and seed are this run's; a corrupt or half-written file is
recomputed, a folder made with other parameters is refused (:class:`InputError`).

Faults. With Dask, a killed worker loses only its running task, which the scheduler reruns
(``retries`` also covers exceptions). A process pool breaks as a whole when one of its
processes dies (``BrokenProcessPool``): :func:`run` keeps every finished result, starts a
new pool and resubmits the indices still missing, at most ``retries`` times per index.
Each index is written exactly once per run.

Aggregation (:func:`aggregate`) streams over the files in index order with Welford's
updates, so it holds one simulation at a time and its result does not depend on the order
in which the simulations finished.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import math
import os
import resource
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ._atomic import atomic_path
from .errors import InputError

__all__ = ["StackTask", "EnsembleResult", "run", "aggregate", "spawn_seeds", "REDUCTIONS",
           "profile_reduction", "alpha_reduction", "write_covariance", "collect", "FILE_PATTERN"]

log = logging.getLogger(__name__)

KINDS = ("saddle", "max", "min")
STACK_FIELDS = ("T", "Q", "U", "Qr", "Ur")
FILE_PATTERN = "sim-{index:05d}.npz"
MANIFEST = "ensemble-task.json"
FORMAT = "saddlestack-ensemble-sim/1"


# -- reductions ----------------------------------------------------------------------------------
def profile_reduction(task: "StackTask", sky, stacks: dict) -> dict:
    """Compressed data vector (µK): radial profiles of the azimuthal modes that carry the signal.

    ``nbins`` radial bins of equal width out to half the patch side (circle averages of the
    cubic interpolant, :func:`saddlestack.fourier_bessel.azimuthal_modes`). With
    f(r, ψ) = Σ_m f_m(r) e^{imψ} for a real image, the m = 2 cos / sin parts are
    2 Re f_2 and −2 Im f_2.

    * saddles (oriented): ``T_m0``, ``Qr_m2c``, ``Qr_m2s``, ``Ur_m2c``, ``Ur_m2s``
    * maxima, minima (random orientations): ``T_m0``, ``Qr_m0``, ``Ur_m0``

    Keys are ``profile/<kind>/<name>``; every ``profile/`` key enters the covariance of
    :class:`EnsembleResult`, in the order returned. Fields not stacked are skipped.
    """
    from .fourier_bessel import azimuthal_modes

    out = {}
    for kind, st in stacks.items():
        wanted = [("T", 0)] + ([("Qr", 2), ("Ur", 2)] if kind == "saddle" else [("Qr", 0), ("Ur", 0)])
        for name, m in wanted:
            if name not in st.images:
                continue
            _, modes = azimuthal_modes(st[name], st.x, st.y, m_max=m, nr=task.nbins)
            if m == 0:
                out[f"profile/{kind}/{name}_m0"] = modes[:, 0].real.copy()
            else:
                f_m = modes[:, m + m]
                out[f"profile/{kind}/{name}_m{m}c"] = 2 * f_m.real
                out[f"profile/{kind}/{name}_m{m}s"] = -2 * f_m.imag
    return out


def run_profile_reduction(task: "StackTask", sky, stacks: dict) -> dict:
    """The data vector of ``saddlestack run``'s profile χ² (µK): for every stack,
    :func:`saddlestack.theory.compare.stack_profiles` with ``task.nbins`` bins, under keys
    ``profile/<kind>/<name>`` in the order that function returns. With ``spots=True`` in the
    task these are the run's own selections, so their covariance is that of the run's profiles."""
    from .theory.compare import stack_profiles

    out = {}
    for kind, st in stacks.items():
        for name, v in stack_profiles(st.images, st.x, st.y, kind=kind, point_field="T", nbins=task.nbins).items():
            out[f"profile/{kind}/{name}"] = v
    return out


def alpha_reduction(task: "StackTask", sky, stacks: dict) -> dict:
    """α̂ (radians) of every stack: the place where :mod:`saddlestack.birefringence` plugs in.

    Calls ``saddlestack.birefringence.fit_alpha(stack, spectra, noise=task.pol_noise)`` (issue
    12's API, un-rotated spectra, noise in µK·arcmin) on each stack and returns
    ``alpha/<kind>/mean`` and ``alpha/<kind>/std``, the posterior mean and standard deviation.
    :class:`EnsembleResult` turns these keys into the α̂ distribution (mean, scatter, mean σ,
    68% coverage of the true ``task.alpha``). Another fitter plugs in the same way: any
    picklable ``f(task, sky, stacks) -> {"alpha/<kind>/mean": ..., "alpha/<kind>/std": ...}``
    in ``StackTask.reductions``.
    """
    birefringence = _birefringence()
    spec = task.spectra()
    out = {}
    for kind, st in stacks.items():
        post = birefringence.fit_alpha(st, spec, noise=task.pol_noise)
        out[f"alpha/{kind}/mean"] = float(post.mean)
        out[f"alpha/{kind}/std"] = float(post.std)
    return out


def _birefringence():
    try:
        from . import birefringence
    except ImportError:
        raise InputError("the 'alpha' reduction needs saddlestack.birefringence (fit_alpha), which this "
                         "installation does not have") from None
    return birefringence


#: Reductions by name. A task's ``reductions`` holds names from here or picklable callables
#: ``f(task, sky, stacks: dict kind -> Stack) -> dict key -> array`` (module-level functions,
#: so that workers can import them). Keys starting with ``profile/`` form the data vector,
#: ``alpha/<kind>/mean`` and ``alpha/<kind>/std`` the α̂ distribution; every key is averaged.
REDUCTIONS: dict[str, Callable] = {"profiles": profile_reduction, "alpha": alpha_reduction,
                                   "run_profiles": run_profile_reduction}


# -- the task ------------------------------------------------------------------------------------
_SPECTRA_CACHE: dict = {}


@dataclass(frozen=True)
class StackTask:
    """One simulation of an ensemble (radians, µK, µK·arcmin); call it with a seed.

    Parameters
    ----------
    mode : {"scalar", "vector", "tensor"}
    nside : int
    fwhm : float
        Beam FWHM, radians.
    alpha : float
        Birefringence angle, radians.
    pol_noise : float
        White Q/U noise, µK·arcmin.
    lmax : int, optional
        Band limit; None takes :func:`saddlestack.spectra.default_lmax` (stored resolved).
    kinds : tuple of {"saddle", "max", "min"}
        Saddles are stacked in their Hessian frames, maxima and minima with random
        orientations; all from the exact (``refine=True``) or grid catalogue of T.
    fields : tuple of str
        Stacked fields, from T, Q, U, Qr, Ur.
    size : float
        Patch side, radians.
    npix : int
        Bins per side.
    refine : bool
        Newton-refined critical points (True) or the paper's grid catalogue.
    nbins : int
        Radial bins of the compressed profiles.
    reductions : tuple
        Names in :data:`REDUCTIONS` or picklable callables (see there).
    spots : bool
        Stack only the maxima above and minima below the thresholds of
        :data:`saddlestack.theory.SPOT_THRESHOLDS` (ν > 0, ν < 0), as ``saddlestack run`` does;
        False (default) stacks them all.
    """

    mode: str = "scalar"
    nside: int = 1024
    fwhm: float = math.radians(10.0 / 60.0)
    alpha: float = 0.0
    pol_noise: float = 0.0
    lmax: int | None = None
    kinds: tuple = KINDS
    fields: tuple = STACK_FIELDS
    size: float = math.radians(4.0)
    npix: int = 80
    refine: bool = True
    nbins: int = 15
    reductions: tuple = ("profiles",)
    spots: bool = False

    def __post_init__(self):
        from .errors import check_choice
        from .pipeline import MODES, check_patch, check_simulation
        from .spectra import default_lmax

        check_choice(self.mode, MODES, "mode")
        nside = check_simulation(nside=self.nside, fwhm=self.fwhm, alpha=self.alpha, pol_noise=self.pol_noise,
                                 lmax=self.lmax)
        check_patch(self.size, self.npix, nside)
        kinds = tuple(self.kinds)
        if not kinds or len(set(kinds)) != len(kinds) or not set(kinds) <= set(KINDS):
            raise InputError(f"kinds {kinds!r}: choose distinct kinds from {', '.join(KINDS)}")
        fields = tuple(self.fields)
        if not fields or len(set(fields)) != len(fields) or not set(fields) <= set(STACK_FIELDS):
            raise InputError(f"fields {fields!r}: choose distinct fields from {', '.join(STACK_FIELDS)}")
        if isinstance(self.nbins, bool) or int(self.nbins) != self.nbins or not 2 <= self.nbins <= self.npix:
            raise InputError(f"nbins {self.nbins!r}: the radial bins must be an integer in 2..npix ({self.npix})")
        reductions = tuple(self.reductions)
        for red in reductions:
            if isinstance(red, str):
                if red not in REDUCTIONS:
                    raise InputError(f"reductions: unknown reduction {red!r}; known: {', '.join(REDUCTIONS)}")
                if red == "alpha":
                    _birefringence()
            elif not callable(red):
                raise InputError(f"reductions: {red!r} is neither a name in REDUCTIONS nor a callable")
        lmax = int(self.lmax) if self.lmax is not None else default_lmax(self.fwhm, nside)[0]
        for name, value in (("nside", nside), ("fwhm", float(self.fwhm)), ("alpha", float(self.alpha)),
                            ("pol_noise", float(self.pol_noise)), ("lmax", lmax), ("kinds", kinds),
                            ("fields", fields), ("size", float(self.size)), ("npix", int(self.npix)),
                            ("refine", bool(self.refine)), ("nbins", int(self.nbins)), ("reductions", reductions),
                            ("spots", bool(self.spots))):
            object.__setattr__(self, name, value)

    def params(self) -> dict:
        """The parameters as plain JSON values (callables as ``module:qualname``); stored in every file."""
        out = dataclasses.asdict(self)
        out["kinds"], out["fields"] = list(self.kinds), list(self.fields)
        out["reductions"] = [r if isinstance(r, str) else f"{r.__module__}:{r.__qualname__}" for r in self.reductions]
        return out

    def spectra(self):
        """Un-rotated CAMB spectra of ``mode`` to ``lmax`` (disk cache, and memoised per process)."""
        from .spectra import camb_spectra

        key = (self.mode, max(self.lmax, 2))
        if key not in _SPECTRA_CACHE:
            _SPECTRA_CACHE[key] = camb_spectra(self.mode, lmax=key[1])
        return _SPECTRA_CACHE[key]

    def simulate_and_stack(self, seed) -> tuple:
        """The sky of ``seed`` (a SeedSequence, or an int root) and its stacks, kind -> Stack."""
        from .critical import find_critical_points
        from .pipeline import simulate_with_derivatives
        from .stacking import stack

        seed = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        sky_seed, orient_seed = (_child(seed, k) for k in range(2))
        sky, derivs = simulate_with_derivatives(self.spectra(), self.nside, fwhm=self.fwhm,
                                                rng=np.random.default_rng(sky_seed), lmax=self.lmax, alpha=self.alpha,
                                                pol_noise=self.pol_noise)
        points = find_critical_points(sky, field="T", refine=self.refine, derivs=derivs)
        del derivs
        stacks = {}
        for k, kind in enumerate(self.kinds):
            kw = {}
            if kind != "saddle":
                kw = dict(orientation="random", rng=np.random.default_rng(_child(orient_seed, k)))
            if self.spots and kind != "saddle":
                from .theory import select_spots

                pts = select_spots(points, kind)
            else:
                pts = points.select(kind)
            stacks[kind] = stack(sky, pts, size=self.size, npix=self.npix, fields=self.fields, **kw)
        return sky, stacks

    def __call__(self, seed) -> dict[str, np.ndarray]:
        """Run one simulation; ``seed`` is a SeedSequence (or an int root). Returns plain arrays:
        ``<kind>/<field>`` mean images (npix, npix) µK, ``<kind>/hits``, ``<kind>/n_points``,
        the reductions' keys, and ``_peak_rss_mb``, ``_seconds`` (not averaged)."""
        t0 = time.perf_counter()
        sky, stacks = self.simulate_and_stack(seed)
        out: dict[str, Any] = {}
        for kind, st in stacks.items():
            for f in self.fields:
                out[f"{kind}/{f}"] = st[f]
            out[f"{kind}/hits"] = st.hits
            out[f"{kind}/n_points"] = np.array(st.n_points)
        for red in self.reductions:
            fn = REDUCTIONS[red] if isinstance(red, str) else red
            for key, value in fn(self, sky, stacks).items():
                if key in out:
                    raise InputError(f"reduction {red!r} returned the key {key!r}, which is already taken")
                out[key] = np.asarray(value, dtype=np.float64)
        del sky, stacks
        out["_peak_rss_mb"] = np.array(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
        out["_seconds"] = np.array(time.perf_counter() - t0)
        return {k: np.asarray(v) for k, v in out.items()}


def _child(seed: np.random.SeedSequence, k: int) -> np.random.SeedSequence:
    """The k-th child of ``seed``, as ``seed.spawn`` would make it, without mutating ``seed``."""
    return np.random.SeedSequence(seed.entropy, spawn_key=tuple(seed.spawn_key) + (k,))


def spawn_seeds(root: int, n: int) -> list:
    """``numpy.random.SeedSequence(root).spawn(n)``: the seeds of an ensemble of n simulations."""
    if isinstance(root, bool) or not isinstance(root, (int, np.integer)) or root < 0:
        raise InputError(f"root seed {root!r}: must be a non-negative integer")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n {n!r}: the number of simulations must be a positive integer")
    return np.random.SeedSequence(int(root)).spawn(int(n))


def _seed_json(seed: np.random.SeedSequence) -> dict:
    return {"entropy": str(seed.entropy), "spawn_key": [int(k) for k in seed.spawn_key]}


# -- files ---------------------------------------------------------------------------------------
class _Corrupt(Exception):
    pass


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _write_sim(path: Path, header: dict, arrays: dict) -> None:
    header = dict(header, checksum=_checksum(arrays))
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, __header__=np.array(json.dumps(header)), **arrays)


def _read_sim(path: Path) -> tuple[dict, dict]:
    """(header, arrays) of a per-simulation file; :class:`_Corrupt` if it is not a complete one."""
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as npz:
            header = json.loads(str(npz["__header__"]))
            arrays = {k: npz[k] for k in npz.files if k != "__header__"}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise _Corrupt(f"unreadable ({type(exc).__name__}: {exc})") from None
    if header.get("format") != FORMAT:
        raise _Corrupt(f"not a {FORMAT} file")
    if header.get("checksum") != _checksum(arrays):
        raise _Corrupt("checksum mismatch")
    return header, arrays


def _same(a, b) -> bool:
    """Equal parameters; floats to 1e-12 relative, so 10′ typed in arcmin or in radians agree."""
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)
    return a == b


def _same_params(found, wanted) -> bool:
    return isinstance(found, dict) and found.keys() == wanted.keys() and all(
        _same(found[k], wanted[k]) for k in wanted)


def _mismatch(found: dict, wanted: dict) -> str:
    keys = sorted(set(found) | set(wanted))
    return "; ".join(f"{k}: {found.get(k)!r} there, {wanted.get(k)!r} here" for k in keys
                     if not _same(found.get(k), wanted.get(k)))


def _check_header(path: Path, header: dict, params: dict, seed, index: int) -> None:
    if not _same_params(header.get("params"), params):
        raise InputError(f"out_dir {path.parent} holds simulations made with other parameters ({path.name}: "
                         f"{_mismatch(header.get('params') or {}, params)}); use another folder")
    if header.get("seed") != _seed_json(seed) or header.get("index") != index:
        raise InputError(f"out_dir {path.parent} holds simulations made from another root seed ({path.name}: "
                         f"seed {header.get('seed')}, expected {_seed_json(seed)}); use another folder")


def _scan(out: Path, task: StackTask, seeds, resume: bool) -> tuple[set, list]:
    """Indices already done (verified) and indices whose files were corrupt (removed)."""
    params = task.params()
    manifest = out / MANIFEST
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())["params"]
        except (OSError, ValueError, KeyError):
            old = None
        if old is not None and not _same_params(old, params):
            raise InputError(f"out_dir {out} was made with other parameters ({_mismatch(old, params)}); "
                             "use another folder")
    for tmp in out.glob(".sim-*"):  # left by a driver killed in the middle of a write
        tmp.unlink(missing_ok=True)
    done, corrupt = set(), []
    for i, seed in enumerate(seeds):
        path = out / FILE_PATTERN.format(index=i)
        if not path.exists():
            continue
        try:
            header, _ = _read_sim(path)
        except _Corrupt as exc:
            log.warning("%s: %s; recomputing it", path, exc)
            path.unlink()
            corrupt.append(i)
            continue
        _check_header(path, header, params, seed, i)
        if resume:
            done.add(i)
    return done, corrupt


# -- running -------------------------------------------------------------------------------------
def _worker_init(threads: int) -> None:
    os.environ.setdefault("SADDLESTACK_THREADS", str(threads))


def _process_pool(n: int, *, like: cf.ProcessPoolExecutor | None = None) -> cf.ProcessPoolExecutor:
    if like is not None:  # a replacement for a broken pool, with the same settings
        return cf.ProcessPoolExecutor(max_workers=getattr(like, "_max_workers", None),
                                      mp_context=getattr(like, "_mp_context", None),
                                      initializer=getattr(like, "_initializer", None),
                                      initargs=getattr(like, "_initargs", ()))
    import multiprocessing

    threads = max(1, (os.cpu_count() or 1) // n)
    return cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_worker_init, initargs=(threads,))


class _NoBar:
    def update(self, n=1):
        pass

    def close(self):
        pass


def _bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return _NoBar()
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return _NoBar()
    return tqdm(total=total, initial=initial, unit="sim", desc="ensemble", dynamic_ncols=True)


def _execute(task, seeds, missing, executor, save, retries: int) -> None:
    if executor is None:
        for i in missing:
            save(i, task(seeds[i]))
        return
    owned = None
    if isinstance(executor, (int, np.integer)) and not isinstance(executor, bool):
        if executor < 1:
            raise InputError(f"executor {executor}: the number of processes must be at least 1")
        executor = owned = _process_pool(int(executor))
    elif hasattr(executor, "get_executor"):  # a dask.distributed.Client
        executor = executor.get_executor(retries=retries, pure=False)
    try:
        if hasattr(executor, "submit"):
            _submit_loop(task, seeds, missing, executor, save, retries)
        elif hasattr(executor, "map"):
            for i, result in zip(missing, executor.map(task, [seeds[i] for i in missing])):
                save(i, result)
        else:
            raise InputError(f"executor {executor!r} has neither .submit nor .map")
    finally:
        if owned is not None:
            owned.shutdown(wait=True, cancel_futures=True)


def _submit_loop(task, seeds, missing, executor, save, retries: int) -> None:
    attempts = {i: 0 for i in missing}
    replacements = []
    try:
        pending = {executor.submit(task, seeds[i]): i for i in missing}
        while pending:
            done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            lost = []
            for fut in done:
                i = pending.pop(fut)
                exc = fut.exception()
                if isinstance(exc, cf.process.BrokenProcessPool):
                    lost.append(i)
                elif exc is not None:
                    for other in pending:
                        other.cancel()
                    exc.add_note(f"in simulation {i} of the ensemble")
                    raise exc
                else:
                    save(i, fut.result())
            if not lost:
                continue
            # one dead process breaks the whole pool: every future still pending fails too;
            # keep those that finished before the break, resubmit the rest to a new pool
            cf.wait(pending)
            for fut, i in pending.items():
                if fut.exception() is None:
                    save(i, fut.result())
                else:
                    lost.append(i)
            for i in lost:
                attempts[i] += 1
                if attempts[i] > retries:
                    raise RuntimeError(f"simulation {i} was lost {attempts[i]} times with its worker process "
                                       f"(retries={retries}); giving up")
            log.warning("a worker process died; resubmitting simulations %s to a new process pool", sorted(lost))
            executor = _process_pool(0, like=executor)
            replacements.append(executor)
            pending = {executor.submit(task, seeds[i]): i for i in sorted(lost)}
    finally:
        for ex in replacements:
            ex.shutdown(wait=True, cancel_futures=True)


def run(task: StackTask, seeds, *, executor=None, out_dir, resume: bool = True, progress: bool = True,
        retries: int = 3) -> "EnsembleResult":
    """Run ``task`` on every seed, writing one file per index into ``out_dir``; aggregate them.

    Parameters
    ----------
    task : StackTask
        Or any picklable callable ``task(seed) -> dict of arrays`` with a ``params()`` method.
    seeds : sequence of numpy.random.SeedSequence
        Usually :func:`spawn_seeds` (root, n); index i of the ensemble is ``seeds[i]``.
    executor : None, int or executor
        None: serial in this process. int N: an embedded process pool of N processes.
        Otherwise anything with ``.submit`` (concurrent.futures executors, a
        ``dask.distributed.Client`` — used through ``client.get_executor(retries=retries)`` —
        or its executor) or with ``.map``.
    out_dir : path
        Folder of the per-simulation files (created if needed).
    resume : bool
        Keep verified files of earlier runs (True) or recompute every index (False). A folder
        with files of other parameters or another root seed is refused either way.
    progress : bool
        tqdm bar of finished simulations with the estimated time to finish.
    retries : int
        Times a simulation may be lost with its worker before the run gives up.

    Returns
    -------
    EnsembleResult
        Aggregated over indices 0..len(seeds)−1 (also those of earlier runs); ``meta`` says
        which were computed now (``computed``), reused (``reused``) and found corrupt.
    """
    seeds = list(seeds)
    if not seeds or not all(isinstance(s, np.random.SeedSequence) for s in seeds):
        raise InputError("seeds must be a non-empty sequence of numpy.random.SeedSequence "
                         "(e.g. saddlestack.ensemble.spawn_seeds(root, n))")
    if isinstance(retries, bool) or int(retries) != retries or retries < 0:
        raise InputError(f"retries {retries!r}: must be a non-negative integer")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"out_dir {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    done, corrupt = _scan(out, task, seeds, resume)
    from . import __version__

    params = task.params()
    with atomic_path(out / MANIFEST) as tmp:
        tmp.write_text(json.dumps({"format": FORMAT, "params": params, "version": __version__}, indent=2) + "\n")
    missing = [i for i in range(len(seeds)) if i not in done]
    computed = []
    if missing:
        if hasattr(task, "spectra"):
            task.spectra()  # fill the CAMB disk cache once, before the workers read it
        bar = _bar(len(seeds), len(done), progress)

        def save(i, result):
            header = {"format": FORMAT, "index": i, "seed": _seed_json(seeds[i]), "params": params,
                      "version": __version__}
            if i in computed:
                raise RuntimeError(f"simulation {i} came back twice")  # never expected: each index once
            _write_sim(out / FILE_PATTERN.format(index=i), header, result)
            computed.append(i)
            bar.update(1)

        try:
            _execute(task, seeds, missing, executor, save, int(retries))
        finally:
            bar.close()
    result = aggregate(out, task=task, seeds=seeds)
    result.meta.update(computed=sorted(computed), reused=sorted(done), corrupt=corrupt)
    return result


# -- aggregation ---------------------------------------------------------------------------------
class _Welford:
    """Running mean and sum of squared deviations (elementwise, or the full outer product)."""

    def __init__(self, full: bool = False):
        self.n, self.mean, self.m2, self.full = 0, None, None, full

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        self.n += 1
        if self.mean is None:
            self.mean = x.copy()
            self.m2 = np.zeros((x.size, x.size) if self.full else x.shape)
            return
        delta = x - self.mean
        self.mean += delta / self.n
        self.m2 += np.outer(delta, x - self.mean) if self.full else delta * (x - self.mean)

    def variance(self) -> np.ndarray:
        return self.m2 / (self.n - 1) if self.n > 1 else np.full_like(self.m2, np.nan)


@dataclass(frozen=True, eq=False)
class EnsembleResult:
    """Aggregates of an ensemble (µK; α in radians).

    Attributes
    ----------
    params : dict
        The task's parameters.
    n_sims : int
    mean, variance : dict key -> ndarray
        Mean over simulations and sample variance (ddof = 1) of every per-simulation output
        (``<kind>/<field>`` images, ``profile/...`` profiles, ``alpha/...``, ...).
    hits : dict kind -> ndarray (npix, npix)
        Samples per bin summed over simulations.
    n_points : dict kind -> int
        Points stacked, summed over simulations.
    vector_keys : tuple of str
        The ``profile/`` keys, in the order they fill the data vector.
    vector_sizes : tuple of int
        Their lengths (``nbins`` for the built-in profiles).
    vector_mean : ndarray (D,)
    covariance : ndarray (D, D)
        Sample covariance (ddof = 1) of the data vector over simulations.
    meta : dict
        version, peak memory per worker (MB), seconds per simulation, computed/reused indices.
    alpha_covariance : ndarray (K, K) or None
        Sample covariance (ddof = 1) over simulations of the α̂ of each kind, in the order of
        :attr:`alpha_kinds` (radians²); None without an α reduction.
    alpha_kinds : tuple of str
    """

    params: dict
    n_sims: int
    mean: dict
    variance: dict
    hits: dict
    n_points: dict
    vector_keys: tuple
    vector_sizes: tuple
    vector_mean: np.ndarray
    covariance: np.ndarray
    meta: dict = field(default_factory=dict)
    alpha_covariance: np.ndarray | None = None
    alpha_kinds: tuple = ()

    @property
    def kinds(self) -> tuple:
        return tuple(self.params["kinds"])

    @property
    def r(self) -> np.ndarray:
        """Radial bin centres of the profiles, radians."""
        half, n = 0.5 * self.params["size"], self.params["nbins"]
        return (np.arange(n) + 0.5) * half / n

    @property
    def hartlap(self) -> float:
        """Hartlap factor (N − D − 2)/(N − 1) for the inverse covariance; 0 when N ≤ D + 2."""
        n, d = self.n_sims, len(self.vector_mean)
        return max((n - d - 2) / (n - 1), 0.0) if n > 1 else 0.0

    def precision(self) -> np.ndarray:
        """Hartlap-corrected inverse covariance of the data vector."""
        if self.hartlap <= 0:
            raise InputError(f"a precision matrix of {len(self.vector_mean)} entries needs more than "
                             f"{len(self.vector_mean) + 2} simulations, got {self.n_sims}")
        return self.hartlap * np.linalg.inv(self.covariance)

    @property
    def correlation(self) -> np.ndarray:
        sd = np.sqrt(np.diag(self.covariance))
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(np.outer(sd, sd) > 0, self.covariance / np.outer(sd, sd), 0.0)

    def slices(self) -> dict:
        """key -> slice of the data vector holding that profile."""
        stops = np.cumsum(self.vector_sizes)
        return {key: slice(int(stop - size), int(stop))
                for key, size, stop in zip(self.vector_keys, self.vector_sizes, stops)}

    def block(self, kind: str) -> slice:
        """The slice of the data vector that belongs to ``kind`` (its profiles are contiguous)."""
        parts = [sl for key, sl in self.slices().items() if key.split("/")[1] == kind]
        if not parts:
            raise InputError(f"kind {kind!r} has no profiles in this ensemble; it has {', '.join(self.kinds)}")
        return slice(parts[0].start, parts[-1].stop)

    def cross_covariance(self, kind_a: str, kind_b: str) -> np.ndarray:
        """Covariance between the profiles of two kinds (a block of :attr:`covariance`)."""
        return self.covariance[self.block(kind_a), self.block(kind_b)]

    def mean_stack(self, kind: str):
        """Mean stack of ``kind`` over simulations, as a :class:`saddlestack.Stack`."""
        from .stacking import Stack

        if kind not in self.kinds:
            raise InputError(f"kind {kind!r} is not in this ensemble; it has {', '.join(self.kinds)}")
        p = self.params
        n = p["npix"]
        centres = -0.5 * p["size"] + p["size"] / n * (np.arange(n) + 0.5)
        meta = {"kind": kind, "oriented": kind == "saddle", "orientation": "hessian" if kind == "saddle" else "random",
                "size": p["size"], "npix": n, "method": "pixel", "fwhm": p["fwhm"], "nside": p["nside"],
                "fields": list(p["fields"]), "ensemble": {"n_sims": self.n_sims, "statistic": "mean of per-sky stacks"}}
        return Stack(images={f: self.mean[f"{kind}/{f}"] for f in p["fields"]}, x=centres, y=centres.copy(),
                     hits=self.hits[kind], n_points=self.n_points[kind], meta=meta)

    def stderr(self, kind: str) -> dict:
        """Standard error (µK) of each mean image of ``kind``: sqrt(variance / N)."""
        return {f: np.sqrt(self.variance[f"{kind}/{f}"] / self.n_sims) for f in self.params["fields"]}

    @property
    def alpha(self) -> dict:
        """kind -> α̂ distribution (radians): mean, scatter, mean σ, coverage of the true α
        within ±σ (68%); empty if the task had no α reduction."""
        out = {}
        for kind in self.kinds:
            key = f"alpha/{kind}"
            if f"{key}/mean" not in self.mean:
                continue
            out[kind] = {"mean": float(self.mean[f"{key}/mean"]),
                         "std": float(np.sqrt(self.variance[f"{key}/mean"])),
                         "error_of_mean": float(np.sqrt(self.variance[f"{key}/mean"] / self.n_sims)),
                         "mean_sigma": float(self.mean[f"{key}/std"]),
                         "coverage_68": float(self.meta["alpha_coverage"][kind])}
        return out

    def summary(self) -> dict:
        """Plain-number summary (JSON-able, no NaN)."""
        cond = float(np.linalg.cond(self.covariance)) if self.covariance.size else 0.0
        return {"n_sims": self.n_sims, "params": self.params, "n_points_per_sim": {
                    k: v / self.n_sims for k, v in self.n_points.items()},
                "data_vector": {"length": len(self.vector_mean),
                                "keys": [k for k in self.vector_keys], "nbins": self.params["nbins"],
                                "r_deg": np.degrees(self.r).tolist(), "hartlap": self.hartlap,
                                "condition_number": cond if math.isfinite(cond) else None},
                "alpha": self.alpha, "meta": {k: v for k, v in self.meta.items() if k != "alpha_coverage"}}


def aggregate(out_dir, *, task=None, seeds=None, n: int | None = None) -> EnsembleResult:
    """Aggregate the per-simulation files of ``out_dir`` (indices 0..n−1), streaming, in index order.

    With ``task``/``seeds`` every file's parameters and seed are checked against them;
    without, against the folder's manifest, and ``n`` defaults to the files present.
    """
    out = Path(out_dir)
    if task is not None:
        params = task.params()
    else:
        try:
            params = json.loads((out / MANIFEST).read_text())["params"]
        except (OSError, ValueError, KeyError):
            raise InputError(f"out_dir {out} has no readable {MANIFEST}: not an ensemble folder") from None
    if seeds is not None:
        n = len(seeds)
    elif n is None:
        n = len(list(out.glob("sim-*.npz")))
    if n < 1:
        raise InputError(f"out_dir {out} holds no simulations")
    stats: dict[str, _Welford] = {}
    vector = _Welford(full=True)
    vector_keys, vector_sizes = None, ()
    hits, n_points, peaks, seconds, versions = {}, {}, [], [], set()
    alpha_hits: dict[str, int] = {}
    kinds = params["kinds"]
    alpha_vec = _Welford(full=True)
    alpha_kinds = None
    for i in range(n):
        path = out / FILE_PATTERN.format(index=i)
        if not path.exists():
            raise InputError(f"out_dir {out} is missing {path.name}; run the ensemble to complete it")
        try:
            header, arrays = _read_sim(path)
        except _Corrupt as exc:
            raise InputError(f"{path}: {exc}; run the ensemble again to recompute it") from None
        if seeds is not None:
            _check_header(path, header, params, seeds[i], i)
        elif not _same_params(header.get("params"), params):
            raise InputError(f"{path} was made with other parameters: {_mismatch(header['params'], params)}")
        versions.add(header.get("version"))
        keys = [k for k in arrays if k.startswith("profile/")]
        if vector_keys is None:
            vector_keys = tuple(keys)
            vector_sizes = tuple(int(arrays[k].size) for k in keys)
        elif tuple(keys) != vector_keys:
            raise InputError(f"{path} has other profiles than {FILE_PATTERN.format(index=0)}")
        if vector_keys:
            vector.add(np.concatenate([arrays[k].ravel() for k in vector_keys]))
        for key, value in arrays.items():
            if key.startswith("_"):
                continue
            if key.endswith("/hits"):
                hits[key[:-5]] = hits.get(key[:-5], 0) + value.astype(np.int64)
            elif key.endswith("/n_points"):
                n_points[key[:-9]] = n_points.get(key[:-9], 0) + int(value)
            else:
                stats.setdefault(key, _Welford()).add(value)
        fitted = tuple(k for k in kinds if f"alpha/{k}/mean" in arrays)
        for kind in fitted:
            key = f"alpha/{kind}"
            hit = abs(float(arrays[f"{key}/mean"]) - params["alpha"]) <= float(arrays[f"{key}/std"])
            alpha_hits[kind] = alpha_hits.get(kind, 0) + int(hit)
        if alpha_kinds is None:
            alpha_kinds = fitted
        if fitted and fitted == alpha_kinds:
            alpha_vec.add(np.array([float(arrays[f"alpha/{k}/mean"]) for k in fitted]))
        peaks.append(float(arrays.get("_peak_rss_mb", np.nan)))
        seconds.append(float(arrays.get("_seconds", np.nan)))
        del arrays
    d = len(vector.mean) if vector.mean is not None else 0
    meta = {"versions": sorted(v for v in versions if v), "peak_rss_mb_max": float(np.nanmax(peaks)),
            "seconds_per_sim_mean": float(np.nanmean(seconds)),
            "alpha_coverage": {k: v / n for k, v in alpha_hits.items()}}
    return EnsembleResult(params=params, n_sims=n, mean={k: s.mean for k, s in stats.items()},
                          variance={k: s.variance() for k, s in stats.items()}, hits=hits, n_points=n_points,
                          vector_keys=vector_keys or (), vector_sizes=vector_sizes, vector_mean=vector.mean if d else np.zeros(0),
                          covariance=vector.variance() if d else np.zeros((0, 0)), meta=meta,
                          alpha_covariance=alpha_vec.variance() if alpha_kinds and n > 1 else None,
                          alpha_kinds=alpha_kinds or ())


def collect(out_dir, n: int, *, prefix: str = "profile/") -> np.ndarray:
    """The data vectors of simulations 0..n−1 of an ensemble folder, (n, D): the keys that
    start with ``prefix`` concatenated in file order (checksums verified). For estimators
    that need the per-simulation vectors (D is small), not only the streamed moments."""
    out = Path(out_dir)
    rows = []
    for i in range(int(n)):
        path = out / FILE_PATTERN.format(index=i)
        try:
            _, arrays = _read_sim(path)
        except _Corrupt as exc:
            raise InputError(f"{path}: {exc}; run the ensemble again to recompute it") from None
        except FileNotFoundError:
            raise InputError(f"out_dir {out} is missing {path.name}; run the ensemble to complete it") from None
        rows.append(np.concatenate([arrays[k].ravel() for k in arrays if k.startswith(prefix)]))
    return np.array(rows)


def write_covariance(result: EnsembleResult, path) -> Path:
    """Write the data vector's covariance (µK²) as FITS, atomically: primary image, a VECTOR
    table (key, kind, r in deg, mean in µK) and NSIMS, HARTLAP, NBINS in the header."""
    from astropy.io import fits
    from astropy.table import Table

    path = Path(path)
    hdu = fits.PrimaryHDU(result.covariance)
    hdu.header["BUNIT"] = "uK2"
    hdu.header["NSIMS"] = (result.n_sims, "simulations")
    hdu.header["HARTLAP"] = (result.hartlap, "(N - D - 2)/(N - 1) for the inverse")
    hdu.header["NBINS"] = (result.params["nbins"], "radial bins per profile")
    keys = [k for k, size in zip(result.vector_keys, result.vector_sizes) for _ in range(size)]
    r = [np.degrees(result.r[j]) if size == result.params["nbins"] else np.nan
         for size in result.vector_sizes for j in range(size)]
    table = Table({"key": keys, "kind": [k.split("/")[1] for k in keys], "r_deg": r, "mean_uK": result.vector_mean})
    vec = fits.table_to_hdu(table)
    vec.name = "VECTOR"
    with atomic_path(path, suffix=".fits") as tmp:
        fits.HDUList([hdu, vec]).writeto(tmp)
    return path
