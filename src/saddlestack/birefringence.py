r"""Uniform cosmic birefringence α (radians) from stacks on critical points, and its power-spectrum bound.

Paper section 5. A uniform rotation E + iB → (E + iB) e^{2iα} turns C^TE + iC^TB into
(C^TE + iC^TB) e^{2iα} (eq. biref_spec). The mean Q_r + iU_r around *temperature* points is
linear in C^{ET} + iC^{BT} (:mod:`saddlestack.theory.profiles`), so the model stack at any α
is exactly

    (Q_r, U_r)(α) = cos 2α · M(0) + sin 2α · M(π/4),

with M(0) the model of the un-rotated spectra and M(π/4) that of ``spectra.rotated(pi/4)``
(= i·M(0) as a complex pattern). :func:`fit_alpha` builds these two templates once per
stack grid and evaluates the Gaussian likelihood on an α grid from five scalar products.

Covariances
-----------
* ``"diagonal"`` (the paper's, after Bunn et al.): bins independent, var = σ²_pix / hits
  with σ_pix = noise / √Ω_pix the white-noise rms per map pixel (noise in µK·arcmin, Ω_pix
  the HEALPix pixel area in arcmin²). It ignores the CMB's own fluctuations in the stack
  and the correlations between bins narrower than the beam.
* :class:`SimulatedCovariance`: the covariance of a *compressed* data vector estimated from
  simulations (saddles: the cos 2ψ and sin 2ψ radial profiles of Q_r and U_r; un-oriented
  extrema: the m = 0 profiles of Q_r and U_r; ``n_bins`` annuli each), inverted with the
  Hartlap et al. (2007) factor (n − p − 2)/(n − 1). It includes the cosmic variance of the
  stacks and the cross-covariance of saddle and extremum stacks made on the same sky, which
  :func:`fit_alpha_joint` needs.

Power-spectrum bound
--------------------
:func:`cl_signal_to_noise`: (S/N)² = f_sky Σ_ℓ (2ℓ+1) (C′^TB_ℓ)² / (C̃^TT_ℓ C̃^BB_ℓ + (C̃^TB_ℓ)²),
C′^TB = C^TE sin 2α, C̃ the un-rotated spectra with beam-deconvolved white noise
N_ℓ / b²_ℓ in EE and BB (temperature noiseless, as in the paper). This is the significance
of C^TB ≠ 0, which equals α/σ_F(α) with σ_F = F^{−1/2} the Fisher error of α from TB up to
a relative O(α²) (sin 2α vs 2α cos 2α: 5e-5 at 0.5°). The paper's eq. (clSN) prints the
numerator unsquared (it is not dimensionless); its noise "n = 0.04 µK" has no unit that
reproduces its S/N (see the README).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _healpix as hpx
from .errors import InputError
from .spectra import Spectra, beam_window

__all__ = ["AlphaPosterior", "SimulatedCovariance", "cl_signal_to_noise", "noise_for_signal_to_noise",
           "alpha_templates", "fit_alpha", "fit_alpha_joint", "compress", "compression_layout",
           "simulated_covariance", "simulate_vectors", "weighted_stack", "matched_weights", "combine_alpha",
           "ensemble_reduction"]

log = logging.getLogger(__name__)

ARCMIN = math.pi / (180 * 60)
#: Orientation modes of :func:`saddlestack.stack` meta that mean "not along the Hessian".
UNORIENTED = ("random", "none", "natural")
#: Point kinds that have a model (a stack of max and min together averages the m = 0 signal away).
MODEL_KINDS = ("saddle", "max", "min")
_COARSE = 2001   # uniform grid points over the prior
_FINE = 2001     # grid points over ±_FINE_WIDTH σ about the maximum
_FINE_WIDTH = 12.0


# -- results ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class AlphaPosterior:
    """Posterior of a uniform birefringence angle α (radians), uniform prior.

    Attributes
    ----------
    mean, std : float
        Posterior mean and standard deviation, radians.
    map : float
        Maximum of the posterior (the maximum-likelihood α within the prior), radians.
    grid : ndarray
        α grid, radians (uniform over the prior plus a fine grid about the maximum).
    log_posterior : ndarray
        ln P(α | d) on ``grid``, up to a constant (0 at the maximum).
    chi2_min : float
        χ² at the maximum.
    dof : int
        Length of the data vector minus one.
    n_points : int
        Points in the fitted stack(s).
    kind : str
        Point kind(s) fitted ("saddle", "max", "min", or e.g. "saddle+max+min").
    meta : dict
        Covariance used, prior range, per-stack details.
    """

    mean: float
    std: float
    map: float
    grid: np.ndarray
    log_posterior: np.ndarray
    chi2_min: float
    dof: int
    n_points: int
    kind: str
    meta: dict[str, Any] = field(default_factory=dict)

    def interval(self, level: float = 0.68) -> tuple[float, float]:
        """Equal-tailed credible interval (radians) holding ``level`` of the posterior."""
        level = float(level)
        if not 0 < level < 1:
            raise InputError(f"level must be in (0, 1), got {level!r}")
        cdf = self._cdf()
        lo, hi = (1 - level) / 2, (1 + level) / 2
        return float(np.interp(lo, cdf, self.grid)), float(np.interp(hi, cdf, self.grid))

    def _cdf(self) -> np.ndarray:
        p = np.exp(self.log_posterior - self.log_posterior.max())
        steps = 0.5 * (p[1:] + p[:-1]) * np.diff(self.grid)
        cdf = np.concatenate([[0.0], np.cumsum(steps)])
        return cdf / cdf[-1]

    @property
    def snr(self) -> float:
        """mean / std, the paper's S/N."""
        return self.mean / self.std if self.std > 0 else math.nan

    def density(self) -> np.ndarray:
        """Normalised posterior density on ``grid``, 1/rad."""
        p = np.exp(self.log_posterior - self.log_posterior.max())
        return p / np.trapezoid(p, self.grid)

    def as_dict(self) -> dict:
        lo, hi = self.interval(0.68)
        return {"kind": self.kind, "n_points": self.n_points, "mean_deg": math.degrees(self.mean),
                "std_deg": math.degrees(self.std), "map_deg": math.degrees(self.map),
                "interval68_deg": [math.degrees(lo), math.degrees(hi)], "snr": self.snr,
                "chi2_min": self.chi2_min, "dof": self.dof,
                "meta": {k: v for k, v in self.meta.items() if isinstance(v, (str, int, float, bool, type(None)))}}


