"""Figures rendered off the main process: a run's PNGs in parallel with its other work.

matplotlib spends most of a figure in Python (text layout for the constrained layout, ticks),
so threads would serialise on the GIL; worker processes do not. :class:`FigureJobs` sends each
``plots`` call (its arguments are small: 80 × 80 images and their metadata) to a pool of
``spawn`` workers, started early so that they have imported matplotlib by the time the first
figure is ready, and gives back the written paths in submission order. With one worker it
draws in this process, as before.
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
import os
from pathlib import Path

__all__ = ["FigureJobs", "prestart", "figure_jobs", "discard_prestarted"]

log = logging.getLogger(__name__)

#: Niceness the figure workers add to their own (:func:`_init`).
_NICE = 10
_niced = False


def _init() -> None:
    # below the main process: the workers start before its imports (:func:`prestart`) and
    # draw while it computes; they should take only the CPU it leaves (their figures are
    # needed at the end of the run, when it waits for them)
    global _niced
    if not _niced:  # once: the pool's initializer and the start-up task both call this
        _niced = True
        try:
            os.nice(_NICE)
        except (AttributeError, OSError):  # no os.nice (Windows), or not allowed
            pass
    os.environ.setdefault("MPLBACKEND", "Agg")
    # matplotlib, and the modules of the figures' arguments (a Stack, a model stack), whose
    # classes unpickling imports; each worker otherwise paid them at its first figure, at the
    # end of the run. They share the cores with the simulation and the derivatives, so those
    # modules import healpy and scipy.integrate inside the functions that use them, and take
    # the χ² tail from scipy.special, not scipy.stats: 2.5-3.3 s of CPU per worker before, 0.86 s now
    from . import plots, stacking, theory  # noqa: F401

    plots._pyplot()  # 0.65 s more, which each worker's first figure paid before


def _draw(name: str, args: tuple, kwargs: dict) -> Path:
    from . import plots

    return getattr(plots, name)(*args, **kwargs)


class FigureJobs:
    """Queue of ``saddlestack.plots`` calls that write a file (``path`` given).

    Parameters
    ----------
    workers : int
        Worker processes (0 or 1: draw in this process at :meth:`submit`).
    """

    def __init__(self, workers: int):
        self.pool = None
        self.jobs: list = []
        self.workers = workers
        if workers > 1:
            import multiprocessing

            self.pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_init)
            # start every worker now: the pool spawns one only for a task that finds none idle,
            # so one task here left the second to spawn (and import, ~3 s) at the first figures
            for _ in range(workers):
                self.pool.submit(_init)

    def submit(self, name: str, *args, **kwargs) -> None:
        """``plots.<name>(*args, **kwargs)``, which must write and return a path."""
        if self.pool is not None:
            try:
                self.jobs.append((name, args, kwargs, self.pool.submit(_draw, name, args, kwargs)))
                return
            except cf.process.BrokenProcessPool:
                self._broken()
        self.jobs.append((name, args, kwargs, _draw(name, args, kwargs)))

    def names(self) -> list[str]:
        """File names of every figure submitted so far, in order (waits for them; a failed
        figure raises its error here). A figure whose worker died is drawn in this process."""
        out = []
        for name, args, kwargs, job in self.jobs:
            if isinstance(job, cf.Future):
                try:
                    job = job.result()
                except cf.process.BrokenProcessPool:
                    self._broken()
                    job = _draw(name, args, kwargs)
            out.append(job.name)
        self.jobs = []
        return out

    def _broken(self) -> None:
        """The workers are gone (killed, out of memory, or a script that starts a run at import
        time: each spawned worker imports the main module, so a script must start the run
        under ``if __name__ == "__main__":``). The figures are drawn here from now on."""
        if self.pool is None:
            return
        log.warning("the figure worker processes stopped (a script that runs saddlestack must do so under "
                    "'if __name__ == \"__main__\":', since the workers import the main module); drawing the "
                    "figures in this process")
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool = None

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


# -- workers started before the main job's imports ----------------------------------------------
_prestarted: FigureJobs | None = None


def prestart(workers: int) -> None:
    """Start the workers of the next :func:`figure_jobs` now (the command line calls this
    before it imports the pipeline): they import matplotlib on the core that the main
    process's own imports leave idle (its ~2 s of healpy, astropy, scipy and numba run on
    one core), instead of taking ~1.7 s of CPU from the simulation and the derivatives."""
    global _prestarted
    if _prestarted is None and workers > 1:
        _prestarted = FigureJobs(workers)


def figure_jobs(workers: int) -> FigureJobs:
    """The :func:`prestart` workers if there are ``workers`` of them, else a new :class:`FigureJobs`."""
    global _prestarted
    jobs, _prestarted = _prestarted, None
    if jobs is not None and jobs.pool is not None and jobs.workers == workers:
        return jobs
    if jobs is not None:
        jobs.close()
    return FigureJobs(workers)


def discard_prestarted() -> None:
    """Stop :func:`prestart` workers that no run took (the command failed before it ran)."""
    global _prestarted
    jobs, _prestarted = _prestarted, None
    if jobs is not None and jobs.pool is not None:
        # they only import: stop them, rather than let the error wait for their imports (~2 s)
        pool, jobs.pool = jobs.pool, None
        if hasattr(pool, "terminate_workers"):  # Python >= 3.14
            pool.terminate_workers()
            return
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
