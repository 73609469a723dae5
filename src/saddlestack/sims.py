"""Gaussian CMB skies in µK: T, Q, U HEALPix maps from :class:`~saddlestack.spectra.Spectra`.

Harmonic coefficients are drawn from a ``numpy.random.Generator`` in a fixed order
(T, E, B signal first, then E, B noise), so the same seed gives the same sky on any
machine, and adding noise or birefringence never changes the signal realisation.
Transforms use ducc0.
"""
from __future__ import annotations

import functools
import logging
import math
import time

import numpy as np

from .errors import InputError, check_fwhm, check_nonnegative, check_nside, lmax_of_alm, nside_from_npix
from .sky import Sky, package_version
from .spectra import Spectra, beam_window
from .threads import n_threads

__all__ = ["simulate_sky", "synthesize", "analyse", "rotate_eb", "ANALYSIS_LMAX_PER_NSIDE", "ANALYSIS_EPSILON"]

log = logging.getLogger(__name__)
ARCMIN = math.pi / (180 * 60)


def _gaussian_alm(rng: np.random.Generator, lmax: int) -> np.ndarray:
    """Unit-variance complex alm: real N(0,1) at m = 0, (N + iN)/√2 for m > 0."""
    nalm = (lmax + 1) * (lmax + 2) // 2
    z = rng.standard_normal(2 * nalm).view(np.complex128)
    z *= math.sqrt(0.5)
    z[: lmax + 1] = z[: lmax + 1].real * math.sqrt(2.0)
    return z


def _cholesky3(spec: Spectra, lmax: int) -> np.ndarray:
    """Per-ℓ lower Cholesky factor of the T, E, B covariance, shape (6, lmax+1).

    Written out in closed form (no LAPACK) so the factor is bit-identical everywhere.
    Rows: L00, L10, L11, L20, L21, L22. Zero-variance directions get zero columns.
    """
    tt, ee, bb = spec.tt[: lmax + 1], spec.ee[: lmax + 1], spec.bb[: lmax + 1]
    te, tb, eb = spec.te[: lmax + 1], spec.tb[: lmax + 1], spec.eb[: lmax + 1]

    def safe_div(a, b):
        return np.divide(a, b, out=np.zeros_like(a), where=b > 0)

    l00 = np.sqrt(tt)
    l10 = safe_div(te, l00)
    d11 = ee - l10**2
    l20 = safe_div(tb, l00)
    if np.any(d11 < -1e-6 * np.maximum(ee, 1e-300)) :
        bad = int(np.argmax(d11 < -1e-6 * ee))
        raise InputError(f"spectra are not positive definite at ell={bad} (TE^2 > TT*EE)")
    l11 = np.sqrt(np.maximum(d11, 0))
    l21 = safe_div(eb - l20 * l10, l11)
    d22 = bb - l20**2 - l21**2
    if np.any(d22 < -1e-6 * np.maximum(bb, 1e-300) - 1e-12 * np.maximum(ee, 0)):
        bad = int(np.argmax(d22 < -1e-6 * bb - 1e-12 * ee))
        raise InputError(f"spectra are not positive definite at ell={bad} (TB/EB too large)")
    l22 = np.sqrt(np.maximum(d22, 0))
    return np.array([l00, l10, l11, l20, l21, l22])


def rotate_eb(alm: np.ndarray, alpha: float) -> np.ndarray:
    """Birefringence rotation of (T, E, B) alm in place: E + iB → (E + iB) e^{2iα}."""
    c, s = math.cos(2 * alpha), math.sin(2 * alpha)
    e, b = alm[1].copy(), alm[2]
    alm[1] = c * e - s * b
    alm[2] = s * e + c * b
    return alm


def synthesize(alm: np.ndarray, nside: int, *, nthreads: int | None = None) -> np.ndarray:
    """HEALPix RING maps in µK from harmonic coefficients (ducc0).

    ``alm`` of shape (nalm,) gives one spin-0 map; shape (3, nalm) with T, E, B gives
    T, Q, U (HEALPix/COSMO convention, identical to ``healpy.alm2map(..., pol=True)``).
    """
    alm = np.asarray(alm, dtype=np.complex128)
    single = alm.ndim == 1
    alm = np.atleast_2d(alm)
    if alm.shape[0] not in (1, 3):
        raise InputError(f"alm must have 1 (T) or 3 (T, E, B) rows, got {alm.shape[0]}")
    maps = np.empty((alm.shape[0], 12 * nside * nside))
    _synthesize_into(alm, nside, maps, n_threads(nthreads))
    return maps[0] if single else maps


