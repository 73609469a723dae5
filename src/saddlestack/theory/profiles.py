r"""Mean T, E, B, Q, U, Q_r, U_r profiles (µK) around critical points of T or E, flat or curved.

The profile is the conditional mean of a Gaussian field Z given the constrained field f
(T, E or B) at the point, averaged over the points of one kind with the |det H| weight of
Kac–Rice (:mod:`saddlestack.theory.points`): the bias formalism of Marcos-Caballero et al.
2016 and, for flat-sky saddles, the paper's eqs. (TEBk)–(QrUrprof) with the prefactor
corrected. Derivations and conventions: docs/theory.md#mean-profiles.

* Z̄(r) = A_f cov(Z(r), f(0)) + A_κ cov(Z(r), κ(0)) + A_ε cov(Z(r), ε₁(0)), with
  (A_f, A_κ) = Σ⁻¹ (⟨f⟩, ⟨κ⟩), Σ = [[σ0², −σ1²], [−σ1², σκ²]], A_ε = 2⟨ε₁⟩/σε² and the
  |det H|-weighted means ⟨f⟩ = σ0⟨ν⟩, ⟨κ⟩ = ⟨λ+ + λ−⟩, ⟨ε₁⟩ = ⟨λ+ − λ−⟩ (:class:`ProfileBiases`).
  Un-oriented stacks drop the ε term. Self-consistency (tested): the model's own Hessian at
  r = 0 is the mean Hessian of its points (docs/theory.md#normalisation).
* Patch: x along the λ+ eigenvector, ψ from x towards y; COSMO polarisation;
  Q_r + iU_r = radial_sign · (Q + iU) e^{−2iψ} (:mod:`saddlestack.conventions`);
  a positive E spot is ringed by tangential polarisation (docs/theory.md#conventions).
* Kernels, with w_ℓ = (2ℓ+1)/(4π) C^{Zf}_ℓ b^Z_ℓ b^f_ℓ: flat sky Σ w J_n(kr), k = √(ℓ(ℓ+1));
  sphere Σ w d^ℓ_{m'm}(r) by the d-function recursion (docs/theory.md#kernels; the paper's
  P_ℓ^± forms: docs/theory.md#curved-sky). For many radii (a model stack's sub-bin grid)
  the sums are taken at Chebyshev nodes in r and interpolated: each is band-limited in r, so
  the interpolant is exact to rounding (``_Kernels._chebyshev_size``).
* Where the paper is wrong (prefactor 1.027, not 0.513; the TB sign of its flat Q_r, U_r
  formula): docs/theory.md#where-the-paper-is-wrong.
"""
from __future__ import annotations

import hashlib
import math
import threading
import warnings
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field as dc_field
from typing import Any

import numpy as np
from scipy import special

from ..conventions import CENTRE_EPS, RADIAL_SIGN, check_radial_sign
from ..errors import InputError, check_choice
from ..spectra import Spectra, beam_window
from .points import KINDS, HessianMoments, det_weight, kac_rice_integral, point_counts

__all__ = ["PROFILE_FIELDS", "ProfileBiases", "profile_biases", "saddle_profile",
           "extremum_profile", "ModelStack", "model_stack"]

#: Fields whose mean profile can be computed (T, E, B scalars; Q, U in the patch basis;
#: Q_r, U_r radial Stokes parameters).
PROFILE_FIELDS = ("T", "E", "B", "Q", "U", "Qr", "Ur")
_SCALARS = ("T", "E", "B")
_POLAR = ("Q", "U", "Qr", "Ur")
#: Beam index of each scalar field in ``beam_window``'s (b_T, b_P).
_BEAM = {"T": 0, "E": 1, "B": 1}
#: Spectrum attribute of each (unordered) pair of scalar fields.
_PAIR = {frozenset("T"): "tt", frozenset("E"): "ee", frozenset("B"): "bb",
         frozenset("TE"): "te", frozenset("TB"): "tb", frozenset("EB"): "eb"}

#: Below this Bessel argument J2, J4 come from scipy.special.jv; above, from j0, j1 by the
#: upward recurrence, which is accurate to 2e-15 absolute there.
_JV_SWITCH = 2.0
#: Kernel matrices ((lmax+1) x distinct radii, float64) are cached up to this many bytes in
#: all; a radius set whose matrices would exceed it is done in uncached chunks instead.
_CACHE_BYTES = 256 * 2**20
#: Elements per kernel matrix in one uncached chunk (bounds the working memory, ~32 MB).
_CHUNK_ELEMENTS = 4 * 2**20
#: Interpolate the kernel sums in r (Chebyshev) when there are this many times more radii
#: than interpolation nodes. The last coefficients must be below this fraction of the
#: largest: an under-resolved series leaves them orders of magnitude above it, while the
#: rounding of the node sums (the d-function recursion loses ~ℓ·eps) sits near 1e-12.
_CHEB_GAIN = 4
_CHEB_TAIL = 1e-10
_kernel_cache: OrderedDict = OrderedDict()
_cache_lock = threading.Lock()


