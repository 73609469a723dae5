"""Critical points of a scalar sky: saddles, maxima and minima, on the grid or refined exactly.

Methods (paper sections 3.1 and 5, Appendix A):

* ``"gradient"`` (the paper's): pixels where |∇f|² is below all 8 HEALPix neighbours;
  saddle if det H < 0, else maximum if ∇²f < 0, minimum if ∇²f > 0.
* ``"neighbour"``: the usual hot/cold spots, pixels above/below all 8 neighbours of f.
  (No saddles: a pixel comparison of f cannot see them.)

``refine=True`` (gradient method) Newton-iterates every candidate to the true zero of ∇f
off the grid (:mod:`saddlestack.refine`), so the catalogue holds genuine critical points.
"""
from __future__ import annotations

import logging
import warnings
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _healpix as hpx
from .errors import InputError, PerformanceWarning, check_choice
from .hessian import KINDS, Derivatives, classify_hessian, derivatives, field_alm, hessian_frame
from .sky import Sky, sky_fingerprint
from .threads import n_threads, with_numba_threads

__all__ = ["CriticalPoints", "find_critical_points"]

log = logging.getLogger(__name__)

SELECTIONS = KINDS + ("extrema",)
METHODS = ("gradient", "neighbour")
_ARRAYS = ("theta", "phi", "kind", "pix", "value", "nu", "grad2", "hessian", "eigenvalues", "angle",
           "laplacian", "converged")


@dataclass(frozen=True, eq=False)
class CriticalPoints:
    """A catalogue of critical points (struct of arrays, one row per point).

    Attributes
    ----------
    theta, phi : ndarray (N,)
        Position, radians (colatitude, longitude).
    kind : ndarray of str (N,)
        "saddle", "max" or "min".
    pix : ndarray of int (N,)
        HEALPix RING pixel holding the point at ``meta["nside"]``.
    value : ndarray (N,)
        f at the point, µK.
    nu : ndarray (N,)
        f / σ_f, with σ_f the rms of f over the usable sky (``meta["sigma"]``).
    grad2 : ndarray (N,)
        |∇f|² at the point, µK²/rad² (≈ 0 after refinement).
    hessian : ndarray (N, 3)
        (H_θθ, H_φφ, H_θφ), µK/rad².
    eigenvalues : ndarray (N, 2)
        (λ₊, λ₋), λ₊ ≥ λ₋, µK/rad².
    angle : ndarray (N,)
        Orientation of the λ₊ eigenvector from e_θ towards e_φ, radians (see
        :func:`saddlestack.hessian.hessian_frame`): the paper's orientation rule, right-handed frame.
    laplacian : ndarray (N,)
        ∇²f, µK/rad².
    converged : ndarray of bool (N,) or None
        Newton convergence (refined catalogues only).
    meta : dict
        nside, field, method, refine, sigma, lmax, sky fingerprint, mask settings.
    """

    theta: np.ndarray
    phi: np.ndarray
    kind: np.ndarray
    pix: np.ndarray
    value: np.ndarray
    nu: np.ndarray
    grad2: np.ndarray
    hessian: np.ndarray
    eigenvalues: np.ndarray
    angle: np.ndarray
    laplacian: np.ndarray
    converged: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        n = np.asarray(self.theta).size
        for name in _ARRAYS:
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.asarray(value)
            if name == "kind":
                arr = arr.astype("<U6")
            elif name == "pix":
                arr = arr.astype(np.int64)
            elif name == "converged":
                arr = arr.astype(bool)
            else:
                arr = arr.astype(np.float64)
            if arr.shape[:1] != (n,):
                raise InputError(f"CriticalPoints.{name} has {arr.shape[:1]} rows, expected {n}")
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "meta", dict(self.meta))

    def __len__(self) -> int:
        return self.theta.size

    def __getitem__(self, index) -> "CriticalPoints":
        """Subset by boolean mask or integer indices."""
        kw = {name: (None if getattr(self, name) is None else getattr(self, name)[index]) for name in _ARRAYS}
        return CriticalPoints(**kw, meta=self.meta)

    def counts(self) -> dict[str, int]:
        """Number of points of each kind."""
        return {k: int(np.count_nonzero(self.kind == k)) for k in KINDS}

    @property
    def euler(self) -> int:
        """N_max + N_min − N_saddle (2 for a complete catalogue of a full, smooth sky)."""
        c = self.counts()
        return c["max"] + c["min"] - c["saddle"]

    def select(self, kind: str) -> "CriticalPoints":
        """Points of one kind: "saddle", "max", "min" or "extrema" (max and min)."""
        check_choice(kind, SELECTIONS, "kind")
        keep = np.isin(self.kind, ("max", "min")) if kind == "extrema" else self.kind == kind
        out = self[keep]
        out.meta["selection"] = kind
        return out

    def __repr__(self) -> str:
        c = self.counts()
        return (f"CriticalPoints({len(self)} points: {c['saddle']} saddles, {c['max']} max, {c['min']} min; "
                f"field={self.meta.get('field')}, method={self.meta.get('method')}, "
                f"refined={self.meta.get('refine', False)})")

    # -- persistence ---------------------------------------------------------
    def save(self, path, *, overwrite: bool = True) -> None:
        """Write the catalogue as a FITS binary table, atomically (:func:`saddlestack.io.write_points`)."""
        from . import io

        io.write_points(self, path, overwrite=overwrite)

    @classmethod
    def load(cls, path) -> "CriticalPoints":
        """Read a catalogue written by :meth:`save` (:func:`saddlestack.io.read_points`)."""
        from . import io

        return cls(**io.read_points(path))