def _synthesize_into(alm: np.ndarray, nside: int, maps: np.ndarray, nthreads: int) -> None:
    """T (by :func:`saddlestack._legendre.synthesize_scalar`: bit for bit the value row of
    :func:`saddlestack.hessian.derivatives`) and, for 3 rows, Q, U (spin 2, :class:`_PolarizationChunks`)
    into ``maps``."""
    from ._legendre import synthesize_scalar

    lmax = lmax_of_alm(alm.shape[-1])
    synthesize_scalar(np.ascontiguousarray(alm[0]), lmax, nside, nthreads, out=maps[0])
    if alm.shape[0] == 3:
        _PolarizationChunks(alm, nside, maps, nthreads)()


#: Ring chunks of the Q, U synthesis (:class:`_PolarizationChunks`) from this Nside on, one call
#: below. The main job's thread takes the chunks not yet started when its search ends: at Nside
#: 2048 (5', lmax 6000) its wait for Q, U fell from 41.0 to 29.5 s (one run each, the same day).
#: At Nside 1024 the background is then within ~2 s of done, and 16 calls cost it more than the
#: sharing gains (a wait of 2.8-2.9 s against 1.7-2.0 s for one call; two interleaved pairs).
POL_CHUNK_NSIDE = 2048
POL_CHUNKS = 16


def _pol_chunk_count(nside: int) -> int:
    return POL_CHUNKS if nside >= POL_CHUNK_NSIDE else 1


@functools.lru_cache(maxsize=4)
def _pol_chunk_rings(nside: int, nchunks: int) -> tuple:
    """The rings of each Q, U chunk: ``nchunks`` runs of mirrored ring pairs from the poles to
    the equator, of about equal pixel counts; every ring in exactly one."""
    from ._legendre import ring_info

    nphi = np.asarray(ring_info(nside)["nphi"], np.int64)
    nring = nphi.size
    npair = (nring + 1) // 2
    north = np.arange(npair)
    south = nring - 1 - north
    pixels = nphi[north] + np.where(south != north, nphi[south], 0)
    cum = np.cumsum(pixels) / pixels.sum()
    edges = np.unique(np.concatenate([[0], np.searchsorted(cum, np.arange(1, nchunks) / nchunks) + 1,
                                      [npair]]))
    return tuple(np.unique(np.concatenate([north[a:b], south[a:b]])) for a, b in zip(edges[:-1], edges[1:]))


class _PolarizationChunks:
    """The spin-2 synthesis of Q, U (``alm`` rows 1, 2) into ``maps`` rows 1, 2, one ducc0 call
    per ring chunk (:func:`_pol_chunk_rings`; ``nchunks`` by default :func:`_pol_chunk_count`),
    each on ``nthreads`` threads.

    Calling the object does chunks until none is left to start, then waits until every chunk is
    done (or raises the first chunk's error). Several threads may call it at once and share the
    chunks: the main job's background thread starts it beside the search in T, and the main
    thread joins in when the search ends (:func:`saddlestack.pipeline.run_pipeline`). Each chunk
    writes its own rings, so the maps are the same bit for bit whoever does which chunk, and
    whatever the number of threads. (Against one call on every ring they differ in the last bits:
    ducc0 groups the rings it is given: at most 2e-12 on maps of rms 1.2e3, from unit-variance
    random a_ℓm at lmax 3000 in 4 and 8 chunks.)
    """

    def __init__(self, alm: np.ndarray, nside: int, maps: np.ndarray, nthreads: int, nchunks: int | None = None):
        import threading

        self.alm, self.nside, self.maps, self.nthreads = alm, nside, maps, nthreads
        self.rings = _pol_chunk_rings(nside, _pol_chunk_count(nside) if nchunks is None else nchunks)
        self._next = 0
        self._done = 0
        self._error = None
        self._cond = threading.Condition()

    def _take(self):
        with self._cond:
            if self._error is not None or self._next == len(self.rings):
                return None
            self._next += 1
            return self._next - 1

    def __call__(self) -> None:
        import ducc0

        from ._legendre import ring_info

        info = ring_info(self.nside)
        lmax = lmax_of_alm(self.alm.shape[-1])
        while (k := self._take()) is not None:
            try:
                rings = self.rings[k]
                ducc0.sht.synthesis(alm=self.alm[1:], map=self.maps[1:], lmax=lmax, spin=2, nthreads=self.nthreads,
                                    **{key: np.ascontiguousarray(v[rings]) for key, v in info.items()})
            except BaseException as exc:
                with self._cond:
                    self._error = self._error or exc
                    self._cond.notify_all()
                raise
            with self._cond:
                self._done += 1
                self._cond.notify_all()
        with self._cond:
            self._cond.wait_for(lambda: self._error is not None or self._done == len(self.rings))
            if self._error is not None:
                raise self._error