@dataclass(frozen=True)
class ProfileBiases:
    """Mean constrained variables and MC2016 biases of one kind of critical point (µK, rad).

    Attributes
    ----------
    kind : str
        "saddle", "max" or "min".
    field : str
        The field whose critical points are selected ("T", "E" or "B").
    mean_nu : float
        ⟨ν⟩ = ⟨f⟩/σ0 over the points (dimensionless).
    mean_kappa : float
        ⟨κ⟩ = ⟨∇²f⟩ = ⟨λ+ + λ−⟩, µK/rad² (negative for maxima).
    mean_eps : float
        ⟨ε₁⟩ = ⟨λ+ − λ−⟩ = ⟨|ε|⟩ in the oriented frame, µK/rad².
    b_nu : float
        MC2016 b_ν, 1/µK (the coefficient A_f of cov(Z, f(0))).
    b_kappa : float
        MC2016 b_κ, rad²/µK (minus the coefficient A_κ of cov(Z, ∇²f(0))).
    b_eps : float
        MC2016 b_ε = ⟨ε₁⟩/σε², rad²/µK (half the coefficient of cov(Z, ε₁(0))).
    sigma_eps : float
        σε used, µK/rad²: σκ in the flat sky, the spherical σε otherwise.
    moments : HessianMoments
        Moments of the constrained field.
    n_points : float
        Expected number of such points over the full sky.
    nu_min, nu_max : float
        Thresholds on ν (±inf when unbounded).
    flat : bool
    """

    kind: str
    field: str
    mean_nu: float
    mean_kappa: float
    mean_eps: float
    b_nu: float
    b_kappa: float
    b_eps: float
    sigma_eps: float
    moments: HessianMoments = dc_field(repr=False)
    n_points: float = math.nan
    nu_min: float = -math.inf
    nu_max: float = math.inf
    flat: bool = True

    @property
    def coefficients(self) -> tuple[float, float, float]:
        """(A_f, A_κ, A_ε): coefficients of cov(Z, f(0)), cov(Z, κ(0)), cov(Z, ε₁(0))."""
        return self.b_nu, -self.b_kappa, 2.0 * self.b_eps

    @property
    def paper_prefactor(self) -> float:
        """A_ε in the paper's units a²/σ = √8/σκ: the corrected 0.513 of its eq. TEBk (1.027
        for flat-sky saddles without thresholds), dimensionless."""
        return 2.0 * self.b_eps * self.moments.flat_unit

    def as_dict(self) -> dict[str, Any]:
        """Every number as a flat dict (moments prefixed ``moments_``)."""
        out = {"kind": self.kind, "field": self.field, "mean_nu": self.mean_nu,
               "mean_kappa": self.mean_kappa, "mean_eps": self.mean_eps, "b_nu": self.b_nu,
               "b_kappa": self.b_kappa, "b_eps": self.b_eps, "sigma_eps": self.sigma_eps,
               "paper_prefactor": self.paper_prefactor, "n_points": self.n_points,
               "nu_min": self.nu_min, "nu_max": self.nu_max, "flat": self.flat}
        out.update({f"moments_{k}": v for k, v in self.moments.as_dict().items()})
        return out