# -- detection on the grid ----------------------------------------------------------------------
def _ring_layout(nside: int):
    import ducc0

    info = ducc0.healpix.Healpix_Base(nside, "RING").sht_info()
    return info["ringstart"].astype(np.int64), info["nphi"].astype(np.int64)


def _grid_minima(values: np.ndarray, nside: int):
    """Pixels strictly below all their HEALPix neighbours (RING indices)."""
    import ducc0

    from ._grid_kernels import below_neighbours, ring_minima

    v = np.ascontiguousarray(values, np.float64)
    # Cheap prefilter with the two same-ring (west/east) neighbours; the neighbours of the
    # third of the pixels that pass it are looked up (numpy's version of the two passes took
    # 0.5 s a call at Nside 1024)
    cand = np.empty(v.size, bool)
    start, nphi = _ring_layout(nside)
    ring_minima(v, start, nphi, cand)
    pix = np.flatnonzero(cand)
    nb = ducc0.healpix.Healpix_Base(nside, "RING").neighbors(pix, nthreads=n_threads())
    keep = np.empty(pix.size, bool)
    below_neighbours(v, pix, nb, keep)
    return pix[keep]


def _disc_usable(usable: np.ndarray, radius: float, pix: np.ndarray) -> np.ndarray:
    """Fraction of usable sky within ``radius`` of each pixel centre (top-hat smoothing of the
    mask in harmonic space; accurate to ~1% for discs spanning many pixels)."""
    import healpy as hp
    from scipy.special import eval_legendre

    nside = hp.npix2nside(usable.size)
    lmax = int(min(3 * nside - 1, max(64, 40 * math.pi / radius)))
    x = math.cos(radius)
    p = eval_legendre(np.arange(lmax + 2), x)
    ell = np.arange(1, lmax + 1)
    window = np.ones(lmax + 1)  # disc average: b_l = [P_{l-1}(x) - P_{l+1}(x)] / ((2l+1)(1-x))
    window[1:] = (p[ell - 1] - p[ell + 1]) / ((2 * ell + 1) * (1 - x))
    alm = hp.map2alm(usable.astype(np.float64), lmax=lmax, iter=1)
    alm = hp.almxfl(alm, window)
    cov = hp.alm2map(alm, nside, lmax=lmax)
    return np.clip(cov[pix], 0.0, 1.0)


#: Beams narrower than this many pixels (``healpy.nside2resol``) make the refinement warn, from
#: Nside :data:`FINE_BEAM_MIN_NSIDE` on, where it costs: the critical points crowd at the pixel
#: scale and the complete search slows down (Nside 512 and a 10′ beam, 1.5 pixels: 44 s on 2
#: cores, against 25 s for the same beam at Nside 1024 and 7 s for 20′ at Nside 512).
FINE_BEAM_PIXELS = 2.0
FINE_BEAM_MIN_NSIDE = 256


