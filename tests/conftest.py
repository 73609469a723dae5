"""Shared fixtures: CAMB spectra computed once per session, in a private cache."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import saddlestack as ss

#: Band limit of the session spectra: enough for Nside <= 256 skies.
TEST_LMAX = 800


@pytest.fixture(scope="session", autouse=True)
def _search_kernels_compiled_beside():
    """On a cold numba cache the first tests compile for about 2 min, on one core: the search's
    kernels are compiled meanwhile in a second process (``_compile_search.py``), and the tests
    that need them load them from the cache. (A clean clone's suite: see the README.)"""
    env = dict(os.environ, SADDLESTACK_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("_compile_search.py"))], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    yield
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="session", autouse=True)
def spectra_cache(tmp_path_factory):
    """A private CAMB cache for the whole session, also used by code that reads
    ``$SADDLESTACK_CACHE`` (the CLI), so tests never write into the user's home."""
    path = tmp_path_factory.mktemp("camb-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("SADDLESTACK_CACHE", str(path))
    yield path
    mp.undo()


@pytest.fixture(scope="session")
def scalar_spectra(spectra_cache):
    return ss.camb_spectra("scalar", lmax=TEST_LMAX, cache_path=spectra_cache)


@pytest.fixture(scope="session")
def vector_spectra(spectra_cache):
    return ss.camb_spectra("vector", lmax=TEST_LMAX, cache_path=spectra_cache)


@pytest.fixture(scope="session")
def tensor_spectra(spectra_cache):
    return ss.camb_spectra("tensor", lmax=TEST_LMAX, cache_path=spectra_cache)


def band_chi2(measured, expected, variance, lmin, lmax, width=10):
    """χ² of band-averaged spectra: bands of ``width`` multipoles make each estimate close
    to Gaussian (it averages ~width*(2l+1) modes), so χ² follows a χ² law with one degree
    of freedom per band. Returns (chi2, number of bands)."""
    edges = np.arange(lmin, lmax + 2, width)
    chi2 = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        sl = slice(lo, hi)
        chi2 += (measured[sl].mean() - expected[sl].mean()) ** 2 / (variance[sl].sum() / (hi - lo) ** 2)
    return chi2, len(edges) - 1


def chi2_ok(chi2, dof, nsigma=5.0):
    """A χ² within ``nsigma`` standard deviations (√(2 dof)) of its mean: a fixed-seed test
    that a correct code fails with probability ~1e-6."""
    return abs(chi2 - dof) < nsigma * np.sqrt(2 * dof)


def amplitude_fit(measured, expected, variance, lmin, lmax):
    """Inverse-variance amplitude A of ``measured`` relative to ``expected`` over
    lmin..lmax, with its Gaussian error: (A, sigma_A). A bare χ² spreads an overall
    normalisation error over many bands; this statistic concentrates it."""
    sl = slice(lmin, lmax + 1)
    w = expected[sl] ** 2 / variance[sl]
    amp = np.sum(measured[sl] * expected[sl] / variance[sl]) / w.sum()
    return amp, 1 / np.sqrt(w.sum())