# -- public functions ----------------------------------------------------------
def profile_biases(spectra: Spectra, *, kind: str = "saddle", fwhm: float = 0.0, field: str = "T",
                   lmax: int | None = None, nu_min: float | None = None,
                   nu_max: float | None = None, pixwin_nside: int | None = None,
                   flat: bool = True) -> ProfileBiases:
    """Mean ν, κ (µK/rad²), ε₁ (µK/rad²) of the points of one kind and the MC2016 biases.

    Parameters
    ----------
    spectra, fwhm, field, lmax, nu_min, nu_max, pixwin_nside
        As in :func:`~saddlestack.theory.points.point_counts` (``field``: whose points).
    kind : {"saddle", "max", "min"}
    flat : bool
        Flat-sky statistics (σε = σκ) instead of the exact spherical ones.

    Returns
    -------
    ProfileBiases
    """
    check_choice(kind, KINDS, "kind")
    stats = point_counts(spectra, fwhm, field=field, lmax=lmax, nu_min=nu_min, nu_max=nu_max,
                         pixwin_nside=pixwin_nside, flat=bool(flat))
    mom = stats.moments
    lam_plus, lam_minus = stats.mean_eigenvalues[kind]
    if not (math.isfinite(lam_plus) and math.isfinite(lam_minus)):
        raise InputError(f"no {kind} points of field {field!r} are expected with "
                         f"nu_min={nu_min!r}, nu_max={nu_max!r}: their mean profile is undefined")
    mean_kappa = lam_plus + lam_minus
    mean_eps = lam_plus - lam_minus
    sk, s0 = mom.sigma_kappa, mom.sigma0
    sigma_eps = sk if flat else mom.sigma_eps
    x_bar = mean_kappa / sk
    lo, hi = stats.nu_min, stats.nu_max
    if lo == -math.inf and hi == math.inf:
        # ν | x ~ N(−ρx, 1−ρ²) and the weight ignores ν: ⟨ν⟩ = −ρ⟨x⟩, so b_ν = 0 exactly.
        mean_nu = -mom.rho * x_bar
        c_nu, c_kappa = 0.0, -x_bar
    else:
        q = 1.0 if flat else (mom.sigma_eps / sk) ** 2
        num, den = _nu_integrals(q, mom.rho, lo, hi, kind)
        mean_nu = num / den
        # Standardised (ν, κ_MC = −κ/σκ) have covariance [[1, ρ], [ρ, 1]]; pinv covers ρ = 1,
        # where the two constraints coincide and any split gives the same profile.
        cov = np.array([[1.0, mom.rho], [mom.rho, 1.0]])
        inverse = np.linalg.pinv(cov, rcond=1e-12, hermitian=True)
        c_nu, c_kappa = inverse @ np.array([mean_nu, -x_bar])
    return ProfileBiases(kind=kind, field=field, mean_nu=float(mean_nu),
                         mean_kappa=float(mean_kappa), mean_eps=float(mean_eps),
                         b_nu=float(c_nu) / s0, b_kappa=float(c_kappa) / sk,
                         b_eps=float(mean_eps) / sigma_eps**2, sigma_eps=float(sigma_eps),
                         moments=mom, n_points=float(getattr(stats, f"n_{kind}")),
                         nu_min=lo, nu_max=hi, flat=bool(flat))


def saddle_profile(spectra: Spectra, r, psi=None, *, fwhm: float = 0.0, kind: str = "saddle",
                   flat: bool = True, fields=("T", "Q", "U", "Qr", "Ur"), lmax: int | None = None,
                   nu_min: float | None = None, nu_max: float | None = None,
                   pixwin_nside: int | None = None, point_field: str = "T",
                   radial_sign: int = RADIAL_SIGN, field: str | None = None) -> dict:
    """Mean fields (µK) around oriented critical points (saddles by default) of T or E.

    The patch has the λ+ eigenvector along x (docs/theory.md#conventions).

    Parameters
    ----------
    spectra : Spectra
        C_ℓ in µK²; TB, EB (e.g. from :meth:`Spectra.rotated`) are used.
    r : array_like
        Angular distance from the point, radians (any shape).
    psi : array_like, optional
        Angle from the patch x axis towards y, radians, same shape as ``r``. If None, return
        the azimuthal modes instead of values.
    fwhm : float
        Gaussian beam FWHM in radians (b_T on T, b_P on E, B, Q, U).
    kind : {"saddle", "max", "min"}
        Which critical points (extrema oriented along their Hessian as well).
    flat : bool
        Flat-sky Hankel transforms (True) or exact spherical kernels (False).
    fields : sequence of str
        Among "T", "E", "B", "Q", "U", "Qr", "Ur" (the fields returned).
    lmax : int, optional
        Highest multipole (default: all of ``spectra``).
    nu_min, nu_max : float, optional
        Threshold on ν = f/σ0 of the selected points.
    pixwin_nside : int, optional
        Also apply the HEALPix pixel window of this Nside.
    point_field : {"T", "E", "B"}
        Field whose critical points are selected.
    radial_sign : {+1, −1}
        Sign convention of Qr, Ur (:func:`saddlestack.conventions.radial_stokes`).
    field : str, optional
        Deprecated alias of ``point_field``.

    Returns
    -------
    dict
        With ``psi``: field -> array of r's shape (µK). Without: field -> {m: complex array of
        r's shape}, the modes Z_m (m >= 0) with Z = Z_0 + 2 Re Σ_{m>0} Z_m e^{imψ}: m = 0, 2 for
        T, E, B, Q_r, U_r and m = 0, 2, 4 for Q, U (each mode that can be non-zero; m = 0 modes
        are real-valued).
    """
    point_field = _point_field(point_field, field, "saddle_profile")
    fields = _check_fields(fields)
    radial_sign = check_radial_sign(radial_sign)
    r, psi = _check_angles(r, psi, flat)
    biases = profile_biases(spectra, kind=kind, fwhm=fwhm, field=point_field, lmax=lmax,
                            nu_min=nu_min, nu_max=nu_max, pixwin_nside=pixwin_nside, flat=flat)
    return _profile(spectra, r, psi, biases, fields, fwhm, pixwin_nside, oriented=True,
                    radial_sign=radial_sign)