@with_numba_threads
def find_critical_points(sky, *, field: str = "T", method: str = "gradient", refine: bool = False, mask=None,
                         nu_min: float | None = None, nu_max: float | None = None,
                         min_disc_usable: float | None = None, disc_radius: float | None = None,
                         lmax: int | None = None, nthreads: int | None = None,
                         derivs: Derivatives | None = None, **deprecated) -> CriticalPoints:
    """Saddles, maxima and minima of one field of a sky (positions in radians, values in µK).

    Parameters
    ----------
    sky : Sky
        The sky; its ``mask`` (if any) is combined with ``mask``.
    field : {"T", "E", "B"}
    method : {"gradient", "neighbour"}
        See the module docstring.
    refine : bool or "exhaustive"
        Newton-refine to exact zeros of ∇f (:mod:`saddlestack.refine`): minima of |∇f|² that
        are not zeros are dropped, duplicates merged, and close pairs the grid misses
        recovered; the catalogue is checked against the winding of ∇f around every pixel of
        an Nside/64 grid, which certifies N_max + N_min − N_saddle = 2 on a full sky
        (``meta["newton"]["completion"]``; docs/theory.md). ``"exhaustive"`` seeds every
        pixel: 10–35× slower, and not complete either.
    mask : ndarray of bool (npix,), optional
        True = usable. A point is kept only if its pixel and all its neighbours are usable.
    nu_min, nu_max : float, optional
        Keep points with nu_min <= f/σ_f <= nu_max (σ_f: rms of f over the usable sky).
    min_disc_usable, disc_radius : float, optional
        Also require at least this usable fraction of the disc of radius ``disc_radius``
        (radians) about the point, e.g. the half-size of the stacking patch. The fraction is
        the mask smoothed by a disc in harmonic space (not the pixel count the stacker's
        ``min_patch_usable`` uses). ``min_coverage``/``coverage_radius`` are deprecated aliases.
    lmax : int, optional
        Band limit of the derivatives.
    derivs : Derivatives, optional
        Precomputed derivatives of this field (skips the transforms).

    Returns
    -------
    CriticalPoints
        Possibly empty, never None.
    """
    if not isinstance(sky, Sky):
        raise InputError(f"sky must be a saddlestack.Sky, got {type(sky).__name__}")
    check_choice(field, ("T", "E", "B"), "field")
    check_choice(method, METHODS, "method")
    if refine not in (False, True, "exhaustive"):
        raise InputError(f"refine must be False, True or 'exhaustive', got {refine!r}")
    if refine and method != "gradient":
        raise InputError("refine=True needs method='gradient' (it refines zeros of the gradient)")
    for old, new in (("min_coverage", "min_disc_usable"), ("coverage_radius", "disc_radius")):
        if old in deprecated:
            warnings.warn(f"find_critical_points({old}=) is deprecated; use {new}=", DeprecationWarning, stacklevel=2)
            if (min_disc_usable if new == "min_disc_usable" else disc_radius) is not None:
                raise InputError(f"pass {new}= or its deprecated alias {old}=, not both")
            value = deprecated.pop(old)
            min_disc_usable, disc_radius = ((value, disc_radius) if new == "min_disc_usable"
                                            else (min_disc_usable, value))
    if deprecated:
        raise InputError(f"find_critical_points() got unexpected keyword(s) {', '.join(sorted(deprecated))}")
    pixel = hpx.nside2resol(sky.nside)
    if refine is True and sky.nside >= FINE_BEAM_MIN_NSIDE and 0 < sky.fwhm < FINE_BEAM_PIXELS * pixel:
        warnings.warn(
            f"the {math.degrees(sky.fwhm) * 60:.3g}′ beam spans {sky.fwhm / pixel:.2g} pixels of Nside {sky.nside}: "
            "the field has critical points on the scale of the pixel, so the complete catalogue's searches "
            f"run long (measured, 2 cores: 10′ at Nside 512 took 44 s, 20′ there 7 s and 10′ at Nside 1024 "
            f"25 s); a beam of {FINE_BEAM_PIXELS:g} pixels or more ({math.degrees(FINE_BEAM_PIXELS * pixel) * 60:.3g}′ "
            f"here) or a finer Nside keeps them apart", PerformanceWarning, stacklevel=3)
    usable = sky.usable(mask)
    if nu_min is not None and nu_max is not None and not nu_min < nu_max:
        raise InputError(f"nu_min={nu_min} must be below nu_max={nu_max}")
    if (min_disc_usable is None) != (disc_radius is None):
        raise InputError("min_disc_usable and disc_radius go together")
    if min_disc_usable is not None and not (0 < min_disc_usable <= 1 and 0 < disc_radius < math.pi):
        raise InputError("min_disc_usable must be in (0, 1] and disc_radius in (0, pi) radians")
    if derivs is None:
        derivs = derivatives(sky, field=field, lmax=lmax, nthreads=nthreads)
    elif derivs.nside != sky.nside:
        raise InputError(f"derivs are at nside {derivs.nside}, the sky at nside {sky.nside}")
    nside = sky.nside
    sigma = float(np.std(derivs.value[usable])) if usable is not None else float(np.std(derivs.value))

    grad2 = derivs.grad2
    if not np.any(grad2):
        raise InputError(f"the {field} field is constant (its gradient is zero at every pixel): it has no isolated "
                         "critical points to find")
    if method == "gradient":
        pix = _grid_minima(grad2, nside)
    else:
        pmax, pmin = _grid_minima(-derivs.value, nside), _grid_minima(derivs.value, nside)
        pix = np.concatenate([pmax, pmin])
    order = np.argsort(pix, kind="stable")
    pix = pix[order]

    meta = {"nside": nside, "field": field, "method": method, "refine": refine, "sigma": sigma,
            "lmax": derivs.lmax, "sky": sky_fingerprint(sky), "masked": usable is not None,
            "nu_min": nu_min, "nu_max": nu_max, "min_disc_usable": min_disc_usable,
            "disc_radius": disc_radius}
    if refine:
        del grad2  # (the search does not need it: 0.1 GB at Nside 1024 it would hold)
        points = _refined(sky, field, lmax, derivs, pix, sigma, meta, nthreads, exhaustive=refine == "exhaustive")
    else:
        theta, phi = hpx.pix2ang(nside, pix)
        hess = derivs.hessian[:, pix].T
        if method == "gradient":
            kind = classify_hessian(hess)
        else:
            kind = np.where(np.isin(pix, pmax), "max", "min")
            if np.intersect1d(pmax, pmin).size:  # cannot happen for strict comparisons
                raise RuntimeError("a pixel is both a maximum and a minimum")
        points = _catalogue(theta, phi, kind, pix, derivs.value[pix], grad2[pix], hess, sigma, meta)
    keep = np.ones(len(points), bool)
    if usable is not None:
        keep &= _clear_of_mask(usable, points.pix, nside)
    if nu_min is not None:
        keep &= points.nu >= nu_min
    if nu_max is not None:
        keep &= points.nu <= nu_max
    if min_disc_usable is not None:
        base = usable if usable is not None else np.ones(12 * nside * nside, bool)
        keep &= _disc_usable(base, disc_radius, points.pix) >= min_disc_usable
    if not keep.all():
        points = points[keep]
    log.info("%r", points)
    return points