#: Highest band limit, in units of nside, at which the least-squares analysis of a HEALPix map is well
#: conditioned: band-limited maps come back to 1e-10 up to 2.5 nside, but to only 0.7-2.5 % at
#: 2.75-3 nside (tests/test_sims.py::test_analyse_recovers_band_limited_alm; healpy map2alm with
#: 3 iterations: 5e-2 at 3 nside - 1, 1e-5 at 2.5 nside).
ANALYSIS_LMAX_PER_NSIDE = 2.5
#: Relative accuracy of the iterative analysis: it stops once an iteration changes the a_ℓm by less
#: than this fraction of their norm.
ANALYSIS_EPSILON = 1e-10


def analyse(maps: np.ndarray, lmax: int | None = None, *, epsilon: float = ANALYSIS_EPSILON, maxiter: int = 100,
            nthreads: int | None = None) -> tuple[np.ndarray, dict]:
    """Harmonic coefficients (µK) of HEALPix RING maps by iterative least squares.

    The inverse of :func:`synthesize`: the a_ℓm minimising the pixel residual |map − Y a|², spin 0
    for T and spin 2 for (Q, U) → (E, B), by conjugate gradients on the normal equations (CGLS;
    each iteration one ducc0 synthesis and its adjoint). It stops when an iteration changes the
    a_ℓm by less than ``epsilon`` of their norm. The error is then about half that change: the
    iterations converge geometrically, by a factor of about 3 each at 2.5 nside.

    That rule, not the residual, decides, because a real map is not band-limited: its power above
    ``lmax`` stays in the residual however long one iterates. (ducc0's LSMR, used before, stops on
    the residual: on a sky with power to 3 nside it ran 18 iterations at Nside 512, though its a_ℓm
    were within 1e-10 of their final values after 11; this rule stops after 13, 1.2e-11 from a
    1e-12 analysis.) A map band-limited at ``lmax`` ≤ :data:`ANALYSIS_LMAX_PER_NSIDE` · nside comes
    back to ``epsilon``; above that the problem is ill conditioned (a warning is logged).

    Parameters
    ----------
    maps : ndarray, shape (npix,), (2, npix) or (3, npix)
        T; Q, U; or T, Q, U in µK (RING, COSMO). Masked pixels are analysed as they are: zero them
        first for the pseudo-a_ℓm of a cut sky.
    lmax : int, optional
        Band limit; default ``floor(ANALYSIS_LMAX_PER_NSIDE · nside)``.
    epsilon : float
        Relative change of the a_ℓm (their norm, summed over the transform's fields) at which to stop.
    maxiter : int
        Iteration limit per transform (T maps at Nside 512-2048 took 13-17 iterations to 1e-10 and
        5-8 to 1e-7).

    Returns
    -------
    alm : ndarray, shape (nalm,), (2, nalm) or (3, nalm)
        T; E, B; or T, E, B coefficients, healpy ordering.
    info : dict
        ``method``, ``lmax``, ``epsilon``, ``iterations`` (per transform), ``converged``, and
        ``residual``: rms of map − synthesize(alm) over the rms of the map, per map (T, Q, U),
        from the residual the iterations keep (tests/test_sims.py checks it against a synthesis).
    """
    import ducc0

    maps = np.asarray(maps, dtype=np.float64)
    single = maps.ndim == 1
    maps = np.atleast_2d(maps)
    if maps.shape[0] not in (1, 2, 3):
        raise InputError(f"maps must be T, (Q, U) or (T, Q, U) HEALPix maps, got shape {maps.shape}")
    nside = nside_from_npix(maps.shape[1], "maps")
    if not np.all(np.isfinite(maps)):
        raise InputError("maps hold NaN or infinite values; fill or mask them before the analysis")
    if lmax is None:
        lmax = int(ANALYSIS_LMAX_PER_NSIDE * nside)
    if isinstance(lmax, bool) or int(lmax) != lmax or not 0 <= lmax <= 3 * nside - 1:
        raise InputError(f"lmax must be an integer in 0..{3 * nside - 1} (3 nside - 1), got {lmax!r}")
    lmax = int(lmax)
    if not (isinstance(epsilon, (int, float, np.integer, np.floating)) and 0 < epsilon < 1):
        raise InputError(f"epsilon must be a relative accuracy between 0 and 1, got {epsilon!r}")
    if isinstance(maxiter, bool) or int(maxiter) != maxiter or maxiter < 1:
        raise InputError(f"maxiter must be a positive integer, got {maxiter!r}")
    if lmax > ANALYSIS_LMAX_PER_NSIDE * nside:
        log.warning("analysis to lmax %d > %.2g nside (%d): the coefficients near lmax are ill determined "
                    "(about 2%% errors at 3 nside - 1)", lmax, ANALYSIS_LMAX_PER_NSIDE, nside)
    geometry = ducc0.healpix.Healpix_Base(nside, "RING").sht_info()
    nth = n_threads(nthreads)
    nalm = (lmax + 1) * (lmax + 2) // 2
    alm = np.zeros((maps.shape[0], nalm), np.complex128)
    iterations, converged = [], True
    resid = np.zeros(maps.shape[0])
    transforms = {1: [((0, 1), 0)], 2: [((0, 2), 2)], 3: [((0, 1), 0), ((1, 3), 2)]}[maps.shape[0]]
    for rows, spin in transforms:
        # a silent step otherwise: at Nside 2048 (lmax 5120, 2 threads) one iteration, a synthesis
        # and its adjoint, takes 6.4 + 3.8 s for T and 13.0 + 8.8 s for Q, U
        log.info("least-squares a_lm of %s (spin %d) to lmax %d: up to %d iterations of a synthesis and its adjoint",
                 "T" if spin == 0 else "Q, U", spin, lmax, maxiter)
        start = time.perf_counter()
        out, left, itn, done = _cgls(maps[rows[0]:rows[1]], spin, lmax, float(epsilon), int(maxiter),
                                     dict(nthreads=nth, **geometry))
        log.info("... %d iterations in %.1f s", itn, time.perf_counter() - start)
        alm[rows[0]:rows[1]] = out
        resid[rows[0]:rows[1]] = [math.sqrt(np.dot(r, r) / np.dot(m, m)) if np.dot(m, m) > 0 else 0.0
                                  for r, m in zip(left, maps[rows[0]:rows[1]])]
        iterations.append(itn)
        converged &= done
    if not converged:
        log.warning("analysis did not reach epsilon %.1e in %d iterations (relative residual %s)",
                    epsilon, maxiter, ", ".join(f"{r:.2e}" for r in resid))
    meta = {"method": "least squares, conjugate gradients (ducc0 transforms)", "lmax": lmax,
            "epsilon": float(epsilon), "iterations": iterations, "converged": bool(converged),
            "residual": dict(zip({1: "T", 2: "QU", 3: "TQU"}[maps.shape[0]], map(float, resid)))}
    return (alm[0] if single else alm), meta