@dataclass(frozen=True, eq=False)
class SimulatedCovariance:
    """Covariance of compressed stack vectors from ``n_sims`` simulations.

    Attributes
    ----------
    vectors : ndarray (n_sims, p)
        The compressed vectors of every simulation, concatenated over the stacks in
        ``layout`` order (µK).
    layout : tuple of (kind, oriented) pairs
        One per stack, in order.
    n_bins : int
        Radial bins per profile.
    r_max : float
        Outer radius of the profiles, radians.
    meta : dict
        How the simulations were made.
    """

    vectors: np.ndarray
    layout: tuple
    n_bins: int
    r_max: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        v = np.asarray(self.vectors, dtype=np.float64)
        if v.ndim != 2 or v.shape[0] < 2:
            raise InputError(f"SimulatedCovariance.vectors must be (n_sims >= 2, p), got shape {v.shape}")
        object.__setattr__(self, "vectors", v)
        object.__setattr__(self, "layout", tuple((str(k), bool(o)) for k, o in self.layout))
        expected = sum(_n_profiles(o) * self.n_bins for _, o in self.layout)
        if expected != v.shape[1]:
            raise InputError(f"SimulatedCovariance: layout {self.layout} with {self.n_bins} bins has "
                             f"{expected} entries, the vectors {v.shape[1]}")

    @property
    def n_sims(self) -> int:
        return self.vectors.shape[0]

    @property
    def dim(self) -> int:
        return self.vectors.shape[1]

    @property
    def covariance(self) -> np.ndarray:
        return np.atleast_2d(np.cov(self.vectors, rowvar=False))

    def precision(self) -> np.ndarray:
        """Hartlap-corrected inverse covariance (n − p − 2)/(n − 1) · C⁻¹."""
        n, p = self.n_sims, self.dim
        if n <= p + 2:
            raise InputError(f"too few simulations: a covariance of dimension {p} needs more than {p + 2} "
                             f"(and for a stable result several times {p}), got {n}")
        return (n - p - 2) / (n - 1) * np.linalg.inv(self.covariance)

    def subset(self, stacks: list) -> "SimulatedCovariance":
        """The block of the stacks ``stacks`` (indices into ``layout``)."""
        offsets = np.cumsum([0] + [_n_profiles(o) * self.n_bins for _, o in self.layout])
        cols = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in stacks])
        return SimulatedCovariance(self.vectors[:, cols], tuple(self.layout[i] for i in stacks),
                                   self.n_bins, self.r_max, dict(self.meta))


# -- power-spectrum bound --------------------------------------------------------------------------
def cl_signal_to_noise(spectra: Spectra, alpha: float, *, pol_noise: float, fwhm: float, lmax: int,
                       fsky: float = 1.0, include_eb: bool = False) -> float:
    """S/N (dimensionless) of a birefringence angle ``alpha`` (radians) in the TB (and EB) spectra.

    TB only: (S/N)² = f_sky Σ_{ℓ=2}^{lmax} (2ℓ+1) (C^TE sin 2α)² / (C̃^TT C̃^BB + (C̃^TB)²).
    With ``include_eb``: the Fisher form of the pair (TB, EB) with its full 2×2 covariance,
    (S/N)² = f_sky Σ (2ℓ+1) sᵀ M⁻¹ s, s = (C^TE sin 2α, ½(C^EE − C^BB) sin 4α) and
    M = [[C̃^TT C̃^BB, C̃^TE C̃^BB], [C̃^TE C̃^BB, C̃^EE C̃^BB]] (Cov(Ĉ^AB, Ĉ^CD) =
    (C^AC C^BD + C^AD C^BC)/(2ℓ+1) at α = 0). For small α this equals α² times the full
    Gaussian Fisher information ½ Σ (2ℓ+1) Tr[C⁻¹ ∂C C⁻¹ ∂C] of the T, E, B covariance.

    Parameters
    ----------
    spectra : Spectra
        Un-rotated, unbeamed C_ℓ in µK².
    alpha : float
        Birefringence angle, radians.
    pol_noise : float
        White noise on Q and U, µK·arcmin: N_ℓ = (pol_noise·arcmin)², deconvolved by the
        polarisation beam (N_ℓ / b_P,ℓ²) and added to C^EE, C^BB.
    fwhm : float
        Gaussian beam FWHM, radians.
    lmax : int
        Highest multipole summed.
    fsky : float
        Observed sky fraction in (0, 1].
    include_eb : bool
        Add EB (beyond the paper).
    """
    if not isinstance(spectra, Spectra):
        raise InputError(f"spectra must be a saddlestack.Spectra, got {type(spectra).__name__}")
    alpha = _check_angle(alpha, "alpha")
    pol_noise = float(pol_noise)
    if not math.isfinite(pol_noise) or pol_noise < 0:
        raise InputError(f"pol_noise must be a non-negative noise level in µK·arcmin, got {pol_noise!r}")
    fsky = float(fsky)
    if not 0 < fsky <= 1:
        raise InputError(f"fsky must be in (0, 1], got {fsky!r}")
    if isinstance(lmax, bool) or int(lmax) != lmax or not 2 <= lmax <= spectra.lmax:
        raise InputError(f"lmax must be an integer in 2..{spectra.lmax} (the spectra's lmax), got {lmax!r}")
    lmax = int(lmax)
    _, bp = beam_window(fwhm, lmax)
    ell = np.arange(lmax + 1)[2:]
    noise = (pol_noise * ARCMIN) ** 2 / bp[2:] ** 2
    tt, te = spectra.tt[2:lmax + 1], spectra.te[2:lmax + 1]
    ee, bb = spectra.ee[2:lmax + 1] + noise, spectra.bb[2:lmax + 1] + noise
    tb = spectra.tb[2:lmax + 1]
    s_tb = te * math.sin(2 * alpha)
    if not include_eb:
        den = tt * bb + tb**2
        if np.any(den <= 0):
            raise InputError("C̃^TT C̃^BB vanishes at some ℓ: with no BB and no noise the TB S/N is infinite; "
                             "give pol_noise > 0")
        return float(math.sqrt(fsky * np.sum((2 * ell + 1) * s_tb**2 / den)))
    s_eb = 0.5 * (spectra.ee[2:lmax + 1] - spectra.bb[2:lmax + 1]) * math.sin(4 * alpha)
    det = bb * bb * (tt * ee - te**2)
    if np.any(det <= 0):
        raise InputError("the TB/EB covariance is singular at some ℓ (no BB and no noise); give pol_noise > 0")
    # sᵀ M⁻¹ s for M = BB · [[TT, TE], [TE, EE]]
    quad = bb * (ee * s_tb**2 - 2 * te * s_tb * s_eb + tt * s_eb**2) / det
    return float(math.sqrt(fsky * np.sum((2 * ell + 1) * quad)))


