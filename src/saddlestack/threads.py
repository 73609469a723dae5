"""How many threads the transforms and kernels use."""
from __future__ import annotations

import functools
import os
import threading
from contextlib import contextmanager

__all__ = ["n_threads", "can_overlap", "numba_threads", "with_numba_threads"]


def n_threads(nthreads: int | None = None) -> int:
    """Threads for ducc0 and numba: ``nthreads`` if given, else ``$SADDLESTACK_THREADS``, else all cores."""
    if nthreads is not None:
        return max(int(nthreads), 1)
    env = os.environ.get("SADDLESTACK_THREADS")
    return max(int(env), 1) if env else (os.cpu_count() or 1)


_local = threading.local()  # per launching thread: whether a numba_threads context is open


@contextmanager
def numba_threads(nthreads: int | None = None):
    """Run the numba parallel kernels launched from this thread on :func:`n_threads` threads.

    numba's thread count is per launching thread and defaults to every core, whatever
    ``$SADDLESTACK_THREADS`` says. Two ensemble workers sharing two cores then each launch
    every kernel on two threads, and the OpenMP threads that a kernel leaves idle spin while
    they wait for the next one, on the core the other worker needs: 40 Nside-32 simulations
    on a 2-worker Dask cluster took 15–19 s instead of 4 s. Inside this context a kernel uses
    ``n_threads(nthreads)`` threads (at most numba's pool); the thread's count is restored
    afterwards. A context opened with ``nthreads=None`` inside another keeps the outer count
    (a function given ``nthreads`` passes it down without every callee repeating it).
    """
    import numba

    depth = getattr(_local, "depth", 0)
    if nthreads is None and depth:
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(n_threads(nthreads), numba.config.NUMBA_NUM_THREADS)))
    _local.depth = depth + 1
    try:
        yield
    finally:
        _local.depth = depth
        numba.set_num_threads(old)


def with_numba_threads(fn):
    """Decorator: ``fn`` (which takes a keyword ``nthreads``) runs inside
    :func:`numba_threads` of that ``nthreads``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with numba_threads(kwargs.get("nthreads")):
            return fn(*args, **kwargs)

    return wrapper


def can_overlap() -> bool:
    """Whether a numba kernel may run in a second Python thread beside the main one's: at
    least 2 threads, and a thread-safe numba threading layer (omp or tbb; numba's own
    workqueue layer aborts on concurrent launches). Unknown until a parallel kernel has
    run, so False before that."""
    if n_threads() < 2:
        return False
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet
        return False
    return layer in ("omp", "tbb")
