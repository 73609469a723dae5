"""How many threads the transforms and kernels use."""
from __future__ import annotations

import os

__all__ = ["n_threads"]


def n_threads(nthreads: int | None = None) -> int:
    """Threads for ducc0 and numba: ``nthreads`` if given, else ``$SADDLESTACK_THREADS``, else all cores."""
    if nthreads is not None:
        return max(int(nthreads), 1)
    env = os.environ.get("SADDLESTACK_THREADS")
    return max(int(env), 1) if env else (os.cpu_count() or 1)
