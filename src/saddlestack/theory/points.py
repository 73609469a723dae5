r"""Expected numbers of saddles, maxima and minima of an isotropic Gaussian field on the sphere.

Exact on the sphere (Kac–Rice formula with the covariant Hessian), with the flat-sky limit
as an option; everything is a one-dimensional quadrature (scipy), no Monte Carlo.
Derivations: docs/theory.md#kac-rice-counts.

* Moments of C_ℓ b_ℓ², w_ℓ = (2ℓ+1)/(4π) C_ℓ b_ℓ², L = ℓ(ℓ+1): σ0² = Σ w, σ1² = Σ w L,
  σκ² = Σ w L², σε² = Σ w L(L−2); ρ = σ1²/(σ0 σκ); ν = f/σ0, x = κ/σκ, ν | x ~ N(−ρx, 1−ρ²)
  (docs/theory.md#moments).
* Counts N = 4π p_∇(0) E[|det H| 1(kind) 1(ν)], p_∇(0) = 1/(π σ1²); means over points carry
  the same |det H| weight: ⟨λ±⟩ = E[λ± |det H| 1]/E[|det H| 1], det H = (κ² − |ε|²)/4,
  λ± = (κ ± |ε|)/2. The |ε| average is closed form; one integral over x remains,
  :func:`kac_rice_integral`, the one integrator (also of the profiles' ⟨ν⟩).
* Checks (tested): N_max + N_min − N_saddle = 2 on the sphere (Euler characteristic), and
  0 with saddle fraction 1/2 in the flat limit σε² = σκ²; the naive fraction without the
  |det H| weight is 1/√3 (``saddle_fraction_naive``).
* The paper's unit σ/a² = σκ/√8 (``mean_eigenvalues_flat_units``): flat-sky saddles have
  ⟨λ±⟩ = ±2.054 σ/a², not its 1.027 (docs/theory.md#mean-eigenvalues).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field as dc_field
from typing import Any

import numpy as np
from scipy import special

from ..errors import InputError, check_choice, check_fwhm, check_nside
from ..spectra import Spectra, beam_window

__all__ = ["KINDS", "HessianMoments", "PointStatistics", "hessian_moments", "point_counts",
           "kac_rice_integral", "det_weight"]

#: The three kinds of non-degenerate critical points of a function on a surface.
KINDS = ("saddle", "max", "min")

#: Spectrum attribute and beam (0: temperature b_T, 1: polarisation b_P) of each field.
_FIELDS = {"T": ("tt", 0), "E": ("ee", 1), "B": ("bb", 1)}

#: Relative tolerance asked of every quadrature. QUADPACK refuses tighter than ~1e-14; at
#: 1e-13 the separately integrated counts still cancel to ~1e-9 in the Euler characteristic
#: of a sky with ~1e5 critical points.
_EPSREL = 1e-13
#: Below this conditional standard deviation of ν given κ (spectra concentrated on a few
#: multipoles, ρ → 1) the threshold probability is treated as a step, to relative error ~ it.
_MIN_CONDITIONAL_SD = 1e-6
_SQRT_PI = math.sqrt(math.pi)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@dataclass(frozen=True)
class HessianMoments:
    """Spectral moments of a field, in µK, µK/rad and µK/rad² (docs/theory.md#moments).

    Attributes
    ----------
    sigma0 : float
        rms of the field, µK.
    sigma1 : float
        rms of |∇f|, µK/rad.
    sigma_kappa : float
        rms of κ = ∇²f, µK/rad².
    sigma_eps : float
        rms of |ε|, the modulus of the spin-2 part of the Hessian, µK/rad².
    rho : float
        −corr(f, ∇²f) = σ1²/(σ0 σκ), dimensionless, in [0, 1] (1 for a single multipole).
    lmax : int
        Highest multipole summed.
    field : str
        "T", "E" or "B".
    """

    sigma0: float
    sigma1: float
    sigma_kappa: float
    sigma_eps: float
    rho: float
    lmax: int
    field: str

    @property
    def flat_unit(self) -> float:
        """The paper's σ/a² = σκ/√8 (its eq. XX), µK/rad²."""
        return self.sigma_kappa / math.sqrt(8.0)

    def as_dict(self) -> dict[str, Any]:
        """The moments, ρ and σ/a² as a flat dict (µK, µK/rad, µK/rad²)."""
        return {"sigma0": self.sigma0, "sigma1": self.sigma1, "sigma_kappa": self.sigma_kappa,
                "sigma_eps": self.sigma_eps, "rho": self.rho, "flat_unit": self.flat_unit,
                "lmax": self.lmax, "field": self.field}


@dataclass(frozen=True)
class PointStatistics:
    """Expected critical-point counts over the whole sphere (numbers) and mean Hessians (µK/rad²).

    Attributes
    ----------
    n_saddle, n_max, n_min : float
        Expected numbers over 4π sr of saddles, maxima and minima with ν in (nu_min, nu_max).
    saddle_fraction_naive : float
        Saddle fraction from conditioning on a critical point *at* a point, without the
        |det H| weight (1/√3 in the flat limit); kept to show the paper's App. B error.
    mean_eigenvalues : dict
        kind -> (⟨λ+⟩, ⟨λ−⟩), mean Hessian eigenvalues over points of that kind, µK/rad²
        (NaN for a kind with no points).
    mean_abs_eps : dict
        kind -> ⟨|ε|⟩ = ⟨λ+ − λ−⟩, µK/rad².
    moments : HessianMoments
    nu_min, nu_max : float
        Thresholds on ν = f/σ0 (±inf when unbounded).
    flat : bool
        Whether the flat-sky limit σε² = σκ² was used.
    """

    n_saddle: float
    n_max: float
    n_min: float
    saddle_fraction_naive: float
    mean_eigenvalues: dict = dc_field(repr=False)
    mean_abs_eps: dict = dc_field(repr=False)
    moments: HessianMoments = dc_field(repr=False)
    nu_min: float = -math.inf
    nu_max: float = math.inf
    flat: bool = False

    @property
    def n_extrema(self) -> float:
        """Expected number of maxima plus minima."""
        return self.n_max + self.n_min

    @property
    def n_critical(self) -> float:
        """Expected number of critical points of all kinds."""
        return self.n_saddle + self.n_max + self.n_min

    @property
    def euler(self) -> float:
        """n_max + n_min − n_saddle: 2 on the sphere, 0 flat (without thresholds)."""
        return self.n_max + self.n_min - self.n_saddle

    @property
    def saddle_fraction(self) -> float:
        """Fraction of critical points that are saddles (|det H|-weighted, the right one).

        NaN when no critical point is expected (a threshold far in the tail)."""
        total = self.n_critical
        return self.n_saddle / total if total > 0 else math.nan

    @property
    def mean_eigenvalues_flat_units(self) -> dict:
        """kind -> (⟨λ+⟩, ⟨λ−⟩) in units of the paper's σ/a² = σκ/√8 (dimensionless)."""
        unit = self.moments.flat_unit
        return {k: (lp / unit, lm / unit) for k, (lp, lm) in self.mean_eigenvalues.items()}

    @property
    def mean_half_splitting(self) -> dict:
        """kind -> ⟨(λ+ − λ−)/2⟩ = ⟨|ε|⟩/2, µK/rad² (sets the quadrupole of oriented stacks)."""
        return {k: v / 2 for k, v in self.mean_abs_eps.items()}

    def as_dict(self) -> dict[str, Any]:
        """Every number (and the moments, prefixed ``moments_``) as one flat dict, for logging,
        JSON or a table row; eigenvalues in µK/rad² and, suffixed ``_flat_units``, in σ/a²."""
        out = {"n_saddle": self.n_saddle, "n_max": self.n_max, "n_min": self.n_min,
               "n_extrema": self.n_extrema, "euler": self.euler,
               "saddle_fraction": self.saddle_fraction,
               "saddle_fraction_naive": self.saddle_fraction_naive,
               "nu_min": self.nu_min, "nu_max": self.nu_max, "flat": self.flat}
        flat_units = self.mean_eigenvalues_flat_units
        for kind in KINDS:
            lp, lm = self.mean_eigenvalues[kind]
            out[f"lambda_plus_{kind}"], out[f"lambda_minus_{kind}"] = lp, lm
            fp, fm = flat_units[kind]
            out[f"lambda_plus_{kind}_flat_units"], out[f"lambda_minus_{kind}_flat_units"] = fp, fm
            out[f"abs_eps_{kind}"] = self.mean_abs_eps[kind]
        out.update({f"moments_{k}": v for k, v in self.moments.as_dict().items()})
        return out


# -- public functions ----------------------------------------------------------
def hessian_moments(spectra: Spectra, fwhm: float = 0.0, *, field: str = "T",
                    lmax: int | None = None, pixwin_nside: int | None = None) -> HessianMoments:
    """Spectral moments σ0 (µK), σ1 (µK/rad), σκ, σε (µK/rad²) of a beam-smoothed field.

    Parameters
    ----------
    spectra : Spectra
        C_ℓ in µK².
    fwhm : float
        Gaussian beam FWHM in radians (0: no beam).
    field : {"T", "E", "B"}
        Which auto-spectrum: ``tt`` with the temperature beam, ``ee``/``bb`` with the
        polarisation beam.
    lmax : int, optional
        Highest multipole to sum (default: all of ``spectra``).
    pixwin_nside : int, optional
        Also apply the HEALPix pixel window of this Nside.

    Returns
    -------
    HessianMoments
    """
    if not isinstance(spectra, Spectra):
        raise InputError(f"spectra must be a saddlestack Spectra, got {type(spectra).__name__}")
    check_choice(field, tuple(_FIELDS), "field")
    lmax = _check_lmax(lmax, spectra.lmax)
    fwhm = check_fwhm(fwhm)
    if pixwin_nside is not None:
        pixwin_nside = check_nside(pixwin_nside, "pixwin_nside")
    name, beam_index = _FIELDS[field]
    beam = beam_window(fwhm, lmax, pixwin_nside=pixwin_nside)[beam_index]
    ell = np.arange(lmax + 1, dtype=np.float64)
    w = (2 * ell + 1) / (4 * np.pi) * getattr(spectra, name)[: lmax + 1] * beam**2
    big_l = ell * (ell + 1)
    s0, s1 = w.sum(), (w * big_l).sum()
    sk, se = (w * big_l**2).sum(), (w * big_l * (big_l - 2)).sum()
    if not s1 > 0:
        raise InputError(f"spectra.{name} has no power at ell >= 1 (up to lmax={lmax}), "
                         f"so field {field!r} has no critical points to count")
    # 1 − ρ² = Var_w(L)/E_w(L²) (weights w): two-pass, so that ρ is exactly 1 for a single
    # multipole instead of 1 − O(1e-16), which would make ν | κ a needlessly steep step.
    mean_l = s1 / s0
    one_minus_rho2 = (w * (big_l - mean_l) ** 2).sum() / sk
    rho = math.sqrt(min(1.0, max(0.0, 1.0 - one_minus_rho2)))
    return HessianMoments(sigma0=math.sqrt(s0), sigma1=math.sqrt(s1), sigma_kappa=math.sqrt(sk),
                          sigma_eps=math.sqrt(max(se, 0.0)), rho=rho, lmax=lmax, field=field)


def point_counts(spectra: Spectra, fwhm: float = 0.0, *, field: str = "T", lmax: int | None = None,
                 nu_min: float | None = None, nu_max: float | None = None,
                 pixwin_nside: int | None = None, flat: bool = False) -> PointStatistics:
    """Expected numbers of saddles, maxima, minima on the whole sky and their mean Hessian eigenvalues (µK/rad²).

    Kac–Rice on the sphere for an isotropic Gaussian field (docs/theory.md#kac-rice-counts).

    Parameters
    ----------
    spectra : Spectra
        C_ℓ in µK².
    fwhm : float
        Gaussian beam FWHM in radians.
    field : {"T", "E", "B"}
        Field whose critical points are counted.
    lmax : int, optional
        Highest multipole (default: all of ``spectra``).
    nu_min, nu_max : float, optional
        Keep only points with nu_min < f/σ0 < nu_max (None: unbounded), for every kind.
    pixwin_nside : int, optional
        Also apply the HEALPix pixel window of this Nside.
    flat : bool
        Use the flat-sky limit σε² = σκ² (Euler characteristic 0, saddle fraction 1/2).

    Returns
    -------
    PointStatistics
    """
    lo = _check_threshold(nu_min, "nu_min", -math.inf)
    hi = _check_threshold(nu_max, "nu_max", math.inf)
    if not lo < hi:
        raise InputError(f"nu_min={nu_min!r} must be smaller than nu_max={nu_max!r}")
    moments = hessian_moments(spectra, fwhm, field=field, lmax=lmax, pixwin_nside=pixwin_nside)
    q = 1.0 if flat else (moments.sigma_eps / moments.sigma_kappa) ** 2
    res = _integrals(q, moments.rho, lo, hi)

    sk = moments.sigma_kappa
    prefactor = 4.0 * sk**2 / moments.sigma1**2  # 4π p_∇(0) σκ², the weights being in σκ²
    counts, eigen, abs_eps = {}, {}, {}
    for kind in KINDS:
        j, jk, je = res[kind]
        counts[kind] = prefactor * j
        if j > 0:
            eigen[kind] = (sk * (jk + je) / (2 * j), sk * (jk - je) / (2 * j))
            abs_eps[kind] = sk * je / j
        else:
            eigen[kind] = (math.nan, math.nan)
            abs_eps[kind] = math.nan
    naive_num, naive_den = res["naive"]
    naive = naive_num / naive_den if naive_den > 0 else math.nan
    return PointStatistics(n_saddle=counts["saddle"], n_max=counts["max"], n_min=counts["min"],
                           saddle_fraction_naive=naive, mean_eigenvalues=eigen,
                           mean_abs_eps=abs_eps, moments=moments, nu_min=lo, nu_max=hi,
                           flat=bool(flat))


# -- input checks ----------------------------------------------------------------
def _check_lmax(lmax, available: int) -> int:
    if lmax is None:
        return available
    if isinstance(lmax, bool) or not isinstance(lmax, (int, np.integer)):
        raise InputError(f"lmax must be an integer, got {lmax!r}")
    if not 2 <= int(lmax) <= available:
        raise InputError(f"lmax={lmax} outside 2..{available} of these spectra")
    return int(lmax)


def _check_threshold(value, name: str, default: float) -> float:
    if value is None:
        return default
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number (a threshold on f/sigma0), got {value!r}") from None
    if math.isnan(out):
        raise InputError(f"{name} must not be NaN")
    return out


# -- the one Kac–Rice integrator: integrals over x = κ/σκ in units σκ = 1 --------
def kac_rice_integral(f, kind: str, rho: float, nu_min: float = -math.inf,
                      nu_max: float = math.inf, *, nu_moment: int = 0) -> float:
    """∫ φ(x) f(x) E[ν^k 1(ν_min < ν < ν_max) | x] dx over the x = κ/σκ of one kind of point.

    φ is the standard normal density of x and ν | x ~ N(−ρx, 1 − ρ²) (docs/theory.md#moments); k is
    ``nu_moment`` (0: the threshold probability, 1: the truncated first moment of ν). The range
    is the kind's: x < 0 for maxima, x > 0 for minima, every x for saddles (pass "saddle" for an
    average over all x). Done with :func:`scipy.integrate.quad`, broken where the integrand
    changes fastest: 0 (the max/min boundary), where a threshold cuts (x = −ν/ρ) and at the
    conditional mean x = −ρν of each threshold. Threshold probabilities are differences of
    survival functions in the tail they lie in, so deep thresholds keep their relative accuracy.

    Parameters
    ----------
    f : callable float -> float
        The rest of the integrand, e.g. a |det H| weight from :func:`det_weight`.
    kind : {"saddle", "max", "min"}
    rho : float
        σ1²/(σ0 σκ) in [0, 1].
    nu_min, nu_max : float
        Thresholds on ν (±inf: unbounded).
    nu_moment : {0, 1}

    Returns
    -------
    float
    """
    from scipy import integrate

    lo, hi = nu_min, nu_max
    s = math.sqrt(max(0.0, 1.0 - rho * rho))
    if s < _MIN_CONDITIONAL_SD:  # ν is (to that accuracy) a function of κ: use the step
        s = 0.0
    sqrt2 = math.sqrt(2.0)
    unbounded = lo == -math.inf and hi == math.inf

    def window(x):  # E[ν^k 1(lo < ν < hi) | x]
        m = -rho * x
        if unbounded:
            return 1.0 if nu_moment == 0 else m
        if s == 0.0:  # ρ = 1 (a single multipole): ν = −x exactly
            if not lo < m < hi:
                return 0.0
            return 1.0 if nu_moment == 0 else m
        za, zb = (lo - m) / s, (hi - m) / s
        if za > 0:  # both in the upper tail: difference of survival functions
            p = 0.5 * (math.erfc(za / sqrt2) - math.erfc(zb / sqrt2))
        elif zb < 0:
            p = 0.5 * (math.erfc(-zb / sqrt2) - math.erfc(-za / sqrt2))
        else:
            p = 1.0 - 0.5 * (math.erfc(zb / sqrt2) + math.erfc(-za / sqrt2))
        if nu_moment == 0:
            return p
        pdf_a = _INV_SQRT_2PI * math.exp(-0.5 * za * za) if math.isfinite(za) else 0.0
        pdf_b = _INV_SQRT_2PI * math.exp(-0.5 * zb * zb) if math.isfinite(zb) else 0.0
        return m * p + s * (pdf_a - pdf_b)  # truncated-normal first moment

    points = {0.0}
    for nu in (lo, hi):
        if math.isfinite(nu):
            points.add(-rho * nu)
            if rho > 0:
                points.add(-nu / rho)
    points = sorted(p for p in points if abs(p) < 60.0)
    edges = {"saddle": [-math.inf] + points + [math.inf],
             "max": [-math.inf] + [p for p in points if p < 0] + [0.0],
             "min": [0.0] + [p for p in points if p > 0] + [math.inf]}[kind]

    def integrand(x):
        return _INV_SQRT_2PI * math.exp(-0.5 * x * x) * window(x) * f(x)

    total = 0.0
    for a, b in zip(edges[:-1], edges[1:]):
        val, _ = integrate.quad(integrand, a, b, epsabs=0.0, epsrel=_EPSREL, limit=200)
        total += val
    return total


def det_weight(kind: str, q: float):
    """The |det H| weight of Kac–Rice averaged over |ε|² given x = κ/σκ, in units σκ².

    ``q`` = σε²/σκ² (1 flat). Saddles: (q/4) e^{−x²/q}; extrema: (q/4)(k² − 1 + e^{−k²}),
    k² = x²/q (docs/theory.md#kac-rice-counts); for q = 0 (a dipole) no saddles and x²/4 for extrema.
    Returns a callable float -> float.
    """
    if q > 0:
        if kind == "saddle":
            return lambda x: 0.25 * q * math.exp(-x * x / q)
        return lambda x: 0.25 * q * _h(x * x / q)
    if kind == "saddle":
        return lambda x: 0.0
    return lambda x: 0.25 * x * x


def _integrals(q: float, rho: float, lo: float, hi: float) -> dict:
    """E[w 1(kind) 1(ν)], E[x w ...], E[|ε| w ...] for each kind, and the naive fraction.

    ``q`` = σε²/σκ², ``rho`` = σ1²/(σ0 σκ); weights w = |det H| in units σκ², |ε| in σκ.
    Returns kind -> (J, J_x, J_eps) and "naive" -> (numerator, denominator).
    """
    sqrt_q = math.sqrt(q)
    if q > 0:
        def e_saddle(x):
            return 0.25 * q * sqrt_q * _a(abs(x) / sqrt_q)

        def e_extremum(x):
            return 0.25 * q * sqrt_q * _b(abs(x) / sqrt_q)
    else:  # no power at ℓ >= 2 (a dipole): no saddles, every critical point an extremum
        def e_saddle(x):
            return 0.0

        e_extremum = e_saddle

    def integral(f, kind):
        return kac_rice_integral(f, kind, rho, lo, hi)

    out = {}
    for kind, e in (("saddle", e_saddle), ("max", e_extremum), ("min", e_extremum)):
        w = det_weight(kind, q)
        out[kind] = (integral(w, kind), integral(lambda x, w=w: x * w(x), kind), integral(e, kind))
    # the naive fraction averages over all x, the range of "saddle"
    numerator = integral(lambda x: math.exp(-x * x / q), "saddle") if q > 0 else 0.0
    out["naive"] = (numerator, integral(lambda x: 1.0, "saddle"))
    return out


def _h(k2: float) -> float:
    """k² − (1 − e^{−k²}), accurate for small k² (series) and large."""
    if k2 < 1e-3:
        return k2 * k2 * (0.5 - k2 * (1.0 / 6.0 - k2 / 24.0))
    return k2 + math.expm1(-k2)


def _a(k: float) -> float:
    """A(k) = ∫_k^∞ 2t² (t² − k²) e^{−t²} dt, via erfcx (no cancellation at large k)."""
    return math.exp(-k * k) * (1.5 * k + _SQRT_PI * float(special.erfcx(k)) * (0.75 - 0.5 * k * k))


_B_TERMS = 30


def _b(k: float) -> float:
    """B(k) = ∫_0^k 2t² (k² − t²) e^{−t²} dt, by its power series below k = 1 (cancellation)."""
    if k >= 1.0:
        return _SQRT_PI * (0.5 * k * k - 0.75) + _a(k)
    k2 = k * k
    total, term = 0.0, 4.0 * k2 * k2 * k  # 4 k^{2n+5} (−1)^n / n!
    for n in range(_B_TERMS):
        total += term / ((2 * n + 3) * (2 * n + 5))
        term *= -k2 / (n + 1)
    return total
