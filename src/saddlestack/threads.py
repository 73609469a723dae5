"""How many threads the transforms and kernels use."""
from __future__ import annotations

import os

__all__ = ["n_threads", "can_overlap"]


def n_threads(nthreads: int | None = None) -> int:
    """Threads for ducc0 and numba: ``nthreads`` if given, else ``$SADDLESTACK_THREADS``, else all cores."""
    if nthreads is not None:
        return max(int(nthreads), 1)
    env = os.environ.get("SADDLESTACK_THREADS")
    return max(int(env), 1) if env else (os.cpu_count() or 1)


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