def extremum_profile(spectra: Spectra, r, psi=None, *, kind: str = "max",
                     nu_min: float | None = None, nu_max: float | None = None,
                     fwhm: float = 0.0, flat: bool = True, fields=("T", "Qr", "Ur"),
                     lmax: int | None = None, pixwin_nside: int | None = None,
                     point_field: str = "T", radial_sign: int = RADIAL_SIGN,
                     field: str | None = None) -> dict:
    """Mean fields (µK) around un-oriented maxima or minima of T or E (hot/cold spots).

    Randomly oriented stacks keep the m = 0 part of :func:`saddle_profile` (the b_ν and b_κ
    terms, Komatsu et al. 2011, MC2016); with TB = 0, U_r = 0.

    Parameters
    ----------
    spectra, fwhm, flat, lmax, pixwin_nside, point_field, radial_sign, field
        As in :func:`saddle_profile`.
    r : array_like
        Angular distance, radians.
    psi : array_like, optional
        Position angle, radians, same shape as ``r``: needed (only) for Q and U, which are
        m = 2 patterns Q + iU = (Q_r + iU_r) e^{2iψ}.
    kind : {"max", "min", "saddle"}
        Maxima (hot spots), minima (cold spots), or saddles stacked without orientation.
    nu_min, nu_max : float, optional
        Threshold on ν = f/σ0 (e.g. ``nu_min=0`` for hot spots above the mean).
    fields : sequence of str
        Among "T", "E", "B", "Qr", "Ur" (and "Q", "U" with ``psi``).

    Returns
    -------
    dict
        field -> real array of r's shape (µK): the m = 0 profile, or the 2-D values if
        ``psi`` is given.
    """
    point_field = _point_field(point_field, field, "extremum_profile")
    fields = _check_fields(fields)
    radial_sign = check_radial_sign(radial_sign)
    if psi is None and any(f in ("Q", "U") for f in fields):
        raise InputError("fields Q and U of an un-oriented stack have no m = 0 part: pass psi, "
                         "or ask for Qr and Ur")
    r, psi = _check_angles(r, psi, flat)
    biases = profile_biases(spectra, kind=kind, fwhm=fwhm, field=point_field, lmax=lmax,
                            nu_min=nu_min, nu_max=nu_max, pixwin_nside=pixwin_nside, flat=flat)
    out = _profile(spectra, r, psi, biases, fields, fwhm, pixwin_nside, oriented=False,
                   radial_sign=radial_sign)
    if psi is None:
        return {name: modes[0].real.copy() for name, modes in out.items()}
    return out