def noise_for_signal_to_noise(spectra: Spectra, alpha: float, target: float, *, fwhm: float, lmax: int,
                              fsky: float = 1.0, include_eb: bool = False) -> float:
    """White polarisation noise (µK·arcmin) at which :func:`cl_signal_to_noise` equals ``target``."""
    from scipy.optimize import brentq

    target = float(target)
    if not target > 0:
        raise InputError(f"target S/N must be positive, got {target!r}")

    def gap(log_noise):
        return math.log(cl_signal_to_noise(spectra, alpha, pol_noise=math.exp(log_noise), fwhm=fwhm, lmax=lmax,
                                           fsky=fsky, include_eb=include_eb) / target)

    lo, hi = math.log(1e-4), math.log(1e5)
    if gap(lo) < 0 or gap(hi) > 0:
        raise InputError(f"S/N {target} is not reached for any noise in 1e-4..1e5 µK·arcmin")
    return math.exp(brentq(gap, lo, hi, xtol=1e-10))


# -- templates -------------------------------------------------------------------------------------
def _model_qrur(spectra: Spectra, x, y, *, kind: str, oriented: bool, fwhm: float, lmax: int,
                point_field: str, radial_sign: int, bin_average: int) -> np.ndarray:
    """Model (Q_r, U_r) images (2, ny, nx), µK, in the stack's radial sign: the one call of
    ss.theory.model_stack."""
    from .theory import model_stack

    out = model_stack(spectra, x, y, kind=kind, oriented=oriented, fields=("Qr", "Ur"), fwhm=fwhm,
                      lmax=lmax, point_field=point_field, radial_sign=radial_sign, bin_average=bin_average)
    return np.array([out["Qr"], out["Ur"]])


_template_cache: dict = {}


def _describe(stack, spectra: Spectra) -> dict:
    meta = getattr(stack, "meta", None)
    if meta is None or not hasattr(stack, "images"):
        raise InputError(f"stack must be a saddlestack.Stack, got {type(stack).__name__}")
    missing = [f for f in ("Qr", "Ur") if f not in stack.images]
    if missing:
        raise InputError(f"the stack has no {' or '.join(missing)} image (it has {', '.join(stack.images)}); "
                         "stack with fields including 'Qr' and 'Ur'")
    if stack.n_points <= 0:
        raise InputError("the stack holds zero points: there is nothing to fit")
    kind = meta.get("kind")
    if kind not in MODEL_KINDS:
        raise InputError(f"stack kind {kind!r} has no α model: stack saddles, maxima or minima separately "
                         "(points.select('saddle'|'max'|'min')); fit hot and cold spots together "
                         "with fit_alpha_joint")
    point_field = meta.get("catalogue_field") or "T"
    if point_field != "T":
        raise InputError(f"the stack is on critical points of {point_field!r}: the α templates are exact "
                         "only for temperature points (which birefringence does not move)")
    orientation = meta.get("orientation", "hessian" if meta.get("oriented", True) else "random")
    if orientation == "hessian":
        oriented = True
    elif orientation in UNORIENTED:
        oriented = False
    else:
        raise InputError(f"stack orientation {orientation!r} is unknown; expected 'hessian' or one of {UNORIENTED}")
    if kind == "saddle" and not oriented:
        raise InputError("an un-oriented saddle stack carries no α signal (its mean Q_r, U_r vanish): "
                         "stack saddles along their Hessian")
    fwhm = float(meta.get("fwhm", math.nan))
    if not math.isfinite(fwhm) or fwhm < 0:
        raise InputError(f"the stack's meta has no valid beam fwhm ({meta.get('fwhm')!r})")
    spec_fwhm = float(spectra.params.get("fwhm", 0.0))
    model_fwhm = fwhm
    if spec_fwhm > 0:
        if not math.isclose(spec_fwhm, fwhm, rel_tol=1e-6, abs_tol=1e-12):
            raise InputError(f"the stack's beam is {math.degrees(fwhm) * 60:.4g} arcmin but the spectra carry a "
                             f"{math.degrees(spec_fwhm) * 60:.4g} arcmin beam; pass unbeamed spectra")
        model_fwhm = 0.0  # the spectra are beamed already
    nside = meta.get("nside")
    lmax = spectra.lmax if nside is None else min(spectra.lmax, 3 * int(nside) - 1)
    sign = int(meta.get("radial_sign", 1))
    if sign not in (1, -1):
        raise InputError(f"the stack's radial_sign must be +1 or -1, got {sign!r}")
    return {"kind": kind, "oriented": oriented, "fwhm": model_fwhm, "lmax": lmax, "radial_sign": sign,
            "point_field": point_field, "nside": nside, "scale": float(meta.get("model_scale", 1.0))}


