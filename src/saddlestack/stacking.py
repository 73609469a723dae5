"""Oriented and unoriented stacks of T, Q, U, Q_r, U_r, E, B (µK) on critical points.

Paper section 3.1 (oriented stacks on saddles) and Appendix A (unoriented stacks on hot
spots). Conventions, all in radians and µK, HEALPix RING, COSMO polarisation:

Frame
    At a point p₀ with orientation ``angle`` (the λ₊ eigenvector direction of
    :class:`~saddlestack.critical.CriticalPoints`, from e_θ towards e_φ) the patch axes are
    x̂ = cos(angle) e_θ + sin(angle) e_φ and ŷ = −sin(angle) e_θ + cos(angle) e_φ
    (right-handed about the outward normal; angle 0 gives x = e_θ, y = e_φ).
Projection
    Azimuthal equidistant: the patch point (x, y) = ϖ (cos ψ, sin ψ) is the sky direction
    n = cos ϖ p₀ + sin ϖ (cos ψ x̂ + sin ψ ŷ), with ϖ the geodesic distance from p₀ and ψ the
    angle from x̂ towards ŷ. Images are indexed ``[iy, ix]``; bins run over
    −size/2 ≤ x, y < size/2.
Polarisation
    (Q + iU)_patch(n) = (Q + iU)(n) e^{−2iβ(n)}, with β(n) the angle, from e_θ(n) towards
    e_φ(n), of x̂ parallel-transported from p₀ to n along the geodesic. Parallel transport
    along a great circle keeps the angle with the geodesic's tangent: x̂ makes the angle −ψ
    with the tangent t₀ at p₀, so β(n) = γ(n) − ψ, where γ(n) is the angle of the tangent t₁
    at n continuing the geodesic away from p₀ (t₁ ∝ (p₀·n) n − p₀, so
    γ = atan2(−p₀·e_φ(n), −p₀·e_θ(n))). At n = p₀, β = angle.
Radial Stokes
    Q_r + iU_r = (Q + iU)_patch e^{−2iψ} = (Q + iU)(n) e^{−2iγ(n)}, times ``radial_sign``
    (:data:`RADIAL_SIGN` = +1: Q_r > 0 radial, Q_r < 0 tangential, as in the paper; −1 gives
    the tangential-positive convention of WMAP 2011 and some Planck figures). Both samplers
    compute it with :func:`saddlestack.conventions.radial_rotation`, the one definition
    (:func:`radial_stokes` is its public form). ψ is undefined at ϖ = 0; a sample closer
    than :data:`~saddlestack.conventions.CENTRE_EPS` to the centre contributes
    Q_r = U_r = 0 (the limit of their azimuthal average), so the central bins are averages
    of the other samples and never NaN.

Samplers
    ``"pixel"`` (default, fast): every map pixel whose centre falls in the patch is added to
    the bin holding its (x, y), its Q, U rotated with β of its own centre. A bin is then
    the mean of the field over the pixel centres that fell in it (≈ an area average over
    the bin). ``"exact"``: the band-limited field is evaluated from ``sky.alm`` at the bin
    centres (or ``oversample``² sub-bin centres) of every patch with
    ``ducc0.sht.synthesis_general``.

Empty selections return an all-zero :class:`Stack` with ``n_points == 0`` and emit a
``RuntimeWarning`` (not an error: an empty ν-bin in a sweep is a result, not a bug).
"""
from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _healpix as hpx
from .conventions import CENTRE_EPS, RADIAL_SIGN, check_radial_sign, radial_rotation, radial_stokes
from .critical import CriticalPoints
from .errors import InputError, check_choice
from .sky import Sky, sky_fingerprint
from .threads import n_threads, numba_threads

__all__ = ["Stack", "stack", "stack_groups", "stack_weighted_and_plain", "combine", "radial_stokes", "RADIAL_SIGN", "FIELDS",
           "ORIENTATIONS", "METHODS"]

log = logging.getLogger(__name__)


#: Fields that can be stacked. E and B are the scalar (spin-0) E/B maps.
FIELDS = ("T", "Q", "U", "Qr", "Ur", "E", "B")
POL_FIELDS = ("Q", "U", "Qr", "Ur", "E", "B")
ORIENTATIONS = ("hessian", "random", "natural")
METHODS = ("auto", "pixel", "exact")

MIN_SIZE = math.radians(0.1)
MAX_SIZE = math.radians(20.0)
MIN_NPIX = 8
MAX_NPIX = 4096
_EXACT_EPSILON = 1e-10   # ducc0 synthesis_general accuracy of the exact sampler
_EXACT_CHUNK = 1 << 21   # samples per synthesis_general call