def _catalogue(theta, phi, kind, pix, value, grad2, hess, sigma, meta, converged=None) -> CriticalPoints:
    """The one place a CriticalPoints is assembled from per-point arrays (``hess``: (N, 3))."""
    eig, angle = hessian_frame(hess)
    return CriticalPoints(theta=theta, phi=phi, kind=kind, pix=pix, value=value, nu=value / sigma, grad2=grad2,
                          hessian=hess, eigenvalues=eig, angle=angle, laplacian=hess[:, 0] + hess[:, 1],
                          converged=converged, meta=meta)


def _refined(sky, field, lmax, derivs, grid_pix, sigma, meta, nthreads, *, exhaustive) -> CriticalPoints:
    """Catalogue of the exact roots of ∇f (:func:`saddlestack.refine.refine_points`), in RING pixel
    order; ``meta`` gains the refinement's statistics and how many grid candidates were not zeros."""
    from scipy.spatial import cKDTree

    from .refine import refine_points

    roots = refine_points(field_alm(sky, field=field, lmax=lmax), derivs, nthreads=nthreads, exhaustive=exhaustive)
    nside = derivs.nside
    pix = hpx.ang2pix(nside, roots.theta, roots.phi)
    # Grid candidates with no exact root within one pixel were minima of |∇f|², not zeros.
    if roots.theta.size and grid_pix.size:
        tree = cKDTree(hpx.ang2vec(roots.theta, roots.phi), balanced_tree=False)
        # (the bound stops each search just beyond one pixel, where dist becomes inf: the same
        # count; 0.22-0.31 s -> 0.12-0.21 s at Nside 1024)
        reach = hpx.nside2resol(nside)
        dist, _ = tree.query(np.transpose(hpx.pix2vec(nside, grid_pix)), k=1, workers=n_threads(nthreads),
                             distance_upper_bound=reach * (1 + 1e-9))
        not_zeros = int(np.count_nonzero(dist > reach))
    else:
        not_zeros = int(grid_pix.size)
    log.info("%d of %d grid candidates were not zeros of the gradient", not_zeros, grid_pix.size)
    meta = dict(meta, n_grid_candidates=int(grid_pix.size), n_grid_not_zeros=not_zeros,
                newton=roots.stats["newton"], n_roots_full_sky=int(roots.theta.size), tol=roots.stats["tol"],
                exhaustive=roots.stats["exhaustive"])
    order = np.lexsort((roots.phi, pix))
    hess = roots.hessian[:, order].T
    return _catalogue(roots.theta[order], roots.phi[order], classify_hessian(hess), pix[order],
                      roots.value[order], (roots.grad[:, order] ** 2).sum(0), hess, sigma, meta,
                      converged=np.ones(order.size, bool))


def _clear_of_mask(usable: np.ndarray, pix: np.ndarray, nside: int) -> np.ndarray:
    """True where the pixel and all its HEALPix neighbours are usable."""
    import ducc0

    nb = ducc0.healpix.Healpix_Base(nside, "RING").neighbors(pix, nthreads=n_threads())
    return usable[pix] & np.all(np.where(nb >= 0, usable[np.maximum(nb, 0)], True), axis=1)