def alpha_templates(stack, spectra: Spectra, *, bin_average: int = 1) -> np.ndarray:
    """The two α templates of a stack: (M(0), M(π/4)), shape (2, 2, ny, nx) (template, Q_r/U_r, y, x), µK.

    The model at α is cos 2α · M(0) + sin 2α · M(π/4). ``bin_average`` as in
    :func:`saddlestack.theory.model_stack`. A weighted stack (:func:`weighted_stack`)
    carries ``meta["model_scale"]``, the ratio of its weighted mean ε = λ₊ − λ₋ to the
    uniform one, which multiplies the templates.
    """
    info = _describe(stack, spectra)
    key = (id(spectra), spectra.lmax, info["kind"], info["oriented"], info["fwhm"], info["lmax"],
           info["point_field"], int(bin_average), stack.x.tobytes(), stack.y.tobytes())
    base = _template_cache.get(key)
    if base is None or base[0] is not spectra:
        kw = {k: info[k] for k in ("kind", "oriented", "fwhm", "lmax", "point_field")}
        t0 = _model_qrur(spectra, stack.x, stack.y, radial_sign=1, bin_average=bin_average, **kw)
        t1 = _model_qrur(spectra.rotated(math.pi / 4), stack.x, stack.y, radial_sign=1,
                         bin_average=bin_average, **kw)
        base = (spectra, np.array([t0, t1]))
        if len(_template_cache) > 16:
            _template_cache.clear()
        _template_cache[key] = base
    return info["radial_sign"] * info["scale"] * base[1]


# -- compression -----------------------------------------------------------------------------------
def _n_profiles(oriented: bool) -> int:
    return 4 if oriented else 2


def _compression_matrix(stack, oriented: bool, n_bins: int, r_max: float) -> np.ndarray:
    """(n_profiles·n_bins, 2·ny·nx) linear map from (Q_r, U_r) images to radial mode profiles.

    Oriented: 2⟨Z cos 2ψ⟩ and 2⟨Z sin 2ψ⟩ over each annulus for Z = Q_r, U_r (order Q_r cos,
    Q_r sin, U_r cos, U_r sin); un-oriented: ⟨Z⟩ (Q_r, U_r). Plain means over the bin centres
    of each annulus, so the operator depends only on the grid.
    """
    r = stack.radius().ravel()
    psi = stack.azimuth().ravel()
    edges = np.linspace(0.0, r_max, n_bins + 1)
    which = np.digitize(r, edges) - 1
    npix = r.size
    modes = [2 * np.cos(2 * psi), 2 * np.sin(2 * psi)] if oriented else [np.ones(npix)]
    rows = []
    for z in range(2):
        for mode in modes:
            for k in range(n_bins):
                row = np.zeros(2 * npix)
                sel = which == k
                if not sel.any():
                    raise InputError(f"radial bin {k} ({edges[k]:.4g}..{edges[k + 1]:.4g} rad) holds no stack bin; "
                                     "use fewer radial bins or a larger r_max")
                row[z * npix + np.flatnonzero(sel)] = mode[sel] / sel.sum()
                rows.append(row)
    return np.array(rows)


def compression_layout(stack, *, n_bins: int = 12, r_max: float | None = None):
    """(oriented, n_bins, r_max) of the compressed vector of ``stack`` (checked)."""
    oriented = stack.meta.get("orientation", "hessian") == "hessian"
    if isinstance(n_bins, bool) or int(n_bins) != n_bins or not 2 <= n_bins <= 100:
        raise InputError(f"n_bins must be an integer in 2..100, got {n_bins!r}")
    half = 0.5 * float(stack.size)
    r_max = half if r_max is None else float(r_max)
    if not 0 < r_max <= half * math.sqrt(2):
        raise InputError(f"r_max must be in (0, {half * math.sqrt(2):.4g}] rad for this patch, got {r_max!r}")
    return oriented, int(n_bins), r_max


def compress(stack, *, n_bins: int = 12, r_max: float | None = None, images=None) -> np.ndarray:
    """Compressed data vector of a stack (µK): radial profiles of the azimuthal modes that carry α.

    Saddles (oriented): the cos 2ψ and sin 2ψ parts of Q_r and U_r; un-oriented extrema: the
    m = 0 parts of Q_r and U_r; ``n_bins`` annuli out to ``r_max`` (default: half the patch).
    ``images`` (2, ny, nx) compresses those instead of the stack's own (e.g. a template).
    """
    oriented, n_bins, r_max = compression_layout(stack, n_bins=n_bins, r_max=r_max)
    mat = _compression_matrix(stack, oriented, n_bins, r_max)
    data = np.array([stack["Qr"], stack["Ur"]]) if images is None else np.asarray(images)
    return mat @ data.reshape(-1)


