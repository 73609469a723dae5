"""The stack kernel compiled ahead in a second process on a cold numba cache (saddlestack._compile_ahead).

Its child is useful only if it compiles the signature the run then asks numba for, and only if the
cold-cache test says "cold" exactly when the kernel would be compiled: both are checked here
against numba itself (its typing of the arguments, a cache directory of its own).
"""
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import saddlestack
from saddlestack import _compile_ahead, _stack_kernels
from saddlestack.sky import Sky
from saddlestack.stacking import stack, stack_weighted_and_plain

from test_stack import make_points


_PIXEL_STACK = _stack_kernels.pixel_stack


def _signatures(monkeypatch, calls):
    """numba's type signature of every pixel_stack call the callables in ``calls`` make."""
    real = _PIXEL_STACK
    seen = []

    def recorder(*args):
        seen.append(tuple(real.typeof_pyval(a) for a in args))
        return real(*args)

    monkeypatch.setattr(_stack_kernels, "pixel_stack", recorder)
    for call in calls:
        call()
    return seen


def test_the_child_compiles_the_signature_of_every_pixel_stack(monkeypatch):
    # the child's one call against the run's kinds of stacks: T, Q, U, Qr, Ur (the run), Q_r, U_r
    # alone (birefringence), E, B, a mask with its coverage pass, weights and the weighted pair
    nside = 16
    rng = np.random.default_rng(1)
    sky = Sky(maps=rng.standard_normal((3, 12 * nside * nside)))
    masked = Sky(maps=sky.maps, mask=rng.random(sky.npix) > 0.1)
    pts = make_points([0.4, 1.2, 2.5], [0.2, 2.0, 4.0], [0.1, 0.5, 2.0])
    kw = dict(size=np.radians(10.0), npix=8)
    runs = [lambda: stack(sky, pts, **kw),
            lambda: stack(sky, pts, fields=("Qr", "Ur"), orientation="random", rng=0, **kw),
            lambda: stack(sky, pts, fields=("T", "E", "B"), **kw),
            lambda: stack(masked, pts, min_patch_usable=0.5, **kw),
            lambda: stack(sky, pts, weights=np.array([1.0, 2.0, 0.5]), **kw),
            lambda: stack_weighted_and_plain(sky, pts, np.array([1.0, 2.0, 0.5]), **kw)]
    child = _signatures(monkeypatch, [_compile_ahead._compile])
    runs_seen = _signatures(monkeypatch, runs)
    assert len(child) == 1 and len(runs_seen) >= len(runs) + 1  # (the masked stack's coverage pass)
    assert set(runs_seen) == set(child)


def test_cold_cache_is_told_from_a_warm_one(tmp_path):
    # warm: this session has stacked (the child's stack, here) into the package's cache
    _compile_ahead._compile()
    assert _compile_ahead.is_cached(_stack_kernels.pixel_stack)
    assert not _compile_ahead.start()  # nothing to compile: no process
    # cold: a process whose numba cache is an empty directory (numba's own setting for it)
    code = ("from saddlestack import _compile_ahead as c, _stack_kernels as k; "
            "print(c.is_cached(k.pixel_stack))")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    # without the JIT (for a debugger) the package imports, and there is nothing to compile
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", SADDLESTACK_THREADS="2")
    code = "from saddlestack import _compile_ahead as c; print(c.start())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_child_imports_this_package(tmp_path):
    # a copy of the package that a script puts on sys.path by hand (the installed one is
    # elsewhere): the child, started with _child_env() from another folder, imports the copy
    src = Path(saddlestack.__file__).parent
    shutil.copytree(src, tmp_path / "pkg" / "saddlestack", ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import subprocess, saddlestack._compile_ahead as c; "
            "print(subprocess.run([sys.executable, '-c', 'import saddlestack; print(saddlestack.__file__)'], "
            "env=c._child_env(), cwd=sys.argv[2], capture_output=True, text=True).stdout)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "pkg"), str(tmp_path)], env=env,
                         capture_output=True, text=True, check=True)
    assert Path(out.stdout.strip()).resolve() == (tmp_path / "pkg" / "saddlestack" / "__init__.py").resolve()
    assert _compile_ahead._child_env()["SADDLESTACK_THREADS"] == "1"


@pytest.mark.parametrize("exits", [True, False])
def test_wait_for_the_child(monkeypatch, caplog, exits):
    # a stand-in child: one that ends in 0.3 s is waited for; one that would outlast the
    # timeout is stopped (the caller then compiles itself); either way it is forgotten
    sleep = 0.3 if exits else 60.0
    proc = subprocess.Popen([sys.executable, "-c", f"import time; time.sleep({sleep})"])
    proc.started = time.perf_counter()
    monkeypatch.setattr(_compile_ahead, "_proc", proc)
    _compile_ahead.wait(timeout=10.0 if exits else 1.0)
    assert proc.returncode == (0 if exits else -9)
    assert _compile_ahead._proc is None
    # the log says which: nothing for a child that ended well, "took over" (not "failed") for one stopped
    said = " ".join(r.getMessage() for r in caplog.records)
    assert ("took over 1 s" in said and "failed" not in said) if not exits else said.count("failed") == 0
    _compile_ahead.wait()  # nothing left to wait for


def test_a_child_left_at_exit_is_stopped(monkeypatch):
    # what the exit handler does when a command ends before its first stack (an error, Ctrl-C)
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    monkeypatch.setattr(_compile_ahead, "_proc", proc)
    _compile_ahead._stop()
    assert proc.returncode == -9 and _compile_ahead._proc is None
    _compile_ahead._stop()  # nothing left to stop
