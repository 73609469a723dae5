"""Run by ``conftest.py`` in a second process when a test session starts: a refined search on
a tiny sky, which compiles the search's numba kernels into the package's cache while the first
tests compile the others (on a cold cache, as CI's clean clone has; warm, it takes ~3 s)."""
import numpy as np

import saddlestack as ss
from saddlestack import sims

rng = np.random.default_rng(0)
lmax, nside = 95, 32
m = np.concatenate([np.full(lmax + 1 - k, k) for k in range(lmax + 1)])
ell = np.concatenate([np.arange(k, lmax + 1) for k in range(lmax + 1)])
alm = np.zeros((3, m.size), complex)  # healpy order; T alone, a red spectrum
alm[0] = np.where(ell > 1, 1e3 / (ell + 1.0), 0.0) * (
    rng.standard_normal(m.size) + 1j * np.where(m > 0, rng.standard_normal(m.size), 0.0))
# (this sky's first check leaves wrong windings: the completion's kernels are compiled too)
ss.find_critical_points(sims.sky_from_alm(alm, nside, fwhm=0.0, meta={}), refine=True)
