"""The stack kernel compiled in a second process while the main job searches (cold numba cache only).

On a fresh install numba compiles each kernel at its first call, on one core. The first
``saddlestack run`` compiled the search's kernels for about 48 s inside its critical-points step
and then the stack kernel (:func:`saddlestack._stack_kernels.pixel_stack`) for about 50 s inside
its stacks step, one after the other, with the second core mostly idle (numba's compile events). :func:`start` compiles the
stack kernel meanwhile in a child process (``python -m saddlestack._compile_ahead``) that stacks a
few points of a tiny sky through :func:`saddlestack.stacking._pixel_sums`, the call the run makes,
so that it compiles the very signature the run needs and numba's cache keeps it. The first stack
of the run calls :func:`wait`: loading the child's result is faster than compiling it again.
``run_pipeline``, ``reproduce`` and the ``birefringence`` command call :func:`start` before their
first search.

Nothing happens when the cache already holds the kernel (every run after the first), when there
is no core to spare, or when numba's cache internals are not the ones this module knows (then the
run compiles in its own process, as before).
"""
from __future__ import annotations

import atexit
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)

_proc: subprocess.Popen | None = None
_lock = threading.Lock()


def is_cached(dispatcher) -> bool:
    """Whether numba's on-disk cache holds ``dispatcher`` compiled for this machine from this source.

    Reads the cache's index as numba does (:class:`numba.core.caching.IndexDataCacheFile`: an
    index of another numba version or of an edited source file counts as empty), and compares
    each entry's machine and bytecode hashes with this process's. False when that fails; True
    for a plain function (``NUMBA_DISABLE_JIT``).
    """
    if not hasattr(dispatcher, "_cache"):  # NUMBA_DISABLE_JIT: a plain function, nothing to compile
        return True
    try:
        cache = dispatcher._cache
        index = cache._cache_file._load_index()
        codegen = dispatcher.targetctx.codegen()
        return any(tuple(key[1:]) == tuple(cache._index_key(key[0], codegen)[1:]) for key in index)
    except Exception:  # noqa: BLE001 - another numba's internals: treat the cache as cold
        return False


def _child_env() -> dict:
    """The child's environment: one thread, and this very package first on its path (a script
    may have put it on ``sys.path`` by hand, where the child would not find it)."""
    here = str(Path(__file__).resolve().parent.parent)
    path = os.environ.get("PYTHONPATH")
    return dict(os.environ, SADDLESTACK_THREADS="1", PYTHONPATH=here + (os.pathsep + path if path else ""))


def start() -> bool:
    """Start compiling the stack kernel in a child process if numba's cache lacks it and a
    second core is there (:func:`saddlestack.threads.n_threads`); True if it started."""
    global _proc
    from ._stack_kernels import pixel_stack
    from .threads import n_threads

    with _lock:
        if _proc is not None or n_threads() < 2 or is_cached(pixel_stack):
            return False
        try:
            _proc = subprocess.Popen([sys.executable, "-m", "saddlestack._compile_ahead"], env=_child_env(),
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError as exc:  # no process to spare: the run compiles the kernel itself
            log.debug("could not start the stack kernel's compilation: %s", exc)
            return False
        _proc.started = time.perf_counter()
        atexit.register(_stop)  # a command that fails or is interrupted leaves no process behind
    log.info("numba's cache lacks the stack kernel (a first run): compiling it in a second process")
    return True


def wait(timeout: float = 900.0) -> None:
    """Wait for the child of :func:`start`, if one is running (every thread that stacks calls
    this first). Past ``timeout`` seconds it is stopped, and the caller compiles the kernel."""
    global _proc
    with _lock:
        proc = _proc
        if proc is None:
            return
        if proc.poll() is None:
            log.info("waiting for the stack kernel's compilation in the second process")
            try:
                proc.wait(timeout=max(timeout - (time.perf_counter() - proc.started), 1.0))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                log.warning("the stack kernel's compilation in a second process took over %.0f s: stopped, "
                            "compiling it here", timeout)
                _proc = None
                return
        if proc.returncode:
            log.warning("the stack kernel's compilation in a second process failed (exit status %s): "
                        "compiling it here", proc.returncode)
        _proc = None


def _stop() -> None:
    """Stop the child if it still runs (at exit: the run ended before its first stack)."""
    global _proc
    proc, _proc = _proc, None
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def _compile() -> None:
    """The child's work: a stack of a few points on an Nside-16 sky, by the run's own call."""
    from types import SimpleNamespace

    import numpy as np

    from .sky import Sky
    from .stacking import _pixel_sums

    nside = 16
    rng = np.random.default_rng(0)
    sky = Sky(maps=rng.standard_normal((3, 12 * nside * nside)))
    points = SimpleNamespace(theta=np.array([0.3, 1.6, 2.9]), phi=np.array([0.1, 3.0, 5.5]))
    _pixel_sums(sky, points, np.array([0.0, 1.0, 2.0]), ("T", "Q", "U", "Qr", "Ur"), None, 0.2, 8, 1, None,
                False, 1, None, False, np.zeros(3, np.int64), 1)


if __name__ == "__main__":
    _compile()