@dataclass(frozen=True, eq=False)
class Stack:
    """Stacked images in µK on a flat (x, y) grid in radians (struct of arrays).

    Attributes
    ----------
    images : dict of str -> ndarray (npix, npix)
        Mean of each field per bin, µK, indexed ``[iy, ix]`` (0 where ``hits == 0``).
    x, y : ndarray (npix,)
        Bin centres, radians (x along axis 1, y along axis 0), symmetric about 0.
    hits : ndarray of int (npix, npix)
        Map pixels (pixel sampler) or samples (exact sampler) that fell in each bin,
        summed over the points.
    n_points : int
        Number of points stacked.
    meta : dict
        kind, orientation (and ``oriented``, True for "hessian"), size (rad), npix, method,
        fwhm (rad), radial_sign, fields, sky fingerprint and nside, masking settings
        (masked, min_patch_usable, n_input, n_dropped).
    """

    images: dict
    x: np.ndarray
    y: np.ndarray
    hits: np.ndarray
    n_points: int
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        images = {k: np.asarray(v, dtype=np.float64) for k, v in dict(self.images).items()}
        x = np.asarray(self.x, dtype=np.float64)
        y = np.asarray(self.y, dtype=np.float64)
        hits = np.asarray(self.hits, dtype=np.int64)
        shape = (y.size, x.size)
        for name, img in images.items():
            if img.shape != shape:
                raise InputError(f"Stack image {name!r} has shape {img.shape}, expected {shape}")
        if hits.shape != shape:
            raise InputError(f"Stack hits has shape {hits.shape}, expected {shape}")
        normalised = dict(images=images, x=x, y=y, hits=hits, n_points=int(self.n_points), meta=dict(self.meta))
        for name, value in normalised.items():
            object.__setattr__(self, name, value)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.images[name]
        except KeyError:
            raise KeyError(f"no {name!r} image in this stack; it has {', '.join(self.images)}") from None

    def __contains__(self, name) -> bool:
        return name in self.images

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.images)

    @property
    def size(self) -> float:
        """Full side of the patch, radians."""
        return float(self.meta.get("size", (self.x[-1] - self.x[0]) * self.x.size / max(self.x.size - 1, 1)))

    def radius(self) -> np.ndarray:
        """ϖ of each bin centre, radians, shape (npix, npix)."""
        return np.hypot(self.x[None, :], self.y[:, None])

    def azimuth(self) -> np.ndarray:
        """ψ of each bin centre (from x towards y), radians, shape (npix, npix)."""
        return np.arctan2(self.y[:, None], self.x[None, :])

    def __repr__(self) -> str:
        return (f"Stack({self.n_points} points, {', '.join(self.images)}; "
                f"{math.degrees(self.size):.3g} deg at {self.x.size}x{self.y.size}, "
                f"kind={self.meta.get('kind')}, orientation={self.meta.get('orientation')}, "
                f"method={self.meta.get('method')})")

    # -- persistence ---------------------------------------------------------
    def save(self, path, *, overwrite: bool = True) -> None:
        """Write a multi-extension FITS file, atomically (:func:`saddlestack.io.write_stack`)."""
        from .io import write_stack

        write_stack(self, path, overwrite=overwrite)

    @classmethod
    def load(cls, path) -> "Stack":
        """Read a stack written by :meth:`save` (:func:`saddlestack.io.read_stack`)."""
        from .io import read_stack

        fields = read_stack(path)
        centres = _bin_centres(fields.pop("size"), fields.pop("npix"))
        return cls(**fields, x=centres, y=centres.copy())


def _bin_centres(size: float, npix: int) -> np.ndarray:
    dx = size / npix
    return -0.5 * size + dx * (np.arange(npix) + 0.5)


# -- public entry point --------------------------------------------------------------------------
def combine(stacks, weights=None, *, meta: dict | None = None) -> Stack:
    """One stack from stacks of disjoint point sets on the same grid (µK).

    Each bin is Σ_i w_i hits_i img_i / Σ_i w_i hits_i: with unit weights exactly the stack of
    all the points together (up to the order of the float sums); with a weight per stack, the
    weighted mean of piecewise-constant point weights. ``hits`` and ``n_points`` add up; the
    meta is the first non-empty stack's, updated with ``meta``.
    """
    stacks = [st for st in stacks]
    weights = np.ones(len(stacks)) if weights is None else np.asarray(weights, dtype=np.float64)
    if weights.shape != (len(stacks),) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise InputError(f"weights must be {len(stacks)} finite non-negative numbers, one per stack")
    used = [(st, w) for st, w in zip(stacks, weights) if st.n_points > 0 and w > 0]
    if any(st.meta.get("weighted") for st, _ in used):
        raise InputError("combine: a stack made with point weights keeps no per-bin weight sums; "
                         "stack all its points in one call")
    if not used:
        raise InputError("combine: no stack with points and a positive weight")
    first = used[0][0]
    for st, _ in used[1:]:
        if st.fields != first.fields or st.hits.shape != first.hits.shape or not (
                np.array_equal(st.x, first.x) and np.array_equal(st.y, first.y)):
            raise InputError("combine: the stacks differ in their fields or grids")
    den = sum(w * st.hits.astype(np.float64) for st, w in used)
    safe = np.where(den > 0, den, 1.0)
    images = {f: np.where(den > 0, sum(w * st.hits * st.images[f] for st, w in used) / safe, 0.0)
              for f in first.fields}
    return Stack(images=images, x=first.x, y=first.y, hits=sum(st.hits for st, _ in used),
                 n_points=int(sum(st.n_points for st, _ in used)), meta=dict(first.meta, **(meta or {})))


