"""Exact first and second covariant derivatives of a band-limited scalar field on the sphere.

Everything is computed directly from the harmonic coefficients a_ℓm with ducc0 (no
pixel-space re-analysis), in the orthonormal frame (e_θ, e_φ). The grid derivatives
(:func:`derivatives`) take three spin-0 Legendre transforms (``ducc0.sht.alm2leg``, the
costly part of a synthesis) and six cheap ring FFTs (``ducc0.sht.leg2map``):

* F_m(θ) of a_ℓm gives f, ∂_φ f (× i m) and ∂²_φ f (× −m²);
* G_m(θ) of the coefficients of sin θ ∂_θ f gives sin θ ∂_θ f and sin θ ∂_θ ∂_φ f (× i m),
  with sin θ ∂_θ Y_ℓm = ℓ c_{ℓ+1,m} Y_{ℓ+1,m} − (ℓ + 1) c_{ℓm} Y_{ℓ−1,m},
  c_ℓm = √((ℓ² − m²)/(4ℓ² − 1)) (:func:`_sin_dtheta_alm`);
* L_m(θ) of −ℓ(ℓ+1) a_ℓm gives the Laplacian ∇²f = H_θθ + H_φφ.

At Nside 1024, ℓ ≤ 3009 on 2 threads that is 4.7 s against 10.1 s for the spin-0, spin-1
and spin-2 syntheses of a_ℓm, √(ℓ(ℓ+1)) a_ℓm and −√((ℓ−1)ℓ(ℓ+1)(ℓ+2)) a_ℓm and the Laplacian
(in ducc0 0.42 a spin-1 or spin-2 synthesis costs three spin-0 ones), and the two routes
agree to 1e-12 of each map's maximum. The division by sin θ, sin²θ would lose digits on the
rings closest to the poles (2e-11 on the first one), so the rings with sin θ < :data:`POLAR_SIN`
take the spin syntheses instead (the evaluator at arbitrary points, :class:`PointEvaluator`,
uses them everywhere).

H is the covariant Hessian of the paper's section 3.1,
H_θθ = ∂²_θ f, H_φφ = ∂²_φ f / sin²θ + cot θ ∂_θ f,
H_θφ = ∂_θ∂_φ f / sin θ − cos θ / sin²θ ∂_φ f.
Units: f in µK, gradient in µK/rad, Hessian in µK/rad².

The Hessian algebra lives here too, each piece defined once: eigenvalues
(:func:`hessian_eigenvalues`), the frame angle (:func:`hessian_frame`) and the kind of a
critical point (:func:`classify_hessian`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .errors import InputError, check_choice, check_finite_maps, check_nside, lmax_of_alm, nside_from_npix
from .sky import Sky
from .threads import n_threads, numba_threads

__all__ = ["Derivatives", "derivatives", "field_alm", "evaluate", "PointEvaluator", "FIELDS", "KINDS",
           "hessian_eigenvalues", "hessian_frame", "classify_hessian"]

log = logging.getLogger(__name__)

FIELDS = ("T", "E", "B")
#: Kinds of non-degenerate critical points, as :func:`classify_hessian` names them.
KINDS = ("saddle", "max", "min")


# -- Hessian algebra ---------------------------------------------------------------------------
def hessian_eigenvalues(h_tt, h_pp, h_tp):
    """Eigenvalues (λ₊, λ₋), λ₊ ≥ λ₋, of the symmetric 2×2 H = [[H_θθ, H_θφ], [H_θφ, H_φφ]] (µK/rad²).

    Plain arithmetic on scalars or arrays, so the numba refinement kernel compiles this
    very function (``numba.njit(hessian_eigenvalues)``): λ± = ½ tr H ± √(¼(H_θθ − H_φφ)² + H_θφ²).
    """
    half_trace = 0.5 * (h_tt + h_pp)
    radius = np.hypot(0.5 * (h_tt - h_pp), h_tp)
    return half_trace + radius, half_trace - radius


def hessian_frame(hessian: np.ndarray):
    """Eigenvalues and orientation of 2×2 symmetric Hessians.

    Parameters
    ----------
    hessian : ndarray, shape (N, 3)
        (H_θθ, H_φφ, H_θφ) in µK/rad².

    Returns
    -------
    eigenvalues : ndarray, shape (N, 2)
        (λ₊, λ₋) with λ₊ ≥ λ₋ (:func:`hessian_eigenvalues`).
    angle : ndarray, shape (N,)
        Direction of the λ₊ eigenvector, radians from e_θ towards e_φ, in (−π/2, π/2]:
        rotating the (e_θ, e_φ) frame by ``angle`` makes H diagonal with H_xx − H_yy ≥ 0.
    """
    h = np.asarray(hessian, dtype=np.float64).reshape(-1, 3)
    eig = np.stack(hessian_eigenvalues(h[:, 0], h[:, 1], h[:, 2]), axis=1)
    angle = 0.5 * np.arctan2(h[:, 2], 0.5 * (h[:, 0] - h[:, 1]))
    angle = np.where(angle <= -0.5 * np.pi, angle + np.pi, angle)
    return eig, angle


def classify_hessian(hessian: np.ndarray) -> np.ndarray:
    """Kind of the critical point with Hessian ``hessian`` (N, 3) (µK/rad²): "saddle" where
    det H < 0, else "max" where ∇²f < 0 and "min" otherwise. Returns str array (N,)."""
    h = np.asarray(hessian, dtype=np.float64).reshape(-1, 3)
    det = h[:, 0] * h[:, 1] - h[:, 2] ** 2
    lap = h[:, 0] + h[:, 1]
    return np.where(det < 0, "saddle", np.where(lap < 0, "max", "min")).astype("<U6")


@dataclass(frozen=True, eq=False)
class Derivatives:
    """Value, gradient and covariant Hessian of a scalar field on a HEALPix RING grid.

    Attributes
    ----------
    value : ndarray, shape (npix,)
        f in µK.
    grad : ndarray, shape (2, npix)
        (∂_θ f, ∂_φ f / sin θ) in µK/rad.
    hessian : ndarray, shape (3, npix)
        (H_θθ, H_φφ, H_θφ) in µK/rad².
    field : str
        Which field ("T", "E", "B" or "scalar" for raw alm).
    lmax : int
        Band limit of the coefficients used.
    """

    value: np.ndarray
    grad: np.ndarray
    hessian: np.ndarray
    field: str
    lmax: int

    @property
    def nside(self) -> int:
        return nside_from_npix(self.value.size)

    @property
    def grad2(self) -> np.ndarray:
        """|∇f|² in µK²/rad²."""
        return self.grad[0] ** 2 + self.grad[1] ** 2

    @property
    def laplacian(self) -> np.ndarray:
        """∇²f in µK/rad²."""
        return self.hessian[0] + self.hessian[1]

    @property
    def det(self) -> np.ndarray:
        """det H in µK²/rad⁴."""
        return self.hessian[0] * self.hessian[1] - self.hessian[2] ** 2


def field_alm(sky_or_alm, *, field: str = "T", lmax: int | None = None) -> np.ndarray:
    """Harmonic coefficients (µK, healpy ordering, mmax = lmax) of one scalar field.

    ``sky_or_alm`` is a :class:`Sky` (its stored ``alm`` when known, else an analysis of its
    maps with masked pixels set to zero) or a 1-d alm array. For ``field="E"``/``"B"`` the
    scalar E/B field is built from the spin-2 (Q, U) coefficients: E(n̂) = Σ a^E_ℓm Y_ℓm.
    """
    check_choice(field, FIELDS, "field")
    if isinstance(sky_or_alm, Sky):
        sky = sky_or_alm
        if field != "T" and not sky.has_polarization:
            raise InputError(f"field={field!r} needs polarisation, but this sky is temperature-only (Q = U = 0)")
        row = FIELDS.index(field)
        if sky.alm is not None:
            alm = sky.alm[row]
        else:
            alm = _analyse(sky, field, lmax)
    else:
        alm = np.asarray(sky_or_alm)
        if alm.ndim != 1 or not np.iscomplexobj(alm):
            raise InputError("sky_or_alm must be a Sky or a 1-d complex alm array (healpy ordering)")
    have = lmax_of_alm(alm.shape[-1])
    if lmax is None:
        return np.ascontiguousarray(alm, dtype=np.complex128)
    if int(lmax) != lmax or not 0 <= lmax <= have:
        raise InputError(f"lmax={lmax!r} outside 0..{have}, the band limit of the coefficients")
    return _truncate(np.asarray(alm, np.complex128), have, int(lmax))


def _analyse(sky: Sky, field: str, lmax: int | None) -> np.ndarray:
    """a_lm of one field of a sky stored as maps only: least squares (:func:`sims.analyse`),
    masked pixels zeroed (they may hold UNSEEN); lmax None is the analysis' own default."""
    from .sims import analyse

    maps = sky.maps if sky.mask is None else np.where(sky.mask, sky.maps, 0.0)
    check_finite_maps(maps, sky.mask, "sky")
    log.info("no alm stored with the sky: least-squares analysis of the %s map", field)
    if field == "T":
        return analyse(maps[0], lmax)[0]
    return analyse(maps[1:], lmax)[0][FIELDS.index(field) - 1]  # Q, U -> E, B