def _cgls(maps: np.ndarray, spin: int, lmax: int, epsilon: float, maxiter: int, kw: dict):
    """Least-squares a_ℓm of one transform's maps, (1 or 2, npix): conjugate gradients on the
    normal equations Yᵀ Y a = Yᵀ m (CGLS). Returns (alm, residual maps m − Y a, iterations,
    converged).

    The inner product of coefficients for which ducc0's ``adjoint_synthesis`` is the adjoint of
    ``synthesis`` counts m = 0 once and m > 0 twice (a real map holds a_ℓm and its conjugate
    a_ℓ,−m); the m = 0 coefficients are the first lmax + 1 in healpy order.
    """
    import ducc0

    kw = dict(kw, lmax=lmax, spin=spin)

    def dot(a, b):
        return 2.0 * np.vdot(a, b).real - np.vdot(a[:, :lmax + 1], b[:, :lmax + 1]).real

    residual = maps.copy()
    s = ducc0.sht.adjoint_synthesis(map=residual, **kw)
    x = np.zeros_like(s)
    gamma = dot(s, s)
    if gamma == 0.0:  # the maps are zero, or have nothing below lmax
        return x, residual, 0, True
    p = s.copy()
    q = np.empty_like(residual)
    for it in range(1, maxiter + 1):
        ducc0.sht.synthesis(alm=p, map=q, **kw)
        alpha = gamma / np.vdot(q, q).real
        p *= alpha  # p is now the step
        x += p
        q *= alpha
        residual -= q
        if dot(p, p) <= epsilon ** 2 * dot(x, x):
            return x, residual, it, True
        s = ducc0.sht.adjoint_synthesis(map=residual, alm=s, **kw)
        gamma_next = dot(s, s)
        p *= gamma_next / (gamma * alpha)  # the next direction: s + (gamma_next / gamma) times the old one
        p += s
        gamma = gamma_next
    return x, residual, maxiter, False