def stack(sky: Sky, points: CriticalPoints, *, size: float = math.radians(4.0), npix: int = 80,
          orientation: str | None = None, fields=("T", "Q", "U", "Qr", "Ur"), mask=None,
          method: str = "auto", oversample: int = 1, rng=None, radial_sign: int = RADIAL_SIGN,
          min_patch_usable: float | None = None, weights=None, progress: bool = False,
          nthreads: int | None = None, oriented: bool | None = None, min_coverage: float | None = None,
          _pair: bool = False, _groups=None, _eb=None) -> Stack:
    """Stack sky patches (µK) around critical points, oriented or not (paper §3.1, App. A).

    Parameters
    ----------
    sky : Sky
        T, Q, U maps in µK (RING, COSMO).
    points : CriticalPoints
        Catalogue found on this sky (``meta["nside"]`` and ``meta["sky"]``, when present,
        must match it).
    size : float
        Full side of the square patch, radians, 0.1°..20° (default 4°).
    npix : int
        Bins per side (>= 8).
    orientation : {"hessian", "random", "natural"}, optional
        Patch orientation: the frame of each point's Hessian, x along λ₊ (its ``angle``;
        the default, paper §3.1), uniform random angles in [0, 2π) drawn from ``rng``
        (App. A), or the natural (e_θ, e_φ) frame.
    fields : sequence of {"T", "Q", "U", "Qr", "Ur", "E", "B"}
        Fields to stack; Q, U in the patch frame, Qr, Ur radial Stokes, E, B scalar maps.
    mask : ndarray of bool (npix_map,), optional
        True = usable; combined with ``sky.mask``. Masked pixels (samples) are skipped.
    method : {"auto", "pixel", "exact"}
        "auto" is "pixel". "exact" needs ``sky.alm``.
    oversample : int
        Exact sampler only: evaluate oversample² sub-bin centres per bin.
    rng : numpy.random.Generator, int or None
        For ``orientation="random"``.
    radial_sign : {+1, −1}
        Sign convention of Qr, Ur (:func:`radial_stokes`).
    min_patch_usable : float in [0, 1], optional
        Drop points whose patch has a smaller usable fraction (of the pixels whose centres
        fall in it, or of the samples).
    weights : array_like (len(points),), optional
        Non-negative weight of each point: each bin is then Σ_i w_i Σ_pix f / Σ_i w_i n_i (n_i
        the point's samples in the bin). ``hits`` stays the plain count of samples; ``meta``
        gains ``weighted`` = True and ``n_eff`` = (Σw)²/Σw² over the points stacked.
        A weighted stack cannot be :func:`combine`-d (it keeps no per-bin weight sums).
    progress : bool
        tqdm bar over chunks of points.
    nthreads : int, optional
        Threads (numba kernel and ducc0), default all cores or ``$SADDLESTACK_THREADS``.
    oriented : bool, optional
        Deprecated alias (one release): True is ``orientation="hessian"``, False
        ``"natural"``. Passing it with ``orientation`` is an error.
    min_coverage : float, optional
        Deprecated alias (one release) of ``min_patch_usable``.

    Returns
    -------
    Stack
        (With the private ``_pair``, see :func:`stack_weighted_and_plain`; with the private
        ``_groups``, a list of stacks, see :func:`stack_groups`. The private ``_eb`` is
        :func:`eb_maps` of this sky and these fields, made once for several stacks.)
    """
    if not isinstance(sky, Sky):
        raise InputError(f"sky must be a saddlestack.Sky, got {type(sky).__name__}")
    if not isinstance(points, CriticalPoints):
        raise InputError(f"points must be saddlestack CriticalPoints, got {type(points).__name__}")
    size, npix = _check_grid(size, npix)
    fields = _check_fields(fields, sky)
    method = check_choice(method, METHODS, "method")
    method = "pixel" if method == "auto" else method
    if method == "exact" and sky.alm is None:
        raise InputError("the exact sampler needs alm: this sky has no stored harmonic coefficients "
                         "(use method='pixel')")
    if int(oversample) != oversample or oversample < 1 or oversample > 16:
        raise InputError(f"oversample must be an integer in 1..16, got {oversample!r}")
    oversample = int(oversample)
    radial_sign = check_radial_sign(radial_sign)
    if oriented is not None:
        oriented = "hessian" if oriented else "natural"
    orientation = _renamed(orientation, "orientation", oriented, "oriented")
    orientation = check_choice("hessian" if orientation is None else orientation, ORIENTATIONS, "orientation")
    min_patch_usable = _renamed(min_patch_usable, "min_patch_usable", min_coverage, "min_coverage")
    if min_patch_usable is not None:
        min_patch_usable = float(min_patch_usable)
        if not 0.0 <= min_patch_usable <= 1.0:
            raise InputError(f"min_patch_usable must be in [0, 1], got {min_patch_usable!r}")
    fingerprint = sky_fingerprint(sky)
    _check_catalogue(points, sky, fingerprint)
    weights = _check_weights(weights, len(points))
    usable = sky.usable(mask)

    # "orientation" is the record; "oriented" (a bool) stays while plots and pipeline read it
    meta = {"kind": points.meta.get("selection"), "catalogue_field": points.meta.get("field"),
            "orientation": orientation, "oriented": orientation == "hessian", "size": size,
            "npix": npix, "method": method, "oversample": oversample if method == "exact" else 1,
            "fwhm": float(sky.fwhm), "radial_sign": radial_sign, "fields": list(fields),
            "sky": fingerprint, "nside": sky.nside, "masked": usable is not None,
            "min_patch_usable": min_patch_usable, "n_input": len(points),
            "radial_centre": f"samples within {CENTRE_EPS:g} rad of the centre add Qr = Ur = 0"}
    if weights is not None:
        meta["weighted"] = True
    centres = _bin_centres(size, npix)
    if len(points) == 0:
        warnings.warn("stack: the point selection is empty; returning an all-zero stack with n_points=0",
                      RuntimeWarning, stacklevel=2)
        return _empty_pair(fields, centres, meta) if _pair else _empty(fields, centres, meta)

    if _groups is None:
        groups, rngs = np.zeros(len(points), np.int64), [rng]
    else:
        groups, rngs = _groups
    if orientation == "random" and len(rngs) > 1:  # each group's angles from its own stream
        angle = np.empty(len(points))
        for k, stream in enumerate(rngs):
            members = groups == k
            angle[members] = _random_angles(stream, int(members.sum()))
    else:
        angle = _angles(points, orientation, rngs[0])
    nth = n_threads(nthreads)
    plain = None  # the plain sums of a pair (stack_weighted_and_plain checked weights and method)
    if method == "pixel":
        sums, hits, wsum, used, plain = _pixel_sums(sky, points, angle, fields, usable, size, npix, radial_sign,
                                                    min_patch_usable, progress, nth, weights, pair=_pair,
                                                    groups=groups, ngroups=len(rngs), eb=_eb)
    else:
        sums, hits, wsum, used = _exact_sums(sky, points, angle, fields, usable, size, npix,
                                             oversample, radial_sign, min_patch_usable, progress, nth, weights)
        sums, hits, wsum = sums[None], hits[None], wsum[None]
    out = []
    for k in range(len(rngs)):
        members = groups == k
        out.append(_finish(sums[k], hits[k], wsum[k], used[members], None if plain is None else plain[k],
                           dict(meta, n_input=int(members.sum())), centres, fields,
                           None if weights is None else weights[members], _pair, logged=_groups is None))
    if _groups is not None and out:
        first = out[0][0] if _pair else out[0]
        log.info("%d stacks by group (%s points in all): %r, ...", len(out),
                 f"{sum((o[0] if _pair else o).n_points for o in out):,}", first)
    return out if _groups is not None else out[0]