def _truncate(alm: np.ndarray, have: int, lmax: int) -> np.ndarray:
    # Not healpy.resize_alm: same values, but it copies the whole input first (0.08 s vs 0.01 s, lmax 3000 -> 2000).
    if lmax == have:
        return alm
    out = np.empty((lmax + 1) * (lmax + 2) // 2, np.complex128)
    src = dst = 0
    for m in range(lmax + 1):
        n = lmax + 1 - m
        out[dst : dst + n] = alm[src : src + n]
        src += have + 1 - m
        dst += n
    return out


def _derivative_alms(alm: np.ndarray):
    """Coefficients whose spin-0/1/2 syntheses give ∇²f, ∇f and ð²f (each a_ℓm times a
    factor of ℓ alone: :func:`_times_ell_factor`)."""
    lmax = lmax_of_alm(alm.size)
    ell = np.arange(lmax + 1, dtype=np.float64)
    l1 = ell * (ell + 1)
    return (lmax, _times_ell_factor(alm, lmax, -l1), _times_ell_factor(alm, lmax, np.sqrt(l1)),
            _spin2_alm(alm, lmax))


def _spin2_alm(alm: np.ndarray, lmax: int) -> np.ndarray:
    """−√((ℓ−1)ℓ(ℓ+1)(ℓ+2)) a_ℓm: its spin-2 synthesis is ð²f (the minus sign undoes healpy's
    Q + iU = −Σ (a_E + i a_B) ₂Y_ℓm convention)."""
    ell = np.arange(lmax + 1, dtype=np.float64)
    return _times_ell_factor(alm, lmax, -np.sqrt(np.maximum((ell - 1) * ell * (ell + 1) * (ell + 2), 0.0)))


#: Pixels per chunk of the in-place Hessian assembly (3 rows of float64 stay in L2 cache).
_ASSEMBLY_CHUNK = 1 << 15


def _assemble_hessian(hess: np.ndarray) -> None:
    """(Re ð²f, Im ð²f, ∇²f) -> (H_θθ, H_φφ, H_θφ) in place, chunk by chunk (no full-map temporaries):
    H_θθ = ½(∇²f + Re ð²f), H_φφ = ½(∇²f − Re ð²f), H_θφ = ½ Im ð²f."""
    npix = hess.shape[1]
    for start in range(0, npix, _ASSEMBLY_CHUNK):
        sl = slice(start, start + _ASSEMBLY_CHUNK)
        re, im, lap = hess[0, sl], hess[1, sl], hess[2, sl]
        half_lap = 0.5 * lap
        np.multiply(im, 0.5, out=lap)           # row 2: H_θφ
        np.multiply(re, 0.5, out=re)
        np.subtract(half_lap, re, out=im)       # row 1: H_φφ
        np.add(half_lap, re, out=re)            # row 0: H_θθ


def derivatives(sky_or_alm, nside: int | None = None, *, field: str = "T", lmax: int | None = None,
                nthreads: int | None = None) -> Derivatives:
    """Value (µK), gradient (µK/rad) and covariant Hessian (µK/rad²) on a HEALPix RING grid.

    Parameters
    ----------
    sky_or_alm : Sky or ndarray
        A sky (``field`` selects T, E or B) or the 1-d alm of any scalar field.
    nside : int, optional
        Output resolution; defaults to the sky's (required for raw alm).
    field : {"T", "E", "B"}
    lmax : int, optional
        Truncate the coefficients at this band limit.
    nthreads : int, optional
        ducc0 threads (default: all cores).
    """
    if nside is None:
        if not isinstance(sky_or_alm, Sky):
            raise InputError("nside is required when derivatives are taken of raw alm")
        nside = sky_or_alm.nside
    nside = check_nside(nside)
    alm = field_alm(sky_or_alm, field=field, lmax=lmax)
    lmax = lmax_of_alm(alm.size)
    if lmax > 4 * nside:
        raise InputError(f"lmax={lmax} is far beyond what nside={nside} can represent (<= 4*nside)")
    nth = n_threads(nthreads)
    with numba_threads(nth):
        value, grad, hess = _legendre_derivatives(alm, lmax, nside, nth)
    name = field if isinstance(sky_or_alm, Sky) else "scalar"
    return Derivatives(value=value, grad=grad, hessian=hess, field=name, lmax=lmax)


#: Rings with sin θ below this take the spin-1 and spin-2 syntheses (see the module docstring):
#: there the division by sin²θ of the Legendre route would cost more than a digit.
POLAR_SIN = 0.05


def _legendre_derivatives(alm: np.ndarray, lmax: int, nside: int, nthreads: int):
    """f (npix,), ∇f (2, npix) and H (3, npix) on the RING grid, block by block of mirrored
    ring pairs (:mod:`saddlestack._legendre`: ducc0 shares the Legendre recursion of θ and
    π − θ; f comes from the very calls of :func:`saddlestack.sims.synthesize`)."""
    import ducc0

    from ._derivative_kernels import derivative_rows
    from ._legendre import leg_buffer, ring_blocks, ring_info, value_rows

    info = ring_info(nside)
    nphi, ringstart = info["nphi"].astype(np.int64), info["ringstart"].astype(np.int64)
    npix = 12 * nside * nside
    value = np.empty((1, npix))
    grad = np.empty((2, npix))
    hess = np.empty((3, npix))
    d_alm, d_mstart = _sin_dtheta_alm(alm, lmax)
    ell = np.arange(lmax + 1.0)
    lap_alm = _times_ell_factor(alm, lmax, -ell * (ell + 1.0))
    mval = np.arange(lmax + 1, dtype=np.uintp)
    leg_f = leg_buffer(info, lmax)
    leg_d = np.empty_like(leg_f)
    rows = leg_buffer(info, lmax, 4)
    for block in ring_blocks(info, nthreads):
        th, geom = block.theta, block.geom
        n = th.size
        d, r = leg_d[:, :n], rows[:, :n]
        f = value_rows(alm, lmax, block, nthreads, leg_f, value)
        ducc0.sht.alm2leg(alm=d_alm[None], lmax=lmax + 1, theta=th, spin=0, mval=mval, mstart=d_mstart,
                          nthreads=nthreads, leg=d)
        # Four ring transforms, each divided by sin²θ at the end: (sin θ ∂_θ f) sin θ and
        # (∂_φ f) sin θ give ∇f; ∂²_φ f + cos θ (sin θ ∂_θ f) gives H_φφ and
        # (sin θ ∂_θ∂_φ f) − cos θ ∂_φ f gives H_θφ.
        # the whole buffer (the kernel fills its first n rings): one array layout, so one
        # compiled signature whatever the block sizes (a slice of it would be 'A' when short)
        derivative_rows(f[0], d[0], np.sin(th), np.cos(th), rows)
        factor = 1.0 / np.sin(th) ** 2
        ducc0.sht.leg2map(leg=r[0:2], ringfactor=factor, map=grad, **geom)
        ducc0.sht.leg2map(leg=r[2:4], ringfactor=factor, map=hess[1:3], **geom)
        ducc0.sht.alm2leg(alm=lap_alm[None], lmax=lmax, theta=th, spin=0, nthreads=nthreads, leg=f)
        ducc0.sht.leg2map(leg=f, map=hess[0:1], **geom)
        # the block's two bands of pixels (the equator ring, when nring is odd, in the first only)
        for lo, hi in block.bands:
            band = slice(ringstart[lo], ringstart[hi] + nphi[hi])
            hess[0, band] -= hess[1, band]          # H_θθ = ∇²f − H_φφ
    _polar_rings_by_spin(alm, lap_alm, lmax, info, nthreads, grad, hess)
    return value[0], grad, hess


def _polar_rings_by_spin(alm, lap_alm, lmax, info, nthreads, grad, hess) -> None:
    """Overwrite ∇f and H on the rings with sin θ < :data:`POLAR_SIN` with the spin-1 and
    spin-2 syntheses (no division by sin θ there); ``lap_alm``: −ℓ(ℓ+1) a_ℓm."""
    import ducc0

    rings = np.flatnonzero(np.sin(info["theta"]) < POLAR_SIN)
    if not rings.size:
        return
    spin2_alm = _spin2_alm(alm, lmax)
    nphi = info["nphi"][rings]
    local = np.concatenate([[0], np.cumsum(nphi)[:-1]]).astype(np.uintp)   # the rings packed end to end
    geom = dict(theta=info["theta"][rings], nphi=nphi, phi0=info["phi0"][rings], ringstart=local, lmax=lmax,
                nthreads=nthreads)
    n = int(nphi.sum())
    g = np.empty((2, n))
    h = np.empty((3, n))
    ducc0.sht.synthesis(alm=alm[None], map=g, spin=1, mode="DERIV1", **geom)   # of √(ℓ(ℓ+1)) a_ℓm
    # h[2] temporarily holds the Laplacian; h[0:2] the traceless part (Re, Im of ð²f).
    ducc0.sht.synthesis(alm=lap_alm[None], map=h[2:3], spin=0, **geom)
    ducc0.sht.synthesis(alm=spin2_alm[None], map=h[0:2], spin=2, mode="GRAD_ONLY", **geom)
    _assemble_hessian(h)
    for r, k, size in zip(rings, local.astype(np.int64), nphi.astype(np.int64)):
        s0 = int(info["ringstart"][r])
        grad[:, s0 : s0 + size] = g[:, k : k + size]
        hess[:, s0 : s0 + size] = h[:, k : k + size]


def _times_ell_factor(alm: np.ndarray, lmax: int, factor: np.ndarray) -> np.ndarray:
    """a_ℓm × factor[ℓ], block by block (healpy ordering: one block ℓ = m..lmax per m), so no
    (ℓ, m) index arrays are built."""
    out = np.empty_like(alm, dtype=np.complex128)
    start = 0
    for m in range(lmax + 1):
        stop = start + lmax + 1 - m
        np.multiply(alm[start:stop], factor[m:], out=out[start:stop])
        start = stop
    return out


def _sin_dtheta_alm(alm: np.ndarray, lmax: int):
    """Coefficients b_Lm (L <= lmax + 1, m <= lmax) of sin θ ∂_θ f, and the ``mstart`` of their layout
    for ``ducc0.sht.alm2leg(lmax=lmax + 1, mval=0..lmax)``: b_Lm = (L − 1) c_Lm a_{L−1,m} − (L + 2) c_{L+1,m} a_{L+1,m},
    c_Lm = √((L² − m²)/(4L² − 1)), from sin θ ∂_θ Y_ℓm = ℓ c_{ℓ+1,m} Y_{ℓ+1,m} − (ℓ + 1) c_ℓm Y_{ℓ−1,m}."""
    ell = np.arange(lmax + 3, dtype=np.float64)
    out = np.empty(alm.size + lmax + 1, np.complex128)  # one more ℓ per m
    mstart = np.empty(lmax + 1, np.uintp)
    src = dst = 0
    for m in range(lmax + 1):
        n = lmax + 1 - m
        a = alm[src : src + n]            # ℓ = m..lmax
        big = ell[m + 1 : lmax + 3]       # L = m+1..lmax+2
        c = np.sqrt((big * big - m * m) / (4.0 * big * big - 1.0))   # c_{L,m}, L = m+1..lmax+2
        b = out[dst : dst + n + 1]        # L = m..lmax+1
        b[0] = 0.0
        np.multiply(a, ell[m : lmax + 1] * c[: n], out=b[1:])          # (L−1) c_{L,m} a_{L−1}
        b[: n - 1] -= (ell[m + 2 : lmax + 2] * c[: n - 1]) * a[1:]    # (L+2) c_{L+1,m} a_{L+1}, L = m..lmax−1
        mstart[m] = dst - m
        src += n
        dst += n + 1
    return out, mstart


class PointEvaluator:
    """Exact value, gradient and Hessian of one band-limited field at arbitrary points.

    The derivative coefficients (−ℓ(ℓ+1) a_ℓm, √(ℓ(ℓ+1)) a_ℓm, −√((ℓ−1)ℓ(ℓ+1)(ℓ+2)) a_ℓm) are
    built once, so that an iterative caller (Newton refinement) pays only for the
    ``ducc0.sht.synthesis_general`` transforms: one spin-0 transform for the value, one
    spin-1 for the gradient, a spin-0 and a spin-2 for the Hessian, each costing nearly
    the same for 10³ or 10⁶ points (``benchmarks/bench_points.py`` prints the times).

    Parameters
    ----------
    alm : ndarray
        Coefficients of the field (healpy ordering, µK).
    epsilon : float
        Accuracy of the non-uniform transforms.
    nthreads : int, optional
        ducc0 threads (default: all cores).
    """

    def __init__(self, alm: np.ndarray, *, epsilon: float = 1e-10, nthreads: int | None = None):
        self.alm = np.ascontiguousarray(alm, dtype=np.complex128)
        self.lmax, self._lap, self._grad, self._spin2 = _derivative_alms(self.alm)
        self.epsilon = float(epsilon)
        self.nthreads = n_threads(nthreads)

    def _synth(self, alm, spin, theta, phi):
        import ducc0

        loc = np.ascontiguousarray(np.stack([np.asarray(theta, float).ravel(), np.asarray(phi, float).ravel()], -1))
        extra = {} if spin == 0 else {"mode": "GRAD_ONLY"}
        return ducc0.sht.synthesis_general(alm=alm[None], spin=spin, lmax=self.lmax, loc=loc, epsilon=self.epsilon,
                                           nthreads=self.nthreads, **extra)

    def value(self, theta, phi) -> np.ndarray:
        """f (µK), shape (N,)."""
        return self._synth(self.alm, 0, theta, phi)[0]

    def gradient(self, theta, phi) -> np.ndarray:
        """(∂_θ f, ∂_φ f / sin θ) in µK/rad, shape (2, N)."""
        return self._synth(self._grad, 1, theta, phi)

    def hessian(self, theta, phi) -> np.ndarray:
        """(H_θθ, H_φφ, H_θφ) in µK/rad², shape (3, N)."""
        lap = self._synth(self._lap, 0, theta, phi)[0]
        tl = self._synth(self._spin2, 2, theta, phi)
        return np.array([0.5 * (lap + tl[0]), 0.5 * (lap - tl[0]), 0.5 * tl[1]])

    def __call__(self, theta, phi, *, value: bool = True):
        """``(value or None, gradient, hessian)`` at the points."""
        val = self.value(theta, phi) if value else None
        return val, self.gradient(theta, phi), self.hessian(theta, phi)


def evaluate(alm: np.ndarray, theta, phi, *, epsilon: float = 1e-10, nthreads: int | None = None,
             value: bool = True):
    """Value, gradient and Hessian of a band-limited field at arbitrary points.

    Uses ``ducc0.sht.synthesis_general`` (non-uniform transform to accuracy ``epsilon``).
    Returns ``(value (N,), grad (2, N), hessian (3, N))`` in µK, µK/rad, µK/rad², in the
    (e_θ, e_φ) frame at each point; ``value`` is None when ``value=False`` (saves a transform).
    For repeated evaluations of one field, use :class:`PointEvaluator`.
    """
    return PointEvaluator(alm, epsilon=epsilon, nthreads=nthreads)(theta, phi, value=value)