def simulate_sky(spectra: Spectra, nside: int, *, fwhm: float, rng=None, lmax: int | None = None,
                 alpha: float = 0.0, pol_noise: float = 0.0, pixwin: bool = False,
                 nthreads: int | None = None) -> Sky:
    """Gaussian T, Q, U sky in µK (HEALPix RING, COSMO) from ``spectra``.

    :func:`simulate_alm` draws the coefficients, :func:`sky_from_alm` synthesises the maps.

    Parameters
    ----------
    spectra : Spectra
        Unbeamed C_ℓ in µK² (TT, EE, BB, TE and, if present, TB, EB).
    nside : int
        HEALPix resolution (power of two).
    fwhm : float
        Gaussian beam FWHM in radians, applied in harmonic space to the signal.
    rng : numpy.random.Generator, int or None
        Random stream or seed.
    lmax : int, optional
        Band limit; default ``min(3 nside - 1, spectra.lmax)``.
    alpha : float
        Uniform birefringence angle in radians: E + iB → (E + iB) e^{2iα} on the
        signal, so C^TB = C^TE sin 2α (paper eq. biref_spec).
    pol_noise : float
        White polarisation noise in µK·arcmin on Q and U: N_ℓ^EE = N_ℓ^BB =
        (pol_noise · arcmin)², up to lmax, not beam-smoothed (noise of the observed map).
    pixwin : bool
        Also apply the HEALPix pixel window of ``nside`` to the signal.
    nthreads : int, optional
        ducc0 threads (default: all cores, or ``$SADDLESTACK_THREADS``).

    Returns
    -------
    Sky
        With ``alm`` the exact T, E, B coefficients of the maps (beam, rotation and noise
        included), so later stages can differentiate without re-analysing pixels.
    """
    alm, meta = simulate_alm(spectra, nside, fwhm=fwhm, rng=rng, lmax=lmax, alpha=alpha, pol_noise=pol_noise,
                             pixwin=pixwin)
    return sky_from_alm(alm, nside, fwhm=fwhm, meta=meta, nthreads=nthreads)


def sky_from_alm(alm: np.ndarray, nside: int, *, fwhm: float, meta: dict, t_map: np.ndarray | None = None,
                 nthreads: int | None = None) -> Sky:
    """The :class:`Sky` of T, E, B coefficients ``alm`` (3, nalm): its T, Q, U maps synthesised
    (:func:`synthesize`). ``t_map``: the T map already synthesised, e.g. the ``value`` of
    :func:`saddlestack.hessian.derivatives` of ``alm[0]``, which is the same map bit for bit;
    then only Q, U are synthesised."""
    if t_map is not None:
        sky, fill = polarization_later(alm, nside, fwhm=fwhm, meta=meta, t_map=t_map, nthreads=nthreads)
        fill()
        return sky
    nside, fwhm, alm = check_nside(nside), check_fwhm(fwhm), _sky_alm(alm)
    maps = np.empty((3, 12 * nside * nside))
    _synthesize_into(alm, nside, maps, n_threads(nthreads))
    return Sky(maps=maps, fwhm=fwhm, alm=alm, meta=meta)


def _sky_alm(alm) -> np.ndarray:
    alm = np.ascontiguousarray(alm, dtype=np.complex128)
    if alm.ndim != 2 or alm.shape[0] != 3:
        raise InputError(f"alm must be (3, nalm) T, E, B coefficients, got shape {alm.shape}")
    return alm


