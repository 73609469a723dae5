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

__all__ = ["FigureJobs"]

log = logging.getLogger(__name__)


def _init() -> None:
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