def _finish(sums, hits, wsum, used, plain, meta, centres, fields, weights, pair, logged=True):
    """The :class:`Stack` (or pair) of one group of points from its sums (see :func:`stack`);
    logged at INFO (``logged``) or, one of a group's (:func:`stack_groups` logs them once), at DEBUG."""
    n_input = len(used)
    n_used = int(used.sum())
    meta["n_dropped"] = n_input - n_used
    if weights is not None:
        w_used = weights[used]
        meta["n_eff"] = float(w_used.sum() ** 2 / np.sum(w_used ** 2)) if np.any(w_used > 0) else 0.0
    if n_used == 0:
        warnings.warn(f"stack: all {n_input} points fall below min_patch_usable={meta['min_patch_usable']}; "
                      "returning an all-zero stack with n_points=0", RuntimeWarning, stacklevel=3)
        return _empty_pair(fields, centres, meta) if pair else _empty(fields, centres, meta)
    out = Stack(images=_means(sums, wsum, fields), x=centres, y=centres.copy(), hits=hits, n_points=n_used,
                meta=meta)
    log.log(logging.INFO if logged else logging.DEBUG, "%r", out)
    if pair:
        meta = {k: v for k, v in meta.items() if k not in ("weighted", "n_eff")}
        return out, Stack(images=_means(plain, hits, fields), x=centres.copy(), y=centres.copy(), hits=hits.copy(),
                          n_points=n_used, meta=meta)
    return out


def stack_groups(sky: Sky, points: CriticalPoints, groups, *, rng=None, **kwargs) -> dict:
    """Stacks of the points of each group, in one pass over all their patches (pixel sampler).

    The same stacks as one :func:`stack` call per group (``points[groups == g]``), up to the
    order of the float sums, without a call's start and end per group: its threads wait at
    each call's end for the slowest one (48 jackknife regions of 100k saddles at Nside 1024
    took 4-18% longer as 48 calls than as one on 2 threads).

    Parameters
    ----------
    sky, points
        As for :func:`stack`.
    groups : array_like of int (len(points),)
        Group label of each point (for example :func:`saddlestack.theory.compare.region_of`).
    rng : int, numpy.random.Generator or None
        For ``orientation="random"``. An int seed gives group g the stream
        ``numpy.random.default_rng((rng, g))``, independent of the other groups (so a
        group's angles do not depend on which groups are present); a Generator (or None)
        draws the groups' angles in turn, in increasing label order.
    **kwargs
        Any other argument of :func:`stack`.

    Returns
    -------
    dict of int -> Stack
        One stack per label present, in increasing label order; a stack is empty (with a
        ``RuntimeWarning``) only when ``min_patch_usable`` drops all its points.
    """
    if not isinstance(points, CriticalPoints):
        raise InputError(f"points must be saddlestack CriticalPoints, got {type(points).__name__}")
    try:
        groups = np.asarray(groups)
        ok = groups.shape == (len(points),) and (groups.size == 0 or np.issubdtype(groups.dtype, np.integer))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"groups must be one integer label per point ({len(points)}), "
                         f"got {getattr(groups, 'shape', groups)!r}")
    labels, inverse = np.unique(groups, return_inverse=True)
    if labels.size == 0:
        return {}
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        rngs = [np.random.default_rng((int(rng), int(g))) for g in labels]
    else:
        rngs = [np.random.default_rng(rng)] * labels.size
    if kwargs.get("method", "auto") not in ("auto", "pixel") or kwargs.get("_pair"):
        return {int(g): stack(sky, points[inverse == k], rng=rngs[k], **kwargs) for k, g in enumerate(labels)}
    stacks = stack(sky, points, rng=rngs[0], _groups=(inverse.astype(np.int64), rngs), **kwargs)
    return dict(zip((int(g) for g in labels), stacks))