def polarization_later(alm: np.ndarray, nside: int, *, fwhm: float, meta: dict, t_map: np.ndarray,
                       nthreads: int | None = None):
    """:func:`sky_from_alm` with ``t_map`` in two parts: the :class:`Sky` now, its Q, U rows zero,
    and ``fill()``, which synthesises them into it (the chunks of :class:`_PolarizationChunks`, as
    :func:`sky_from_alm` does, so the same maps bit for bit; several threads may call it at once
    and share the work). Until ``fill()`` has returned, the sky serves only work on T: the main
    job searches T meanwhile (:func:`saddlestack.pipeline.run_pipeline`)."""
    nside, fwhm, alm = check_nside(nside), check_fwhm(fwhm), _sky_alm(alm)
    t_map = np.asarray(t_map, np.float64)
    if t_map.shape != (12 * nside * nside,):
        raise InputError(f"t_map has shape {t_map.shape}, not ({12 * nside * nside},) (a RING map of nside {nside})")
    maps = np.zeros((3, t_map.size))  # zero pages: the synthesis writes Q, U in place later
    maps[0] = t_map
    return Sky(maps=maps, fwhm=fwhm, alm=alm, meta=meta), _PolarizationChunks(alm, nside, maps, n_threads(nthreads))


def simulate_alm(spectra: Spectra, nside: int, *, fwhm: float, rng=None, lmax: int | None = None,
                 alpha: float = 0.0, pol_noise: float = 0.0, pixwin: bool = False) -> tuple[np.ndarray, dict]:
    """The T, E, B coefficients (3, nalm) of a :func:`simulate_sky` sky, and its ``meta``,
    without synthesising maps (parameters as :func:`simulate_sky`)."""
    if not isinstance(spectra, Spectra):
        raise InputError(f"spectra must be a saddlestack.Spectra, got {type(spectra).__name__}")
    nside = check_nside(nside)
    fwhm = check_fwhm(fwhm)
    pol_noise = check_nonnegative(pol_noise, "pol_noise (µK·arcmin)")
    alpha = float(alpha)
    if not math.isfinite(alpha) or abs(alpha) > math.pi / 2:
        raise InputError(f"alpha must be a birefringence angle in radians with |alpha| <= pi/2, got {alpha!r}")
    if lmax is None:
        lmax = min(3 * nside - 1, spectra.lmax)
    if int(lmax) != lmax or not 2 <= lmax <= spectra.lmax:
        raise InputError(f"lmax must be an integer in 2..{spectra.lmax} (the spectra's lmax), got {lmax!r}")
    lmax = int(lmax)
    if lmax > 4 * nside:
        raise InputError(f"lmax={lmax} is far beyond what nside={nside} can represent (<= 4*nside)")
    seed = rng if isinstance(rng, (int, np.integer)) else None
    rng = np.random.default_rng(rng)

    from ._alm_kernels import correlated_alm

    chol = np.ascontiguousarray(_cholesky3(spectra, lmax), np.float64)
    alm = np.empty((3, (lmax + 1) * (lmax + 2) // 2), dtype=np.complex128)
    z = [_gaussian_alm(rng, lmax) for _ in range(3)]
    bt, bp = beam_window(fwhm, lmax, pixwin_nside=nside if pixwin else None)
    # b_ℓ L_ℓ z in one parallel pass (numpy's gathers and temporaries took ~0.9 s at lmax 3000)
    correlated_alm(chol, z[0], z[1], z[2], np.ascontiguousarray(bt, np.float64),
                   np.ascontiguousarray(bp, np.float64), alm)
    del z
    low = [0, 1, lmax + 1]  # the (ℓ, m) = (0, 0), (1, 0), (1, 1) entries of healpy's order
    if alpha:
        rotate_eb(alm, alpha)
    if pol_noise > 0:
        sigma = pol_noise * ARCMIN
        for i in (1, 2):
            noise = _gaussian_alm(rng, lmax)
            noise[low] = 0
            alm[i] += sigma * noise
    for i in (1, 2):  # E and B have no monopole or dipole
        alm[i, low] = 0
    meta = {
        "source": "simulation",
        "mode": spectra.mode,
        "lensed": spectra.lensed,
        "seed": seed,
        "lmax": lmax,
        "alpha": alpha,
        "pol_noise": pol_noise,
        "pixwin": bool(pixwin),
        "version": package_version(),
    }
    return alm, meta