# -- fitting ---------------------------------------------------------------------------------------
def _check_angle(value, name):
    value = float(value)
    if not math.isfinite(value) or abs(value) > math.pi:
        raise InputError(f"{name} must be a finite angle in radians, got {value!r}")
    return value


def _check_range(alpha_range, grid):
    try:
        lo, hi = (float(v) for v in alpha_range)
    except (TypeError, ValueError):
        raise InputError(f"alpha_range must be a pair (low, high) in radians, got {alpha_range!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise InputError(f"alpha_range must be finite with low < high (radians), got {alpha_range!r}")
    if hi - lo > math.pi + 1e-12:
        raise InputError(f"alpha_range {alpha_range!r} is wider than π: the model has period π in α, "
                         "so the prior must be at most π wide")
    if grid is not None:
        grid = np.asarray(grid, dtype=np.float64)
        if grid.ndim != 1 or grid.size < 3 or not np.all(np.isfinite(grid)) or np.any(np.diff(grid) <= 0):
            raise InputError("grid must be an increasing 1-D array of at least 3 angles (radians)")
        if grid[0] < lo - 1e-12 or grid[-1] > hi + 1e-12:
            raise InputError(f"grid spans {grid[0]:.6g}..{grid[-1]:.6g} rad, outside the prior "
                             f"alpha_range = ({lo:.6g}, {hi:.6g}) rad")
    return lo, hi, grid


def _posterior(dd, a, f, *, lo, hi, grid, dof, n_points, kind, meta) -> AlphaPosterior:
    """Posterior of χ²(α) = dd − 2 (c a0 + s a1) + (c² F00 + 2cs F01 + s² F11), c, s = cos 2α, sin 2α."""
    if not f[0, 0] > 0 or not f[1, 1] > 0:
        raise InputError("the α model is zero on the fitted bins: these stacks carry no birefringence signal")

    def chi2(alpha):
        c, s = np.cos(2 * alpha), np.sin(2 * alpha)
        return dd - 2 * (c * a[0] + s * a[1]) + c * c * f[0, 0] + 2 * c * s * f[0, 1] + s * s * f[1, 1]

    if grid is None:
        coarse = np.linspace(lo, hi, _COARSE)
        best = coarse[np.argmin(chi2(coarse))]
        # curvature of χ² at the best coarse point sets the fine window: d²χ²/dα² = 2/σ²
        h = 1e-4
        curv = (chi2(best + h) - 2 * chi2(best) + chi2(best - h)) / h**2
        sigma = math.sqrt(2 / curv) if curv > 0 else (hi - lo)
        width = _FINE_WIDTH * sigma
        fine = np.linspace(max(lo, best - width), min(hi, best + width), _FINE)
        grid = np.union1d(coarse, fine)
    values = chi2(grid)
    logp = -0.5 * (values - values.min())
    p = np.exp(logp)
    norm = np.trapezoid(p, grid)
    mean = float(np.trapezoid(p * grid, grid) / norm)
    var = float(np.trapezoid(p * (grid - mean) ** 2, grid) / norm)
    i = int(np.argmax(logp))
    return AlphaPosterior(mean=mean, std=math.sqrt(max(var, 0.0)), map=float(grid[i]), grid=grid,
                          log_posterior=logp, chi2_min=float(values.min()), dof=int(dof), n_points=int(n_points),
                          kind=kind, meta=dict(meta, prior=[lo, hi]))


def _diagonal_terms(stack, spectra, noise, bin_average):
    """(dd, a, F, n_data) of one stack with the paper's diagonal covariance."""
    noise = float(noise) if noise is not None else math.nan
    if not math.isfinite(noise) or noise <= 0:
        raise InputError(f"noise must be the positive white polarisation noise in µK·arcmin, got {noise!r} "
                         "(the diagonal covariance is noise/hits; a noise-free sky needs a simulated covariance)")
    templates = alpha_templates(stack, spectra, bin_average=bin_average)
    nside = stack.meta.get("nside")
    if nside is None:
        raise InputError("the stack's meta has no nside: the diagonal covariance needs the map pixel area")
    pix_arcmin2 = hpx.nside2pixarea(int(nside)) / ARCMIN**2
    sigma2 = noise**2 / pix_arcmin2  # µK² per map pixel
    hits = np.asarray(stack.hits, dtype=np.float64)
    n_eff = float(stack.meta.get("n_eff", stack.n_points))
    hits = hits * (n_eff / stack.n_points)  # a weighted stack: var = σ² Σw²/(Σw)² ≈ σ²/(hits n_eff/N)
    good = hits > 0
    inv = hits[good] / sigma2
    d = np.array([stack["Qr"][good], stack["Ur"][good]])
    t = templates[:, :, good]
    dd = float(np.sum(inv * d * d))
    a = np.array([np.sum(inv * t[k] * d) for k in range(2)])
    f = np.array([[np.sum(inv * t[j] * t[k]) for k in range(2)] for j in range(2)])
    return dd, a, f, 2 * int(good.sum())


def fit_alpha(stack, spectra: Spectra, *, noise: float | None = None, covariance="diagonal", weights=None,
              alpha_range=(-math.pi / 4, math.pi / 4), grid=None, bin_average: int = 1) -> AlphaPosterior:
    """Posterior of the birefringence angle α (radians) from one stack's Q_r, U_r images (µK).

    Parameters
    ----------
    stack : Stack
        With Q_r and U_r; ``meta`` gives the point kind ("saddle", "max", "min"), the
        orientation ("hessian" or un-oriented), the beam, the radial sign and the Nside.
    spectra : Spectra
        Un-rotated, unbeamed fiducial C_ℓ (µK²) of the sky the stack was made on.
    noise : float
        White polarisation noise in µK·arcmin (as ``simulate_sky(pol_noise=)``), for the
        diagonal covariance.
    covariance : "diagonal" or SimulatedCovariance
        The paper's σ²_pix/hits, or a covariance of the compressed vector (one stack).
    weights : None
        Point weights belong to the stack: make it with :func:`weighted_stack`, whose
        ``meta`` carries the model scale and effective number of points. Passing weights
        here is refused (they cannot be applied after stacking).
    alpha_range : (float, float)
        Uniform prior, radians, at most π wide.
    grid : array_like, optional
        Explicit α grid (radians) inside ``alpha_range``; default: uniform over the prior
        plus a fine grid of ±12σ about the maximum.
    bin_average : int
        Sub-bin averaging of the model (:func:`saddlestack.theory.model_stack`).

    Returns
    -------
    AlphaPosterior
    """
    if weights is not None:
        raise InputError("weights are applied when stacking: use birefringence.weighted_stack(sky, points, "
                         "weights) and fit that stack")
    lo, hi, grid = _check_range(alpha_range, grid)
    info = _describe(stack, spectra)
    if isinstance(covariance, str):
        if covariance != "diagonal":
            raise InputError(f"covariance must be 'diagonal' or a SimulatedCovariance, got {covariance!r}")
        dd, a, f, n = _diagonal_terms(stack, spectra, noise, bin_average)
        label = "diagonal (noise/hits)"
    else:
        return fit_alpha_joint([stack], spectra, covariance=covariance, alpha_range=alpha_range, grid=grid,
                               bin_average=bin_average)
    return _posterior(dd, a, f, lo=lo, hi=hi, grid=grid, dof=n - 1, n_points=stack.n_points, kind=info["kind"],
                      meta={"covariance": label, "noise_uK_arcmin": float(noise),
                            "oriented": info["oriented"], "weighted": "n_eff" in stack.meta})


def fit_alpha_joint(stacks, spectra: Spectra, *, covariance, noise: float | None = None,
                    alpha_range=(-math.pi / 4, math.pi / 4), grid=None, bin_average: int = 1) -> AlphaPosterior:
    """Posterior of α (radians) from several stacks of one sky fitted together (e.g. saddles, hot, cold spots).

    Parameters
    ----------
    stacks : sequence of Stack
        Each as in :func:`fit_alpha`, on the same grid and beam.
    spectra : Spectra
        Un-rotated fiducial C_ℓ, µK².
    covariance : SimulatedCovariance or "diagonal"
        A covariance of the concatenated compressed vectors (its ``layout`` must match the
        stacks: the same kinds and orientations in the same order), inverted with the
        Hartlap factor; or "diagonal", which treats the stacks as independent (χ² summed,
        ``noise`` in µK·arcmin needed) — right for hot and cold spots only when the noise
        dominates, and never for stacks sharing points' pixels and cosmic variance.
    noise : float, optional
        For ``covariance="diagonal"``.
    alpha_range, grid, bin_average
        As in :func:`fit_alpha`.
    """
    stacks = list(stacks)
    if not stacks:
        raise InputError("stacks is empty: give at least one stack")
    lo, hi, grid = _check_range(alpha_range, grid)
    infos = [_describe(s, spectra) for s in stacks]
    first = stacks[0]
    for s in stacks[1:]:
        if s.x.shape != first.x.shape or not np.allclose(s.x, first.x) or not np.allclose(s.y, first.y):
            raise InputError("the stacks have different grids; make them with the same size and npix")
        if not math.isclose(float(s.meta["fwhm"]), float(first.meta["fwhm"]), rel_tol=1e-9):
            raise InputError("the stacks come from maps with different beams")
    kind = "+".join(i["kind"] for i in infos)
    n_points = sum(s.n_points for s in stacks)
    if isinstance(covariance, str):
        if covariance != "diagonal":
            raise InputError(f"covariance must be 'diagonal' or a SimulatedCovariance, got {covariance!r}")
        terms = [_diagonal_terms(s, spectra, noise, bin_average) for s in stacks]
        dd = sum(t[0] for t in terms)
        a = sum(t[1] for t in terms)
        f = sum(t[2] for t in terms)
        n = sum(t[3] for t in terms)
        return _posterior(dd, a, f, lo=lo, hi=hi, grid=grid, dof=n - 1, n_points=n_points, kind=kind,
                          meta={"covariance": "diagonal (noise/hits), stacks independent",
                                "noise_uK_arcmin": float(noise)})
    if not isinstance(covariance, SimulatedCovariance):
        raise InputError(f"covariance must be a SimulatedCovariance or 'diagonal', got {type(covariance).__name__}")
    layout = tuple((i["kind"], i["oriented"]) for i in infos)
    if layout != covariance.layout:
        raise InputError(f"the covariance was estimated for stacks {covariance.layout}, not {layout}")
    d, t = [], []
    for s in stacks:
        opts = dict(n_bins=covariance.n_bins, r_max=covariance.r_max)
        d.append(compress(s, **opts))
        temps = alpha_templates(s, spectra, bin_average=bin_average)
        t.append(np.array([compress(s, images=temps[k], **opts) for k in range(2)]))
    d = np.concatenate(d)
    t = np.concatenate(t, axis=1)
    if d.size != covariance.dim:
        raise InputError(f"the covariance has dimension {covariance.dim}, the data vector {d.size}")
    prec = covariance.precision()
    dd = float(d @ prec @ d)
    a = t @ prec @ d
    f = t @ prec @ t.T
    return _posterior(dd, a, f, lo=lo, hi=hi, grid=grid, dof=d.size - 1, n_points=n_points, kind=kind,
                      meta={"covariance": "simulations (compressed, Hartlap)", "n_sims": covariance.n_sims,
                            "dim": covariance.dim, "n_bins": covariance.n_bins, "r_max": covariance.r_max,
                            "hartlap": (covariance.n_sims - covariance.dim - 2) / (covariance.n_sims - 1)})


# -- weights ---------------------------------------------------------------------------------------
def matched_weights(points) -> np.ndarray:
    """The matched weight of oriented saddles: w = λ₊ − λ₋ = |ε| (µK/rad²), one per point.

    The mean Q_r, U_r of an oriented saddle given its Hessian is ε₁ = λ₊ − λ₋ times a fixed
    pattern (its f and ∇²f terms average away by the T → −T symmetry of saddles), and every
    point carries about the same noise, so w ∝ ε maximises the S/N of the stack's amplitude
    (by Cauchy–Schwarz the gain over uniform weights is √⟨ε²⟩ / ⟨ε⟩).
    """
    eig = np.asarray(points.eigenvalues, dtype=np.float64)
    return eig[:, 0] - eig[:, 1]


def weighted_stack(sky, points, weights, *, rng=None, with_plain: bool = False, **stack_kwargs):
    """Weighted mean stack (µK): :func:`saddlestack.stack` with ``weights=``, each point's
    samples counting with its weight, plus what the fit needs: ``meta["model_scale"]`` =
    ⟨ε w⟩/⟨w⟩ / ⟨ε⟩ (ε = λ₊ − λ₋), which scales the uniform model of oriented saddles to this
    stack (exact for saddles, whose mean pattern is ∝ ε), and ``meta["n_eff"]`` = (Σw)²/Σw².
    ``with_plain=True`` returns ``(weighted, plain)``: the uniform stack of the same points too,
    from the same pass (:func:`saddlestack.stacking.stack_weighted_and_plain`).

    Parameters
    ----------
    sky, points
        As for :func:`saddlestack.stack`.
    weights : array_like (len(points),)
        Non-negative weights, not all zero.
    rng : numpy.random.Generator, int or None
        For random orientations.
    **stack_kwargs
        Passed to :func:`saddlestack.stack`.
    """
    from . import stack as _stack
    from .stacking import stack_weighted_and_plain

    if with_plain:
        out, plain = stack_weighted_and_plain(sky, points, weights, rng=rng, **stack_kwargs)
    else:
        out = _stack(sky, points, weights=weights, rng=rng, **stack_kwargs)
    w = np.asarray(weights, dtype=np.float64)
    eps = matched_weights(points)
    scale = float(np.sum(w * eps) / w.sum() / eps.mean()) if eps.mean() != 0 else 1.0
    if out.n_points == 0:
        raise InputError("no point with a positive weight could be stacked")
    out.meta.update(model_scale=scale, weights="per point", kind=points.meta.get("selection"))
    return (out, plain) if with_plain else out


def ensemble_reduction(task, sky, stacks) -> dict:
    """Ensemble reduction (``StackTask(reductions=(birefringence.ensemble_reduction,))``) for the
    fits: each kind's α̂ posterior mean and σ (``alpha/<kind>/mean``, ``.../std``, as the
    ``alpha`` reduction) and its compressed vector (:func:`compress` with ``task.nbins`` bins
    out to half the patch) as ``profile/<kind>/compressed``, so that the runner's covariance is
    the one :func:`fit_alpha_joint` needs and ``alpha_covariance`` the one of
    :func:`combine_alpha`."""
    spec = task.spectra()
    out = {}
    for kind, st in stacks.items():
        post = fit_alpha(st, spec, noise=task.pol_noise)
        out[f"alpha/{kind}/mean"] = float(post.mean)
        out[f"alpha/{kind}/std"] = float(post.std)
        out[f"profile/{kind}/compressed"] = compress(st, n_bins=task.nbins, r_max=0.5 * task.size)
    return out


def combine_alpha(posteriors, covariance, *, n_sims: int, alpha_range=(-math.pi / 4, math.pi / 4)) -> AlphaPosterior:
    """Joint α from per-kind estimates and their covariance over simulations.

    Each kind's α̂ (its :func:`fit_alpha` posterior mean) compresses that stack to one number;
    the covariance C of the K numbers over simulated skies (``EnsembleResult.alpha_covariance``:
    the ensemble runner with the ``alpha`` reduction) holds their cross-correlation, which the
    diagonal fit treats as zero. The joint estimate is the minimum-variance combination
    α̂ = 1ᵀPα̂ₖ / 1ᵀP1 with the Hartlap-corrected precision P = (N − K − 2)/(N − 1) C⁻¹, and
    σ² = 1/1ᵀP1 (a Gaussian posterior). A K = 3 covariance is stable with a few tens of
    simulations, where the compressed profiles (tens of entries) need hundreds.

    Parameters
    ----------
    posteriors : sequence of AlphaPosterior
        One per kind, in the order of the covariance's rows.
    covariance : ndarray (K, K)
        Covariance of the per-kind α̂ over simulations, radians².
    n_sims : int
        Simulations behind ``covariance`` (> K + 2).
    """
    posts = list(posteriors)
    k = len(posts)
    c = np.asarray(covariance, dtype=np.float64)
    if k < 1 or c.shape != (k, k):
        raise InputError(f"covariance must be {k} x {k}, one row per posterior; got shape {c.shape}")
    if not np.all(np.isfinite(c)) or not np.allclose(c, c.T) or np.any(np.linalg.eigvalsh(c) <= 0):
        raise InputError("covariance must be finite, symmetric and positive definite")
    n_sims = int(n_sims)
    if n_sims <= k + 2:
        raise InputError(f"a {k} x {k} covariance needs more than {k + 2} simulations for its inverse, got {n_sims}")
    hartlap = (n_sims - k - 2) / (n_sims - 1)
    prec = hartlap * np.linalg.inv(c)
    est = np.array([p.mean for p in posts])
    one = np.ones(k)
    fisher = float(one @ prec @ one)
    weights = prec @ one / fisher
    mean = float(weights @ est)
    std = 1.0 / math.sqrt(fisher)
    resid = est - mean
    lo, hi = _check_range(alpha_range, None)[:2]
    grid = np.union1d(np.linspace(lo, hi, _COARSE),
                      np.linspace(max(lo, mean - _FINE_WIDTH * std), min(hi, mean + _FINE_WIDTH * std), _FINE))
    logp = -0.5 * ((grid - mean) / std) ** 2
    logp -= logp.max()
    return AlphaPosterior(mean=mean, std=std, map=float(grid[np.argmax(logp)]), grid=grid, log_posterior=logp,
                          chi2_min=float(resid @ prec @ resid), dof=k - 1,
                          n_points=int(sum(p.n_points for p in posts)), kind="+".join(p.kind for p in posts),
                          meta={"covariance": f"per-kind α̂ over {n_sims} simulations (Hartlap {hartlap:.3f})",
                                "weights": weights.tolist(), "kinds": [p.kind for p in posts],
                                "correlation": (c / np.sqrt(np.outer(np.diag(c), np.diag(c)))).tolist(),
                                "prior": [lo, hi]})


# -- simulations -----------------------------------------------------------------------------------
_SIM_KINDS = {"saddle": ("saddle", "hessian"), "max": ("max", "random"), "min": ("min", "random")}


def simulate_vectors(task) -> np.ndarray:
    """Compressed vectors of one simulation, concatenated over ``task["kinds"]`` (µK).

    ``task``: dict with spectra, seed (a SeedSequence), nside, fwhm, pol_noise, alpha, lmax,
    size, npix, kinds, n_bins, r_max, refine. A module-level function of one argument, so
    any executor's ``map`` can run it.
    """
    from . import find_critical_points, simulate_sky, stack

    sim_rng, orient_rng = (np.random.default_rng(s) for s in task["seed"].spawn(2))
    sky = simulate_sky(task["spectra"], task["nside"], fwhm=task["fwhm"], rng=sim_rng, lmax=task["lmax"],
                       alpha=task["alpha"], pol_noise=task["pol_noise"])
    points = find_critical_points(sky, refine=task["refine"])
    out = []
    for kind in task["kinds"]:
        sel, orientation = _SIM_KINDS[kind]
        st = stack(sky, points.select(sel), size=task["size"], npix=task["npix"], fields=("Qr", "Ur"),
                   orientation=orientation, rng=orient_rng)
        out.append(compress(st, n_bins=task["n_bins"], r_max=task["r_max"]))
    return np.concatenate(out)


def simulated_covariance(spectra: Spectra, *, n_sims: int, nside: int, fwhm: float, pol_noise: float,
                         alpha: float = 0.0, seed=None, lmax: int | None = None, size: float = math.radians(4.0),
                         npix: int = 40, kinds=("saddle", "max", "min"), n_bins: int = 12,
                         r_max: float | None = None, refine: bool = True, pool=None,
                         progress: bool = False) -> SimulatedCovariance:
    """Covariance of compressed stacks (saddles oriented, hot/cold spots randomly oriented) from simulations.

    Each simulation draws a sky (``simulate_sky``), finds its critical points, stacks Q_r, U_r
    on each kind of ``kinds`` and compresses them (:func:`compress`). Seeds come from
    ``SeedSequence(seed).spawn(n_sims)``. ``pool``: any object with a ``map`` method (e.g. the
    ensemble runner, a multiprocessing or dask pool); default the built-in serial ``map``.
    Units: angles in radians, noise in µK·arcmin.
    """
    if isinstance(n_sims, bool) or int(n_sims) != n_sims or n_sims < 2:
        raise InputError(f"n_sims must be an integer >= 2, got {n_sims!r}")
    kinds = tuple(kinds)
    for k in kinds:
        if k not in _SIM_KINDS:
            raise InputError(f"kinds must be among {tuple(_SIM_KINDS)}, got {k!r}")
    lmax = min(3 * int(nside) - 1, spectra.lmax) if lmax is None else int(lmax)
    half = 0.5 * float(size)
    r_max = half if r_max is None else float(r_max)
    seeds = np.random.SeedSequence(seed).spawn(int(n_sims))
    base = dict(spectra=spectra, nside=int(nside), fwhm=float(fwhm), pol_noise=float(pol_noise), alpha=float(alpha),
                lmax=lmax, size=float(size), npix=int(npix), kinds=kinds, n_bins=int(n_bins), r_max=r_max,
                refine=refine)
    tasks = [dict(base, seed=s) for s in seeds]
    mapper = map if pool is None else pool.map
    results = mapper(simulate_vectors, tasks)
    if progress:
        try:
            from tqdm.auto import tqdm

            results = tqdm(results, total=len(tasks), unit="sim", desc="covariance")
        except ImportError:
            pass
    vectors = np.array(list(results))
    layout = tuple((_SIM_KINDS[k][0], _SIM_KINDS[k][1] == "hessian") for k in kinds)
    meta = {k: v for k, v in base.items() if k != "spectra"}
    meta.update(seed=seed if seed is None or isinstance(seed, int) else repr(seed), n_sims=int(n_sims))
    return SimulatedCovariance(vectors=vectors, layout=layout, n_bins=int(n_bins), r_max=r_max, meta=meta)