def _means(sums, denom, fields) -> dict:
    """Per-bin means sums / denom of each field (0 where nothing fell)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return {f: np.where(denom > 0, sums[k] / np.where(denom > 0, denom, 1.0), 0.0) for k, f in enumerate(fields)}


def stack_weighted_and_plain(sky: Sky, points: CriticalPoints, weights, **kwargs) -> tuple[Stack, Stack]:
    """The weighted stack of :func:`stack` (``weights=``) and the plain stack of the same points,
    from one pass over their patches (pixel sampler only): the second stack costs one more
    accumulator update per field and sample instead of a second pass. Both are what two
    separate calls give (same angles for random orientations only from the same ``rng``
    state: here they are drawn once, for both). ``kwargs`` as for :func:`stack`.
    """
    if kwargs.get("method", "auto") not in ("auto", "pixel"):
        raise InputError("stack_weighted_and_plain: only the pixel sampler (method='pixel') stacks both in one pass")
    if weights is None:
        raise InputError("stack_weighted_and_plain: weights are required")
    return stack(sky, points, weights=weights, _pair=True, **kwargs)


# -- validation ----------------------------------------------------------------------------------
def _check_grid(size, npix):
    try:
        size = float(size)
    except (TypeError, ValueError):
        raise InputError(f"size must be the patch side in radians, got {size!r}") from None
    if not math.isfinite(size) or size < MIN_SIZE * (1 - 1e-12) or size > MAX_SIZE * (1 + 1e-12):
        raise InputError(f"size={size!r} rad ({math.degrees(size) if math.isfinite(size) else size:.4g} deg) "
                         "is outside 0.1..20 deg (radians expected)")
    try:
        ok = int(npix) == npix
    except (TypeError, ValueError):
        ok = False
    if not ok or not MIN_NPIX <= npix <= MAX_NPIX:
        raise InputError(f"npix must be an integer in {MIN_NPIX}..{MAX_NPIX} bins per side, got {npix!r}")
    return size, int(npix)


def _check_fields(fields, sky: Sky) -> tuple[str, ...]:
    fields = (fields,) if isinstance(fields, str) else tuple(fields)
    unknown = [f for f in fields if f not in FIELDS]
    if unknown or not fields:
        raise InputError(f"fields must name one or more of {', '.join(FIELDS)}; got {fields!r}")
    if len(set(fields)) != len(fields):
        raise InputError(f"fields has duplicates: {fields}")
    pol = [f for f in fields if f in POL_FIELDS]
    if pol and not sky.has_polarization:
        raise InputError(f"fields {pol} need polarisation, but this sky is temperature-only (Q = U = 0)")
    return fields


def _check_weights(weights, n: int):
    if weights is None:
        return None
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("weights must be an array of numbers, one per point") from None
    if w.shape != (n,):
        raise InputError(f"weights must have one entry per point ({n}), got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or (n and not np.any(w > 0)):
        raise InputError("weights must be finite, non-negative and not all zero")
    return np.ascontiguousarray(w)


def _renamed(value, name, old_value, old_name):
    """``value`` of keyword ``name``, or of its deprecated alias ``old_name`` (DeprecationWarning)."""
    if old_value is None:
        return value
    if value is not None:
        raise InputError(f"pass {name}= alone: {old_name}= is its deprecated alias, not a second setting")
    warnings.warn(f"stack({old_name}=...) is deprecated and goes in the next release; "
                  f"pass {name}={old_value!r}", DeprecationWarning, stacklevel=3)
    return old_value


def _check_catalogue(points: CriticalPoints, sky: Sky, fingerprint: str) -> None:
    nside = points.meta.get("nside")
    if nside is not None and int(nside) != sky.nside:
        raise InputError(f"points were found at nside {nside} but the sky has nside {sky.nside}; "
                         "find the critical points on this sky")
    other = points.meta.get("sky")
    if other is not None and other != fingerprint:
        raise InputError(f"points come from another sky (fingerprint {other}, this sky {fingerprint}); "
                         "find the critical points on this sky")


def _angles(points: CriticalPoints, orientation: str, rng) -> np.ndarray:
    if orientation == "hessian":
        return np.asarray(points.angle, np.float64)
    if orientation == "natural":
        return np.zeros(len(points))
    return _random_angles(rng, len(points))


def _random_angles(rng, n: int) -> np.ndarray:
    """n uniform orientations in [0, 2π) from ``rng`` (seed, Generator or None)."""
    return np.random.default_rng(rng).uniform(0.0, 2.0 * math.pi, n)


def _empty_pair(fields, centres, meta) -> tuple[Stack, Stack]:
    return _empty(fields, centres, meta), _empty(fields, centres.copy(), dict(meta))


def _empty(fields, centres, meta) -> Stack:
    shape = (centres.size, centres.size)
    meta["n_dropped"] = meta.get("n_dropped", 0)
    return Stack(images={f: np.zeros(shape) for f in fields}, x=centres, y=centres.copy(),
                 hits=np.zeros(shape, np.int64), n_points=0, meta=meta)


def _progress(total: int, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="pt", desc="stack", disable=not enabled)


def eb_maps(sky: Sky, fields, nthreads: int | None = None) -> np.ndarray:
    """Scalar E, B maps (µK, (2, npix); the rows of the fields not in ``fields`` zero) at the
    sky's nside, as the pixel sampler stacks them: spin-0 synthesis of the E/B coefficients
    (analysed from Q, U when the sky has none). For several stacks of one sky in E or B, made
    once and passed to each as ``_eb`` (the main job: each synthesis is ~1.4 s at Nside 1024)."""
    nthreads = n_threads(nthreads)
    if "E" not in fields and "B" not in fields:
        return np.zeros((0, 0))
    from .sims import synthesize

    eb_alm = _eb_alm(sky)
    out = np.zeros((2, sky.npix))
    for row, name in enumerate("EB"):
        if name in fields:
            out[row] = synthesize(eb_alm[row], sky.nside, nthreads=nthreads)
    return out


def _eb_alm(sky: Sky) -> np.ndarray:
    if sky.alm is not None:
        return sky.alm[1:3]
    from .sims import analyse

    maps = sky.maps if sky.mask is None else np.where(sky.mask, sky.maps, 0.0)
    log.info("no alm stored with the sky: least-squares analysis of Q, U for the E/B maps")
    return analyse(maps[1:])[0]


# -- pixel sampler -------------------------------------------------------------------------------
def _slots(fields) -> np.ndarray:
    from ._stack_kernels import SLOT_ORDER

    return np.array([fields.index(f) + 1 if f in fields else -1 for f in SLOT_ORDER], np.int64)


def _chunk_bounds(counts, nth: int, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """Chunks of the points, each within one group (``counts``: points of each group, in
    order): a few chunks per thread and batch (they balance the threads' load), and never
    fewer than one per group. Returns the bounds (nchunk + 1) and each chunk's group."""
    total = int(sum(counts))
    per = max(16, -(-min(batch, total) // (4 * nth)))
    bounds, owner, start = [np.zeros(1, np.int64)], [], 0
    for g, n in enumerate(counts):
        k = max(1, round(n / per))
        bounds.append(start + (n * np.arange(1, k + 1, dtype=np.int64)) // k)
        owner.append(np.full(k, g, np.int64))
        start += n
    return np.concatenate(bounds), np.concatenate(owner)


def _batches(bounds: np.ndarray, batch: int, max_chunks: int):
    """Consecutive runs [c0, c1) of chunks holding about ``batch`` points and at most
    ``max_chunks`` chunks (one accumulator each): the progress bar's steps, and the memory cap."""
    c0, nchunk = 0, bounds.size - 1
    while c0 < nchunk:
        c1 = c0 + 1
        while c1 < nchunk and c1 - c0 < max_chunks and bounds[c1 + 1] - bounds[c0] <= batch:
            c1 += 1
        yield c0, c1
        c0 = c1


def _pixel_sums(sky, points, angle, fields, usable, size, npix, sign, min_usable, progress, nth, weights,
                pair, groups, ngroups, eb=None):
    """Sums of the pixel sampler, per group of points (``groups``: 0..ngroups−1 per point):
    sums, hits, wsum, plain with a leading group axis; used per point."""
    from . import _compile_ahead
    from ._stack_kernels import asin_ratio_coefficients, pixel_stack, ring_layout

    rings = tuple(ring_layout(sky.nside))  # a plain tuple for the kernel (see RingLayout)
    if eb is None:
        eb = eb_maps(sky, fields, nth)
    elif "E" not in fields and "B" not in fields:
        eb = np.zeros((0, 0))
    elif np.shape(eb) != (2, sky.npix):
        raise InputError(f"_eb must be eb_maps() of this sky, shape (2, {sky.npix}); got {np.shape(eb)}")
    mask = np.zeros(0, bool) if usable is None else np.ascontiguousarray(usable)
    slots = _slots(fields)
    rcoef = asin_ratio_coefficients(math.sin(math.sqrt(0.5) * size) ** 2)
    # Points in NESTED (z-order) sequence (within each group): consecutive patches overlap, so
    # the map pixels a thread reads stay in its cache (faster than the catalogue's ring order).
    nest = hpx.ang2pix(sky.nside, points.theta, points.phi, nest=True)
    order = np.lexsort((nest, groups)) if ngroups > 1 else np.argsort(nest, kind="stable")
    theta0 = np.ascontiguousarray(points.theta[order], np.float64)
    phi0 = np.ascontiguousarray(points.phi[order], np.float64)
    angle = np.ascontiguousarray(np.asarray(angle)[order], np.float64)
    weighted = 0 if weights is None else 2 if pair else 1  # the kernel's modes
    pweight = np.ascontiguousarray(weights[order]) if weighted else np.ones(theta0.size)
    npts = theta0.size
    nbin2 = npix * npix
    nf = len(fields)
    nslot = nf + 1 + (weighted > 0) + (nf if weighted == 2 else 0)
    n_in = np.zeros(npts, np.int64)
    n_use = np.zeros(npts, np.int64)
    keep = np.ones(npts, bool)
    batch = max(1024, -(-npts // 50)) if progress else npts
    bounds, owner = _chunk_bounds(np.bincount(groups, minlength=ngroups), nth, batch)
    max_chunks = max(1, (256 << 20) // (8 * nbin2 * nslot))  # 256 MB of accumulators at most
    steps = list(_batches(bounds, batch, max_chunks))

    _compile_ahead.wait()  # a first run's second process compiling this kernel, if it is at it

    def run(c0, c1, count_only, acc):
        pixel_stack(theta0, phi0, angle, keep, rings, sky.maps, eb, mask, slots, 0.5 * size, npix, float(sign),
                    rcoef, count_only, acc, bounds[c0:c1 + 1], n_in, n_use, pweight, weighted)

    total = np.zeros((ngroups, nbin2, nslot))
    with numba_threads(nth):
        # the coverage pass (~45% of a stacking pass) only where pixels can be unusable: without
        # a mask every pixel is usable and the rule keeps the patches that hold a pixel, found
        # by the stacking pass itself (a patch without pixels adds nothing to the sums)
        if min_usable is not None and mask.size:
            for c0, c1 in steps:
                run(c0, c1, True, np.zeros((c1 - c0, 1, 1)))
            keep = (n_use >= min_usable * n_in) & (n_in > 0)
        acc = np.empty((max(c1 - c0 for c0, c1 in steps), nbin2, nslot))
        bar = _progress(npts, progress)
        try:
            for c0, c1 in steps:
                acc[:c1 - c0] = 0.0
                run(c0, c1, False, acc[:c1 - c0])
                for c in range(c0, c1):
                    total[owner[c]] += acc[c - c0]
                bar.update(int(bounds[c1] - bounds[c0]))
        finally:
            bar.close()
    if min_usable is not None and not mask.size:
        keep = n_in > 0
    sums = np.ascontiguousarray(total[:, :, 1:1 + nf].transpose(0, 2, 1)).reshape(ngroups, nf, npix, npix)
    plain = (np.ascontiguousarray(total[:, :, nf + 2:].transpose(0, 2, 1)).reshape(ngroups, nf, npix, npix)
             if weighted == 2 else None)
    if weighted:
        hits = np.rint(total[:, :, nf + 1]).astype(np.int64).reshape(ngroups, npix, npix)
        wsum = total[:, :, 0].reshape(ngroups, npix, npix)
    else:
        hits = np.rint(total[:, :, 0]).astype(np.int64).reshape(ngroups, npix, npix)
        wsum = hits
    used = np.empty(npts, bool)
    used[order] = keep
    return sums, hits, wsum, used, plain


# -- exact sampler -------------------------------------------------------------------------------
def _sample_offsets(size: float, npix: int, oversample: int):
    """(x, y) of the sample points and the flat bin index of each, radians."""
    sub = npix * oversample
    c = _bin_centres(size, sub)
    xs, ys = np.meshgrid(c, c)  # [iy, ix]
    iy, ix = np.meshgrid(np.arange(sub) // oversample, np.arange(sub) // oversample, indexing="ij")
    return xs.ravel(), ys.ravel(), (iy * npix + ix).ravel()


def _sample_geometry(theta0, phi0, angle, xs, ys):
    """Sky positions of patch samples and their spin-2 rotation factors.

    Returns theta, phi (npts, ns), e^{-2iβ} (complex, npts × ns: sky to patch frame) and
    cos 2γ, sin 2γ (npts × ns: the radial angle of each sample in its own (e_θ, e_φ)
    frame; both 0 at the centre, where Q_r = U_r = 0).
    """
    st0, ct0 = np.sin(theta0)[:, None], np.cos(theta0)[:, None]
    sp0, cp0 = np.sin(phi0)[:, None], np.cos(phi0)[:, None]
    ca, sa = np.cos(angle)[:, None], np.sin(angle)[:, None]
    p0 = np.stack(np.broadcast_arrays(st0 * cp0, st0 * sp0, ct0), -1)
    et = np.stack(np.broadcast_arrays(ct0 * cp0, ct0 * sp0, -st0), -1)
    ep = np.stack(np.broadcast_arrays(-sp0, cp0, np.zeros_like(cp0)), -1)
    xhat = ca[..., None] * et + sa[..., None] * ep
    yhat = -sa[..., None] * et + ca[..., None] * ep
    w = np.hypot(xs, ys)
    sinc = np.where(w > 0, np.sin(w) / np.where(w > 0, w, 1.0), 1.0)
    n = (np.cos(w)[None, :, None] * p0 + (sinc * xs)[None, :, None] * xhat
         + (sinc * ys)[None, :, None] * yhat)
    theta = np.arctan2(np.hypot(n[..., 0], n[..., 1]), n[..., 2])
    phi = np.mod(np.arctan2(n[..., 1], n[..., 0]), 2 * math.pi)
    # A sample at the centre is p₀ itself; there Q, U must be synthesised in the frame of
    # p₀'s own (θ₀, φ₀), the frame in which β = angle. At θ₀ = 0, n = (0, 0, 1) exactly and
    # atan2 returns φ = 0 whatever φ₀, which would rotate the central Q, U by 2φ₀.
    at_centre = np.broadcast_to((w < CENTRE_EPS)[None, :], theta.shape)
    theta = np.where(at_centre, np.broadcast_to(theta0[:, None], theta.shape), theta)
    phi = np.where(at_centre, np.broadcast_to(np.mod(phi0, 2 * math.pi)[:, None], phi.shape), phi)
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    # A + iB ∝ direction of the geodesic leaving p₀ at n, in n's (e_θ, e_φ) frame
    aa = -(p0[..., 0] * ct * cp + p0[..., 1] * ct * sp - p0[..., 2] * st)
    bb = -(-p0[..., 0] * sp + p0[..., 1] * cp)
    centre = (w < CENTRE_EPS)[None, :] | (aa * aa + bb * bb < CENTRE_EPS**2)
    ab = np.where(centre, 1.0, aa - 1j * bb)
    rot_g = ab * ab / np.abs(ab) ** 2                     # e^{-2iγ} = cos 2γ − i sin 2γ
    e2psi = np.where(w > 0, (xs + 1j * ys) / np.where(w > 0, w, 1.0), 1.0) ** 2  # e^{2iψ}
    rot_b = rot_g * e2psi[None, :]                         # e^{-2iβ} = e^{-2iγ} e^{2iψ}
    rot_b = np.where(centre, np.exp(-2j * angle)[:, None], rot_b)
    rot_g = np.where(centre, 0.0, rot_g)
    return theta, phi, rot_b, rot_g.real, -rot_g.imag


def _exact_sums(sky, points, angle, fields, usable, size, npix, oversample, sign, min_usable, progress, nth,
                weights):
    import ducc0

    xs, ys, bins = _sample_offsets(size, npix, oversample)
    ns = xs.size
    lmax = sky.lmax
    base = ducc0.healpix.Healpix_Base(sky.nside, "RING") if usable is not None else None
    need_pol = any(f in fields for f in ("Q", "U", "Qr", "Ur"))
    scalar_rows = {"T": 0, "E": 1, "B": 2}
    nbin2 = npix * npix
    sums = np.zeros((len(fields), nbin2))
    hits = np.zeros(nbin2, np.int64)
    wsum = np.zeros(nbin2)
    npts = len(points)
    per_call = max(1, _EXACT_CHUNK // ns)
    used = np.zeros(npts, bool)
    bar = _progress(npts, progress)
    try:
        for lo in range(0, npts, per_call):
            sl = slice(lo, min(lo + per_call, npts))
            theta, phi, rot_b, c2g, s2g = _sample_geometry(points.theta[sl], points.phi[sl], angle[sl], xs, ys)
            m = theta.shape[0]
            loc = np.stack([theta.ravel(), phi.ravel()], -1)
            if base is not None:
                good = usable[base.ang2pix(loc)].reshape(m, ns)
            else:
                good = np.ones((m, ns), bool)
            keep = np.ones(m, bool)
            if min_usable is not None:
                keep = good.mean(axis=1) >= min_usable
            good &= keep[:, None]
            used[sl] = keep
            values = {}
            for f in fields:
                if f in scalar_rows:
                    alm = np.ascontiguousarray(sky.alm[scalar_rows[f]][None])
                    values[f] = ducc0.sht.synthesis_general(alm=alm, spin=0, lmax=lmax, loc=loc,
                                                            epsilon=_EXACT_EPSILON, nthreads=nth)[0]
            if need_pol:
                qu = ducc0.sht.synthesis_general(alm=np.ascontiguousarray(sky.alm[1:3]), spin=2, lmax=lmax,
                                                 loc=loc, epsilon=_EXACT_EPSILON, nthreads=nth)
                q, u = qu.reshape(2, m, ns)
                patch = (q + 1j * u) * rot_b
                qr, ur = radial_rotation(q, u, c2g, s2g, sign)
                values.update(Q=patch.real, U=patch.imag, Qr=qr, Ur=ur)
            gflat = good.ravel()
            bidx = np.broadcast_to(bins, (m, ns)).ravel()[gflat]
            hits += np.bincount(bidx, minlength=nbin2)
            pw = None if weights is None else np.broadcast_to(weights[sl][:, None], (m, ns)).ravel()[gflat]
            if pw is not None:
                wsum += np.bincount(bidx, weights=pw, minlength=nbin2)
            for k, f in enumerate(fields):
                v = np.asarray(values[f]).ravel()[gflat]
                sums[k] += np.bincount(bidx, weights=v if pw is None else pw * v, minlength=nbin2)
            bar.update(m)
    finally:
        bar.close()
    hits = hits.reshape(npix, npix)
    wsum = hits if weights is None else wsum.reshape(npix, npix)
    return sums.reshape(len(fields), npix, npix), hits, wsum, used