@dataclass(frozen=True, eq=False)
class ModelStack(Mapping):
    """Model stack images (µK) on a patch grid, with the conventions they were made with.

    A read-only mapping field -> (ny, nx) image, so ``model["T"]`` and ``model.items()`` work
    as for a dict; :func:`~saddlestack.theory.compare` checks :attr:`meta` against the
    stack's.

    Attributes
    ----------
    images : dict field -> ndarray (ny, nx)
        µK, indexed ``[iy, ix]``.
    x, y : ndarray (nx,), (ny,)
        Bin centres, radians.
    meta : dict
        kind, orientation ("hessian" or "random": the m = 0 part), point_field, fields,
        fwhm (rad), pixwin_nside (None: no HEALPix pixel window), bin_average (sub-bins per
        side averaged in each bin; 1: bin-centre values), radial_sign, flat, lmax, nu_min,
        nu_max.
    """

    images: dict
    x: np.ndarray
    y: np.ndarray
    meta: dict[str, Any] = dc_field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.images[name]

    def __iter__(self):
        return iter(self.images)

    def __len__(self) -> int:
        return len(self.images)

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of the model images."""
        return tuple(self.images)


def model_stack(spectra: Spectra, x, y, *, kind: str = "saddle", oriented: bool | None = None,
                fields=("T", "Q", "U", "Qr", "Ur"), fwhm: float = 0.0, flat: bool = True,
                lmax: int | None = None, nu_min: float | None = None, nu_max: float | None = None,
                pixwin_nside: int | None = None, point_field: str = "T", bin_average: int = 1,
                radial_sign: int = RADIAL_SIGN, field: str | None = None) -> ModelStack:
    """Model stack images (µK) on a patch grid, for comparison with data stacks.

    The pixel sampler of :func:`saddlestack.stack` averages each field over the map pixels
    in a bin, so its stacks are bin averages: compare them with ``bin_average`` > 1 (the
    model averaged over bin_average² sub-bin centres; how many sub-bins a grid needs is
    measured by ``benchmarks/check_normalisation.py``, see docs/theory.md#bin-averages).

    Parameters
    ----------
    spectra : Spectra
        C_ℓ in µK².
    x, y : array_like, 1-D
        Pixel-centre coordinates of the stack, radians: x along axis 1 (nx), y along axis 0
        (ny), azimuthal-equidistant (r = hypot(x, y) is the angular distance).
    kind : {"saddle", "max", "min"}
    oriented : bool, optional
        Oriented stack (λ+ along x) or randomly oriented; default: oriented for saddles,
        un-oriented for extrema.
    fields : sequence of str
        Among "T", "E", "B", "Q", "U", "Qr", "Ur" (the images returned).
    fwhm, flat, lmax, nu_min, nu_max, pixwin_nside, point_field, radial_sign, field
        As in :func:`saddle_profile`.
    bin_average : int
        Average over bin_average² sub-bin centres of each bin (uniform x, y needed).

    Returns
    -------
    ModelStack
        field -> (ny, nx) array, µK, and the conventions in ``meta``. At r = 0,
        Q_r = U_r = 0 (their azimuthal average), as in the stacker.
    """
    point_field = _point_field(point_field, field, "model_stack")
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    for name, arr in (("x", x), ("y", y)):
        if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
            raise InputError(f"{name} must be a non-empty 1-D array of finite angles (radians)")
    if isinstance(bin_average, bool) or int(bin_average) != bin_average or bin_average < 1:
        raise InputError(f"bin_average must be a positive integer, got {bin_average!r}")
    if oriented is None:
        oriented = kind == "saddle"
    fields = _check_fields(fields)
    radial_sign = check_radial_sign(radial_sign)
    b = int(bin_average)
    if b > 1:
        fine = []
        for name, arr in (("x", x), ("y", y)):
            step = np.diff(arr)
            if arr.size < 2 or not np.allclose(step, step[0], rtol=1e-9, atol=0):
                raise InputError(f"bin_average needs uniform bin centres; {name} is not uniform")
            sub = ((np.arange(b) + 0.5) / b - 0.5) * step[0]
            fine.append((arr[:, None] + sub[None, :]).ravel())
    else:
        fine = [x, y]
    gx, gy = np.meshgrid(*fine)
    r, psi = _check_angles(np.hypot(gx, gy), np.arctan2(gy, gx), flat)
    biases = profile_biases(spectra, kind=kind, fwhm=fwhm, field=point_field, lmax=lmax,
                            nu_min=nu_min, nu_max=nu_max, pixwin_nside=pixwin_nside, flat=flat)
    out = _profile(spectra, r, psi, biases, fields, fwhm, pixwin_nside, oriented=bool(oriented),
                   radial_sign=radial_sign)
    centre = r < CENTRE_EPS
    if centre.any():
        for name in ("Qr", "Ur"):
            if name in out:
                out[name][centre] = 0.0
    if b > 1:
        out = {f: v.reshape(y.size, b, x.size, b).mean(axis=(1, 3)) for f, v in out.items()}
    meta = {"kind": kind, "orientation": "hessian" if oriented else "random",
            "point_field": point_field, "fields": list(fields), "fwhm": float(fwhm),
            "pixwin_nside": None if pixwin_nside is None else int(pixwin_nside),
            "bin_average": b, "radial_sign": radial_sign, "flat": bool(flat),
            "lmax": biases.moments.lmax, "nu_min": biases.nu_min, "nu_max": biases.nu_max}
    return ModelStack(images=out, x=x, y=y, meta=meta)


def _point_field(point_field: str, field: str | None, caller: str) -> str:
    """``point_field``, or the deprecated ``field=`` alias (DeprecationWarning)."""
    if field is None:
        return point_field
    warnings.warn(f"{caller}(field=...) is deprecated: the field whose critical points are "
                  "selected is now point_field=", DeprecationWarning, stacklevel=3)
    if point_field != "T" and point_field != field:
        raise InputError(f"point_field={point_field!r} and its deprecated alias field={field!r} disagree")
    return field


# -- assembly ------------------------------------------------------------------
def _check_fields(fields) -> tuple:
    names = (fields,) if isinstance(fields, str) else tuple(fields)
    if not names:
        raise InputError("fields must name at least one of " + ", ".join(PROFILE_FIELDS))
    return tuple(check_choice(name, PROFILE_FIELDS, "field in fields") for name in names)


def _check_angles(r, psi, flat: bool):
    r = np.asarray(r, dtype=np.float64)
    if r.size == 0 or not np.all(np.isfinite(r)) or np.any(r < 0):
        raise InputError("r must be a non-empty array of finite, non-negative angles (radians)")
    if not flat and np.any(r > math.pi):
        raise InputError("r must be <= pi (radians) on the sphere")
    if psi is not None:
        psi = np.asarray(psi, dtype=np.float64)
        if psi.shape != r.shape:
            raise InputError(f"psi must have the shape of r {r.shape}, got {psi.shape}")
        if not np.all(np.isfinite(psi)):
            raise InputError("psi must hold finite angles (radians)")
    return r, psi


def _profile(spectra, r, psi, biases: ProfileBiases, fields, fwhm, pixwin_nside,
             oriented: bool, radial_sign: int) -> dict:
    """Modes (psi None) or values of each field, from checked inputs; ``biases`` fixes lmax,
    the constrained field and flat/curved. The kernels give P_r = (Q + iU) e^{−2iψ}, and
    Q_r + iU_r = radial_sign · P_r (:func:`~saddlestack.conventions.radial_stokes`)."""
    flat = biases.flat
    lmax = biases.moments.lmax
    f = biases.field
    a_f, a_k, a_e = biases.coefficients
    if not oriented:
        a_e = 0.0
    radii, inverse = np.unique(r.ravel(), return_inverse=True)

    ell = np.arange(lmax + 1, dtype=np.float64)
    big_l = ell * (ell + 1)
    m_eps = big_l if flat else np.sqrt(np.maximum(big_l * (big_l - 2), 0.0))
    norm = (2 * ell + 1) / (4 * np.pi)
    beams = beam_window(fwhm, lmax, pixwin_nside=pixwin_nside)
    b_f = beams[_BEAM[f]]
    radial = norm * (a_f - a_k * big_l)  # the (f, κ) part, per unit cross-spectrum

    def cross(z):  # beamed cross-spectrum C^{Zf}_ℓ b^Z b^f
        name = _PAIR[frozenset((z, f))]
        return getattr(spectra, name)[: lmax + 1] * beams[_BEAM[z]] * b_f

    # Kernel requests: (kernel, weights) -> Σ_ℓ weights_ℓ K_ℓ(r), all done in one pass.
    requests = {}
    scalars = [z for z in _SCALARS if z in fields]
    for z in scalars:
        c = cross(z)
        requests[z, 0] = ("s0", radial * c)
        if a_e:
            requests[z, 2] = ("s2", 0.5 * a_e * norm * m_eps * c)
    polar = any(name in fields for name in _POLAR)
    if polar:
        c = cross("E") + 1j * cross("B")
        requests["P", 0] = ("p0", -radial * c)
        if a_e:
            w_e = -0.5 * a_e * norm * m_eps * c
            requests["P", -2] = ("pm", w_e)
            requests["P", 2] = ("pp", w_e)
    sums = _Kernels(radii, lmax, flat).apply(requests)

    def mode(key, dtype=float):
        value = sums.get(key)
        if value is None:
            return np.zeros(r.shape, dtype=dtype)
        return value[inverse].reshape(r.shape)

    scalar_modes = {z: (mode((z, 0)), mode((z, 2))) for z in scalars}
    # p_{−2}, p_0, p_{+2} of Q_r + iU_r = Σ_n p_n e^{inψ}
    pol_modes = tuple(mode(("P", n), complex) for n in (-2, 0, 2)) if polar else None

    out, patch = {}, None
    for name in fields:
        if name in _SCALARS:
            z0, z2 = scalar_modes[name]
            if psi is None:
                out[name] = {0: z0.astype(complex), 2: z2.astype(complex)}
            else:
                out[name] = z0 + 2.0 * z2 * np.cos(2 * psi)
            continue
        pm2, p0, pp2 = pol_modes
        if psi is None:
            # Q_r = Re P_r, U_r = Im P_r: Z_m = (p_m ± conj p_{−m})/2 (/i); Q + iU = P_r e^{2iψ}
            # has modes p_{n−2} at n = 0, 2, 4.
            # Q_r + iU_r = radial_sign · P_r (radial_stokes is linear in its sign)
            if name == "Qr":
                out[name] = {0: radial_sign * p0.real.astype(complex),
                             2: radial_sign * 0.5 * (pp2 + np.conj(pm2))}
            elif name == "Ur":
                out[name] = {0: radial_sign * p0.imag.astype(complex),
                             2: radial_sign * (pp2 - np.conj(pm2)) / 2j}
            elif name == "Q":
                out[name] = {0: pm2.real.astype(complex), 2: 0.5 * p0, 4: 0.5 * pp2}
            else:
                out[name] = {0: pm2.imag.astype(complex), 2: p0 / 2j, 4: pp2 / 2j}
            continue
        if patch is None:
            rot = np.exp(2j * psi)
            pr = p0 + pm2 * np.conj(rot) + pp2 * rot  # P_r = (Q + iU) e^{−2iψ}
            # Q_r + iU_r = radial_sign · P_r, the definition of conventions.radial_stokes
            # (tested against it); taken from P_r, not from Q, U, so that exact zeros stay zero
            patch = {"Qr": radial_sign * pr.real, "Ur": radial_sign * pr.imag,
                     "Q": (pr * rot).real, "U": (pr * rot).imag}
        out[name] = np.ascontiguousarray(patch[name])
    return out


# -- kernels -------------------------------------------------------------------
class _Kernels:
    """Radial kernel matrices (lmax+1, n_radii) for one radius grid, cached by content.

    Kernels: s0 (scalar m = 0: J0 or d00), s2 (scalar ε: J2 or d20), p0 (spin-2 m = 0: J2 or
    d20), pm (spin-2 e^{−2iψ}: J0 or d22), pp (spin-2 e^{+2iψ}: J4 or d2,−2).
    """

    _FLAT = {"s0": 0, "s2": 2, "p0": 2, "pm": 0, "pp": 4}
    _CURVED = {"s0": (0, 0), "s2": (2, 0), "p0": (2, 0), "pm": (2, 2), "pp": (2, -2)}

    def __init__(self, radii: np.ndarray, lmax: int, flat: bool):
        self.radii, self.lmax, self.flat = radii, lmax, flat
        self._key = (bool(flat), int(lmax), radii.size,
                     hashlib.sha1(np.ascontiguousarray(radii).tobytes()).hexdigest())

    def _spec(self, name):
        return self._FLAT[name] if self.flat else self._CURVED[name]

    def _build(self, specs, radii) -> dict:
        """spec -> matrix over ``radii`` for every spec asked (flat: all three orders at once)."""
        if self.flat:
            k = np.sqrt(np.arange(self.lmax + 1) * np.arange(1.0, self.lmax + 2))
            return dict(zip((0, 2, 4), _bessel(k, radii)))
        return {spec: _wigner_d(self.lmax, spec[0], spec[1], radii) for spec in specs}

    def apply(self, requests: dict) -> dict:
        """key -> Σ_ℓ w_ℓ K_ℓ(r) (n_radii,) for requests key -> (kernel name, weights w).

        Many radii (a model stack's sub-bin grid): the sums are done at the nodes of a
        Chebyshev interpolant in r and the interpolant is evaluated at the radii; its error is
        at the rounding level (:meth:`_chebyshev`). Few radii: the sums are done at each radius.
        """
        n = self._chebyshev_size()
        if n:
            out = self._chebyshev(requests, n)
            if out is not None:
                return out
        return self._direct(requests)

    def _chebyshev_size(self) -> int:
        """Nodes of the Chebyshev interpolant on [0, max r], or 0 where direct sums are cheaper.

        Each kernel sum is a band-limited function of r: K_ℓ(r) oscillates at most like
        e^{ikr} with k = √(ℓ(ℓ+1)) (flat) or ℓ + ½ (sphere, d^ℓ_{m'm} is a trigonometric
        polynomial of degree ℓ). On [0, R] mapped to [−1, 1] that is e^{iat} with a = k R/2,
        whose Chebyshev coefficients are J_j(a): below 1e-17 of the first from
        j > a + 12 a^{1/3} + 32 on.
        """
        r_max = float(self.radii.max())
        if not r_max > 0:
            return 0
        k_max = math.sqrt(self.lmax * (self.lmax + 1.0)) if self.flat else self.lmax + 0.5
        a = 0.5 * k_max * r_max
        n = int(math.ceil(a + 12.0 * a ** (1.0 / 3.0) + 32.0))
        return n if _CHEB_GAIN * n <= self.radii.size else 0

    def _chebyshev(self, requests: dict, n: int) -> dict | None:
        """The sums by a degree n−1 Chebyshev interpolant through n first-kind nodes (the node
        kernels are cached); None if a series' last coefficients are not at rounding level."""
        from scipy.fft import dct

        r_max = float(self.radii.max())
        nodes = 0.5 * r_max * (1.0 + np.cos(np.pi * (np.arange(n) + 0.5) / n))
        at_nodes = _Kernels(nodes, self.lmax, self.flat)._direct(requests)
        t = np.clip(self.radii * (2.0 / r_max) - 1.0, -1.0, 1.0)
        out = {}
        for key, values in at_nodes.items():
            parts = [values.real, values.imag] if np.iscomplexobj(values) else [values]
            evaluated = []
            for part in parts:
                coef = dct(part, type=2) / n
                coef[0] *= 0.5
                scale = np.abs(coef).max()
                if np.abs(coef[-4:]).max() > _CHEB_TAIL * scale:
                    return None
                evaluated.append(np.polynomial.chebyshev.chebval(t, coef) if scale > 0
                                 else np.zeros(t.size))
            out[key] = evaluated[0] if len(evaluated) == 1 else evaluated[0] + 1j * evaluated[1]
        return out

    def _direct(self, requests: dict) -> dict:
        """The sums at each radius: cached kernel matrices, or uncached chunks if too large."""
        specs = sorted({self._spec(name) for name, _ in requests.values()}, key=str)
        n_build = 3 if self.flat else len(specs)
        size = (self.lmax + 1) * self.radii.size
        if n_build * size * 8 <= _CACHE_BYTES:
            mats = self._cached(specs)
            return {key: _matvec(w, mats[self._spec(name)]) for key, (name, w) in requests.items()}
        out = {key: np.empty(self.radii.size, dtype=np.result_type(w, float))
               for key, (_, w) in requests.items()}
        step = max(1, _CHUNK_ELEMENTS // (self.lmax + 1))
        for start in range(0, self.radii.size, step):
            sl = slice(start, start + step)
            mats = self._build(specs, self.radii[sl])
            for key, (name, w) in requests.items():
                out[key][sl] = _matvec(w, mats[self._spec(name)])
        return out

    def _cached(self, specs) -> dict:
        with _cache_lock:
            mats = {spec: _kernel_cache.get(self._key + (spec,)) for spec in specs}
            for spec in specs:
                if mats[spec] is not None:
                    _kernel_cache.move_to_end(self._key + (spec,))
        missing = [spec for spec in specs if mats[spec] is None]
        if missing:
            built = self._build(missing, self.radii)
            with _cache_lock:
                for spec, mat in built.items():
                    _kernel_cache[self._key + (spec,)] = mat
                    _kernel_cache.move_to_end(self._key + (spec,))
                total = sum(m.nbytes for m in _kernel_cache.values())
                while total > _CACHE_BYTES and len(_kernel_cache) > len(built):
                    _, old = _kernel_cache.popitem(last=False)
                    total -= old.nbytes
            mats.update({spec: built[spec] for spec in missing})
        return mats


def _matvec(weights: np.ndarray, mat: np.ndarray) -> np.ndarray:
    if np.iscomplexobj(weights):
        return weights.real @ mat + 1j * (weights.imag @ mat)
    return weights @ mat


def _bessel(k: np.ndarray, radii: np.ndarray):
    """(J0, J2, J4)(k r), each a (k.size, radii.size) matrix.

    Upward recurrence from j0, j1 where k r >= ``_JV_SWITCH``, scipy's jv below (where the
    recurrence loses relative accuracy); benchmarks/bench_profiles.py times the kernels.
    """
    z = np.multiply.outer(k, radii)
    small = z < _JV_SWITCH
    j0 = special.j0(z)
    j1 = special.j1(z)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / z
        j2 = j1 * inv
        j2 *= 2.0
        j2 -= j0
        j4 = j2 * inv  # J3 = 4 J2/z − J1, J4 = 6 J3/z − J2
        j4 *= 4.0
        j4 -= j1
        j4 *= inv
        j4 *= 6.0
        j4 -= j2
    zs = z[small]
    j2[small] = special.jv(2, zs)
    j4[small] = special.jv(4, zs)
    return j0, j2, j4


def _wigner_d(lmax: int, mp: int, m: int, theta: np.ndarray) -> np.ndarray:
    """Wigner d^ℓ_{m'm}(θ) for ℓ = 0..lmax as a (lmax+1, θ.size) matrix (zero for ℓ < max|m|).

    Standard (Condon–Shortley) phases, d^ℓ_{00} = P_ℓ, d^ℓ_{20} = √((ℓ−2)!/(ℓ+2)!) P_ℓ², by the
    three-term recursion in ℓ started at ℓ0 = max(|m|, |m'|), stable upwards for all θ.
    """
    x = np.cos(theta)
    out = np.zeros((lmax + 1, theta.size))
    if (mp, m) == (0, 0):
        out[0] = 1.0
        if lmax >= 1:
            out[1] = x
        for ell in range(1, lmax):
            out[ell + 1] = ((2 * ell + 1) * x * out[ell] - ell * out[ell - 1]) / (ell + 1)
        return out
    half_c, half_s = np.cos(theta / 2), np.sin(theta / 2)
    start = {(2, 0): math.sqrt(3.0 / 8.0) * np.sin(theta) ** 2, (2, 2): half_c**4,
             (2, -2): half_s**4}[(mp, m)]
    l0 = max(abs(m), abs(mp))
    if lmax < l0:
        return out
    out[l0] = start
    for ell in range(l0, lmax):
        a = (2 * ell + 1) / (ell * math.sqrt(((ell + 1) ** 2 - m * m) * ((ell + 1) ** 2 - mp * mp)))
        b = (ell + 1) * math.sqrt((ell * ell - m * m) * (ell * ell - mp * mp)) / (
            ell * math.sqrt(((ell + 1) ** 2 - m * m) * ((ell + 1) ** 2 - mp * mp)))
        out[ell + 1] = a * (ell * (ell + 1) * x - m * mp) * out[ell] - b * out[ell - 1]
    return out


# -- ⟨ν⟩ by quadrature -------------------------------------------------------------
def _nu_integrals(q: float, rho: float, lo: float, hi: float, kind: str) -> tuple[float, float]:
    """(E[ν w 1(kind) 1(ν)], E[w 1(kind) 1(ν)]) in units σκ² for w = |det H| (points' weights).

    ``q`` = σε²/σκ², ``rho`` = σ1²/(σ0 σκ), thresholds lo < ν < hi; both by
    :func:`~saddlestack.theory.points.kac_rice_integral`, the counts' own quadrature.
    """
    weight = det_weight(kind, q)
    den = kac_rice_integral(weight, kind, rho, lo, hi)
    if not den > 0:
        raise InputError(f"no {kind} points expected with {lo} < nu < {hi}")
    return kac_rice_integral(weight, kind, rho, lo, hi, nu_moment=1), den
