"""Angular power spectra in µK²: the :class:`Spectra` container and CAMB runs (the only CAMB importer).

Fiducial cosmology: flat ΛCDM close to Planck 2018 (TT,TE,EE+lowE+lensing) but with
**no massive neutrinos** (N_eff = 3.046 massless), because CAMB's vector modes are not
implemented with massive neutrinos (paper section 2). Amplitudes of the three modes:

* ``scalar``: adiabatic scalar perturbations, A_s = 2.100e-9, n_s = 0.9649 at k = 0.05/Mpc,
  lensed by default.
* ``vector``: CAMB's regular vector (neutrino-vorticity) mode, with the primordial
  vector spectrum set to the scalar one, P(k) = A_s (k / 0.05 Mpc⁻¹)^(n_s − 1) (CAMB's
  convention: ``GetInitPowerArrayVec`` returns ``ScalarPower``), so that
  C_ℓ^TT = (π/8) ℓ(ℓ+1) ∫ dln k P(k) Δ_ℓ^T(k)² and C_ℓ^{EE,BB} the same with (ℓ+2)(ℓ−1)
  (``CalcVecCls`` in CAMB's ``cmbmain.f90``; Δ from ``get_cmb_transfer_data("vector")``).
  Unlensed: lensing is only defined for scalars.
* ``tensor``: tensor modes only, with A_t = r A_s, n_t = 0 by default, r = 0.1 unless told.
  Unlensed.

Results are cached on disk (keyed by every input and the CAMB version); see
:func:`cache_dir`.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import _healpix as hpx
from ._atomic import atomic_path
from .errors import InputError, check_choice, check_fwhm

__all__ = ["Spectra", "camb_spectra", "FIDUCIAL_PARAMS", "MODES", "cache_dir"]

log = logging.getLogger(__name__)

MODES = ("scalar", "vector", "tensor")
FIELDS = ("tt", "ee", "bb", "te", "tb", "eb")

#: Fiducial cosmology (Planck 2018 TT,TE,EE+lowE+lensing best fit, massless neutrinos).
FIDUCIAL_PARAMS: dict[str, float] = {
    "H0": 67.36,
    "ombh2": 0.02237,
    "omch2": 0.1200,
    "tau": 0.0544,
    "As": 2.100e-9,
    "ns": 0.9649,
    "nnu": 3.046,
    "TCMB": 2.7255,
}
DEFAULT_R = 0.1
_CACHE_FORMAT = 3  # 2: CAMB noise clipped (_clip_camb_noise); 3: CAMB on CAMB_THREADS threads


@dataclass(frozen=True, eq=False)
class Spectra:
    """CMB angular power spectra C_ℓ in µK² (not D_ℓ), ℓ = 0..lmax.

    Attributes
    ----------
    ell : ndarray of int, shape (lmax+1,)
    tt, ee, bb, te, tb, eb : ndarray, shape (lmax+1,)
        C_ℓ in µK². ``tb`` and ``eb`` vanish unless the spectra were rotated.
    mode : str
        "scalar", "vector", "tensor" (or a combination such as "scalar+tensor").
    lensed : bool
    params : dict
        The cosmology and amplitudes used, plus any post-processing (``alpha``, ``fwhm``).
    """

    ell: np.ndarray
    tt: np.ndarray
    ee: np.ndarray
    bb: np.ndarray
    te: np.ndarray
    tb: np.ndarray = None
    eb: np.ndarray = None
    mode: str = "scalar"
    lensed: bool = False
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        ell = np.asarray(self.ell)
        n = ell.size
        if ell.ndim != 1 or n < 3 or not np.array_equal(ell, np.arange(n)):
            raise InputError("Spectra.ell must be 0, 1, ..., lmax with lmax >= 2")
        object.__setattr__(self, "ell", np.arange(n))
        for name in FIELDS:
            value = getattr(self, name)
            arr = np.zeros(n) if value is None else np.asarray(value, dtype=np.float64)
            if arr.shape != (n,):
                raise InputError(f"Spectra.{name} must have shape ({n},), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"Spectra.{name} holds NaN or infinite values")
            object.__setattr__(self, name, arr)
        for name in ("tt", "ee", "bb"):
            if np.any(getattr(self, name) < 0):
                raise InputError(f"Spectra.{name} must be non-negative (it is an auto-spectrum)")
        object.__setattr__(self, "params", dict(self.params))

    @property
    def lmax(self) -> int:
        return self.ell.size - 1

    def as_array(self) -> np.ndarray:
        """(6, lmax+1) array in healpy's ``new=True`` order: TT, EE, BB, TE, EB, TB."""
        return np.array([self.tt, self.ee, self.bb, self.te, self.eb, self.tb])

    def truncated(self, lmax: int) -> "Spectra":
        """The same spectra cut at ``lmax``."""
        if not 2 <= lmax <= self.lmax:
            raise InputError(f"lmax={lmax} outside 2..{self.lmax} of these spectra")
        kw = {name: getattr(self, name)[: lmax + 1] for name in FIELDS}
        return replace(self, ell=np.arange(lmax + 1), **kw)

    def rotated(self, alpha: float) -> "Spectra":
        """Spectra after a uniform birefringence rotation by ``alpha`` (radians).

        Polarisation rotates as Q + iU → (Q + iU) e^{2iα}, i.e. E + iB → (E + iB) e^{2iα}
        in harmonic space, so that for initially parity-even spectra (paper eq. biref_spec)
        TE' = TE cos 2α, TB' = TE sin 2α, EE' = EE cos² 2α + BB sin² 2α,
        BB' = EE sin² 2α + BB cos² 2α, EB' = ½ (EE − BB) sin 4α.
        Existing TB/EB are rotated consistently, so rotations compose.
        """
        alpha = float(alpha)
        if not math.isfinite(alpha) or abs(alpha) > math.pi:
            raise InputError(f"alpha must be a finite angle in radians (|alpha| <= pi), got {alpha!r}")
        c, s = math.cos(2 * alpha), math.sin(2 * alpha)
        te = self.te * c - self.tb * s
        tb = self.te * s + self.tb * c
        ee = self.ee * c * c + self.bb * s * s - 2 * self.eb * c * s
        bb = self.ee * s * s + self.bb * c * c + 2 * self.eb * c * s
        eb = (self.ee - self.bb) * c * s + self.eb * (c * c - s * s)
        params = dict(self.params, alpha=self.params.get("alpha", 0.0) + alpha)
        return replace(self, tt=self.tt, te=te, tb=tb, ee=np.maximum(ee, 0), bb=np.maximum(bb, 0),
                       eb=eb, params=params)

    def with_beam(self, fwhm: float, *, pixwin_nside: int | None = None) -> "Spectra":
        """Spectra of maps smoothed by a Gaussian beam of ``fwhm`` (radians), and optionally
        the HEALPix pixel window of ``pixwin_nside``: C^XY_ℓ → C^XY_ℓ b^X_ℓ b^Y_ℓ."""
        bt, bp = beam_window(fwhm, self.lmax, pixwin_nside=pixwin_nside)
        # Gaussian beams combine in quadrature: record the total.
        params = dict(self.params, fwhm=math.hypot(self.params.get("fwhm", 0.0), fwhm))
        if pixwin_nside is not None:
            params["pixwin_nside"] = int(pixwin_nside)
        return replace(self, tt=self.tt * bt * bt, te=self.te * bt * bp, tb=self.tb * bt * bp,
                       ee=self.ee * bp * bp, bb=self.bb * bp * bp, eb=self.eb * bp * bp, params=params)

    def __add__(self, other: "Spectra") -> "Spectra":
        """Sum of independent components (e.g. scalar + tensor), on the common ℓ range."""
        if not isinstance(other, Spectra):
            return NotImplemented
        lmax = min(self.lmax, other.lmax)
        a, b = self.truncated(lmax), other.truncated(lmax)
        kw = {name: getattr(a, name) + getattr(b, name) for name in FIELDS}
        return Spectra(ell=np.arange(lmax + 1), mode=f"{a.mode}+{b.mode}", lensed=a.lensed and b.lensed,
                       params={"components": [a.params, b.params]}, **kw)

    # -- persistence ----------------------------------------------------------
    def save(self, path) -> None:
        """Write to a ``.npz`` file (atomically), with a checksum verified on load."""
        arrays = {name: getattr(self, name) for name in FIELDS}
        meta = json.dumps({"mode": self.mode, "lensed": self.lensed, "params": self.params,
                           "format": _CACHE_FORMAT}, sort_keys=True, default=float)
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, meta=np.array(meta), checksum=np.array(_checksum(arrays, meta)), **arrays)

    @classmethod
    def load(cls, path) -> "Spectra":
        """Read spectra written by :meth:`save`; raise :class:`InputError` if the file is corrupt."""
        try:
            # Open the file ourselves: np.load leaks its handle when the zip is corrupt.
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
                arrays = {name: np.array(data[name]) for name in FIELDS}
                meta = str(data["meta"])
                checksum = str(data["checksum"])
        except FileNotFoundError:
            raise InputError(f"spectra file {path} does not exist") from None
        except Exception as exc:  # zipfile, EOF, missing keys: all mean a bad file
            raise InputError(f"spectra file {path} is unreadable or corrupt: {exc}") from None
        if _checksum(arrays, meta) != checksum:
            raise InputError(f"spectra file {path} fails its checksum (corrupt)")
        info = json.loads(meta)
        return cls(ell=np.arange(arrays["tt"].size), mode=info["mode"], lensed=info["lensed"],
                   params=info["params"], **arrays)


def _checksum(arrays: dict[str, np.ndarray], meta: str) -> str:
    h = hashlib.sha256(meta.encode())
    for name in FIELDS:
        h.update(np.ascontiguousarray(arrays[name], dtype=np.float64).tobytes())
    return h.hexdigest()


def beam_window(fwhm: float, lmax: int, *, pixwin_nside: int | None = None):
    """Temperature and polarisation window functions b_ℓ of a Gaussian beam (and pixel window).

    Returns ``(b_T, b_P)``, each of shape (lmax+1,).
    """
    fwhm = check_fwhm(fwhm)
    beams = hpx.gauss_beam(fwhm, lmax=lmax, pol=True)
    bt, bp = beams[:, 0].copy(), beams[:, 1].copy()
    if pixwin_nside is not None:
        pwt, pwp = pixel_window(int(pixwin_nside), lmax)
        bt *= pwt
        bp *= pwp
    return bt, bp


#: Highest multipole :func:`camb_spectra` computes (and so the highest band limit of a sky).
MAX_LMAX = 6000

#: Default band limit of a sky: the first ℓ where the beam keeps less than this fraction of its
#: power (b_ℓ² < 1e-6). The Hessian weights C_ℓ by ℓ⁴, so the floor sits well below where the
#: derivatives stop feeling the beam cut; for a 10′ beam it gives ℓ = 3009 (the paper's 3000).
BEAM_POWER_FLOOR = 1e-6


def default_lmax(fwhm: float, nside: int, *, floor: float = BEAM_POWER_FLOOR) -> tuple[int, str]:
    """Band limit for a sky with Gaussian beam ``fwhm`` (radians) on an ``nside`` grid.

    The smallest ℓ at which b_ℓ² (``healpy.gauss_beam``) falls below ``floor``, bounded by
    the pixel: 3·nside − 1. Returns ``(lmax, reason)``, the reason in words for summaries.
    """
    fwhm = check_fwhm(fwhm)
    cap = min(3 * int(nside) - 1, MAX_LMAX)
    if not 0 < floor < 1:
        raise InputError(f"floor must be in (0, 1), got {floor!r}")
    b2 = hpx.gauss_beam(fwhm, lmax=cap) ** 2 if fwhm > 0 else np.ones(cap + 1)
    below = np.flatnonzero(b2 < floor)
    arcmin = math.degrees(fwhm) * 60
    if below.size == 0:
        limit = f"3·nside − 1 = {cap} (the pixel)" if cap == 3 * int(nside) - 1 else \
            f"{cap}, the highest ℓ of the CAMB spectra"
        return cap, f"{limit}: the {arcmin:.3g}′ beam keeps b_ℓ² = {b2[cap]:.2g} ≥ {floor:g} there"
    lmax = int(below[0])
    return lmax, f"first ℓ where the {arcmin:.3g}′ beam's b_ℓ² < {floor:g} (3·nside − 1 = {cap})"


def pixel_window(nside: int, lmax: int):
    """HEALPix pixel window (temperature, polarisation) of ``nside`` up to ``lmax``.

    healpy no longer ships these tables and downloads them on first use; offline, point
    ``$SADDLESTACK_PIXWIN_DIR`` at a directory holding ``pixel_window_nXXXX.fits``.
    """
    import healpy as hp

    datapath = os.environ.get("SADDLESTACK_PIXWIN_DIR")
    try:
        pwt, pwp = hp.pixwin(nside, pol=True, lmax=lmax, datapath=datapath)
    except (OSError, ValueError) as exc:  # URLError is an OSError
        raise InputError(
            f"the HEALPix pixel window for nside={nside} is unavailable ({exc.__class__.__name__}); "
            "healpy downloads it from the network. Set SADDLESTACK_PIXWIN_DIR to a directory with "
            f"pixel_window_n{nside:04d}.fits (healpy-data), or use pixwin=False."
        ) from None
    return np.asarray(pwt, float), np.asarray(pwp, float)


# -- CAMB ---------------------------------------------------------------------
def cache_dir() -> Path:
    """Directory of the spectra cache: ``$SADDLESTACK_CACHE`` or ``~/.cache/saddlestack``."""
    env = os.environ.get("SADDLESTACK_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "saddlestack"


def camb_spectra(mode: str = "scalar", *, lmax: int = 3000, lensed: bool = True,
                 params: dict | None = None, r: float = DEFAULT_R, cache: bool = True,
                 cache_path=None) -> Spectra:
    """CMB spectra in µK² (C_ℓ, ℓ = 0..lmax) from CAMB for one perturbation mode.

    Parameters
    ----------
    mode : {"scalar", "vector", "tensor"}
        Which perturbations source the anisotropies (see the module docstring for amplitudes).
    lmax : int
        Highest multipole returned (2 <= lmax <= 6000).
    lensed : bool
        Lens the scalar spectra (ignored, and recorded as False, for vector and tensor modes).
    params : dict, optional
        Overrides of :data:`FIDUCIAL_PARAMS` (H0, ombh2, omch2, tau, As, ns, nnu, TCMB).
        Massive neutrinos are not supported (``mnu`` must be 0).
    r : float
        Tensor-to-scalar ratio for ``mode="tensor"``.
    cache : bool
        Use the on-disk cache. A corrupt entry is recomputed, never trusted.
    cache_path : path, optional
        Cache directory (default :func:`cache_dir`).
    """
    check_choice(mode, MODES, "mode")
    lmax_int = int(lmax) if isinstance(lmax, (int, np.integer)) else None
    if lmax_int is None or not 2 <= lmax_int <= MAX_LMAX:
        raise InputError(f"lmax must be an integer in 2..{MAX_LMAX}, got {lmax!r}")
    lmax = lmax_int
    cosmo = dict(FIDUCIAL_PARAMS)
    for key, value in (params or {}).items():
        if key == "mnu":
            if float(value) != 0.0:
                raise InputError("massive neutrinos are not supported (CAMB vector modes need mnu=0)")
            continue
        if key not in FIDUCIAL_PARAMS:
            raise InputError(f"unknown cosmological parameter {key!r}; expected one of {sorted(FIDUCIAL_PARAMS)}")
        value = float(value)
        if not math.isfinite(value) or value <= 0 and key != "tau":
            raise InputError(f"cosmological parameter {key}={value!r} must be finite and positive")
        cosmo[key] = value
    if mode == "tensor":
        r = float(r)
        if not math.isfinite(r) or r <= 0 or r > 10:
            raise InputError(f"tensor-to-scalar ratio r must be in (0, 10], got {r!r}")
        cosmo["r"] = r
    lensed = bool(lensed) and mode == "scalar"

    key = hashlib.sha256(json.dumps(
        {"mode": mode, "lmax": lmax, "lensed": lensed, "params": cosmo, "camb": _camb_version(),
         "format": _CACHE_FORMAT}, sort_keys=True).encode()).hexdigest()[:20]
    path = Path(cache_path) if cache_path is not None else cache_dir()
    path = path / f"camb-{mode}-{key}.npz"
    if cache and path.exists():
        try:
            spec = Spectra.load(path)
            log.debug("spectra cache hit %s", path)
            return spec
        except InputError as exc:
            log.warning("recomputing corrupt spectra cache entry %s (%s)", path, exc)
    cl = _clip_camb_noise(_run_camb(mode, lmax, lensed, cosmo), mode)
    spec = Spectra(ell=np.arange(lmax + 1), tt=cl[:, 0], ee=cl[:, 1], bb=cl[:, 2], te=cl[:, 3],
                   mode=mode, lensed=lensed, params=dict(cosmo, camb=_camb_version()))
    if cache:
        try:
            spec.save(path)
        except OSError as exc:  # a read-only cache must not stop the science
            log.warning("could not write spectra cache %s: %s", path, exc)
    return spec


#: CAMB auto-spectra above this fraction of their peak that are negative are an error; below it,
#: numerical noise (tensor TT dips to −3e-11 µK², 6e-13 of its peak, at ℓ ≈ 2775–2790 for lmax 3009).
CAMB_NOISE_FLOOR = 1e-9


def _clip_camb_noise(cl: np.ndarray, mode: str) -> np.ndarray:
    """Set to zero the negative TT, EE, BB values of CAMB's output whose size is below
    :data:`CAMB_NOISE_FLOOR` of the spectrum's peak (interpolation noise where a spectrum has
    decayed by ten orders of magnitude), and clip to ±√(TT EE) the TE values beyond it that are
    as small; larger violations are left for :class:`Spectra` and the simulations to refuse."""
    cl = np.array(cl, dtype=float)
    for k, name in enumerate(("TT", "EE", "BB")):
        col = cl[:, k]
        peak = float(np.max(np.abs(col))) if col.size else 0.0
        tiny = (col < 0) & (np.abs(col) <= CAMB_NOISE_FLOOR * peak)
        if tiny.any():
            log.info("CAMB %s %s: %d negative values of at most %.1e of the peak (at l = %d..%d) set to 0",
                     mode, name, int(tiny.sum()), float(np.abs(col[tiny]).max() / peak),
                     int(np.flatnonzero(tiny)[0]), int(np.flatnonzero(tiny)[-1]))
            col[tiny] = 0.0
    # TE² <= TT·EE (a positive-definite T, E covariance), where TE is noise at the same level
    te, bound = cl[:, 3], np.sqrt(np.clip(cl[:, 0] * cl[:, 1], 0.0, None))
    peak = float(np.max(np.abs(te))) if te.size else 0.0
    over = (np.abs(te) > bound) & (np.abs(te) <= CAMB_NOISE_FLOOR * peak)
    if over.any():
        log.info("CAMB %s TE: %d values of at most %.1e of the peak outside ±sqrt(TT EE) (at l = %d..%d) "
                 "clipped to it", mode, int(over.sum()), float(np.abs(te[over]).max() / peak),
                 int(np.flatnonzero(over)[0]), int(np.flatnonzero(over)[-1]))
        te[over] = np.sign(te[over]) * bound[over] * (1.0 - 1e-12)  # inside, after rounding
    return cl


def _camb_version() -> str:
    """CAMB's version (part of the cache key) from its package metadata: importing camb to ask
    costs ~0.9 s, which a run from cached spectra otherwise pays for nothing."""
    from importlib import metadata

    try:
        return metadata.version("camb")
    except metadata.PackageNotFoundError:  # (a camb without metadata, e.g. built in place)
        import camb

        return camb.__version__


def _camb_params(mode: str, lmax: int, lensed: bool, cosmo: dict):
    import camb

    pars = camb.set_params(H0=cosmo["H0"], ombh2=cosmo["ombh2"], omch2=cosmo["omch2"], mnu=0.0,
                           num_massive_neutrinos=0, nnu=cosmo["nnu"], TCMB=cosmo["TCMB"],
                           tau=cosmo["tau"], As=cosmo["As"], ns=cosmo["ns"], r=cosmo.get("r", 0.0),
                           lmax=lmax, lens_potential_accuracy=1 if lensed else 0)
    pars.WantScalars = mode == "scalar"
    pars.WantVectors = mode == "vector"
    pars.WantTensors = mode == "tensor"
    pars.DoLensing = lensed
    if mode == "vector":
        pars.max_l = lmax + 100
        pars.max_eta_k = 2.5 * pars.max_l
    if mode == "tensor":
        pars.max_l_tensor = lmax + 100
        pars.max_eta_k_tensor = 2.5 * pars.max_l_tensor
    return pars


#: CAMB's OpenMP threads. Its EE and BB come out different in the last bits with the number of
#: threads (lmax 95, scalar, lensed: EE by 4e-19 of its peak, BB by 6e-16, with 1 and with 2
#: OpenMP threads; TT and TE bit for bit the same), and an ensemble must not depend on which
#: process computed its spectra: a Dask worker runs with OMP_NUM_THREADS=1, the process that
#: starts it with every core. One thread makes them the same everywhere
#: (tests/test_spectra.py::test_spectra_do_not_depend_on_the_number_of_threads); it costs a
#: first run ~0.6 s (lmax 3100: 1.62 s against 1.01 s on two cores), then the cache has them.
CAMB_THREADS = 1


def _run_camb(mode: str, lmax: int, lensed: bool, cosmo: dict) -> np.ndarray:
    """C_ℓ in µK², shape (lmax+1, 4): TT, EE, BB, TE, computed on :data:`CAMB_THREADS` threads."""
    import camb

    old = camb.config.ThreadNum
    camb.config.ThreadNum = CAMB_THREADS
    try:
        return _run_camb_threads(mode, lmax, lensed, cosmo)
    finally:
        camb.config.ThreadNum = old  # CAMB's setting is the caller's again


def _run_camb_threads(mode: str, lmax: int, lensed: bool, cosmo: dict) -> np.ndarray:
    import camb

    pars = _camb_params(mode, lmax, lensed, cosmo)
    log.info("running CAMB (%s, lmax=%d, lensed=%s)", mode, lmax, lensed)
    if mode == "vector":
        return _run_ini(pars, lmax, cosmo["TCMB"], mode)
    results = camb.get_results(pars)
    if mode == "tensor":
        cl = results.get_tensor_cls(lmax, CMB_unit="muK", raw_cl=True)
    elif lensed:
        cl = results.get_lensed_scalar_cls(lmax, CMB_unit="muK", raw_cl=True)
    else:
        cl = results.get_unlensed_scalar_cls(lmax, CMB_unit="muK", raw_cl=True)
    return np.array(cl[: lmax + 1, :4])


# CAMB's ini-driver output for each mode, and the (TT, EE, BB, TE) slot of each column after L
# (scalCls: TT EE TE [lensing...]; vecCls and tensCls: TT EE BB TE).
_INI_OUTPUT = {"scalar": ("scalCls", (0, 1, 3)), "vector": ("vecCls", (0, 1, 2, 3)),
               "tensor": ("tensCls", (0, 1, 2, 3))}


def _run_ini(pars, lmax: int, tcmb: float, mode: str) -> np.ndarray:
    """Unlensed C_ℓ in µK², shape (lmax+1, 4) (TT, EE, BB, TE), through CAMB's ini-file driver.

    CAMB's Python results object has no accessor for vector C_ℓ; ``camb.run_ini`` runs the
    same Fortran pipeline as the command-line program, which writes them (as D_ℓ, six
    significant digits). Used for vectors; the scalar and tensor modes check the route.
    """
    import camb

    name, slots = _INI_OUTPUT[mode]
    with tempfile.TemporaryDirectory(prefix="saddlestack-camb-") as tmp:
        ini = Path(tmp) / f"{mode}.ini"
        pars.write_ini(str(ini))
        scale = (tcmb * 1e6) ** 2  # D_ℓ output in µK²
        with open(ini, "a") as fh:
            fh.write(f"\noutput_root = {tmp}/out\nCMB_outputscale = {scale!r}\n"
                     f"number_of_threads = {CAMB_THREADS}\n")
        camb.run_ini(str(ini))
        out = Path(tmp) / f"out_{name}.dat"
        if not out.exists():
            raise RuntimeError(f"CAMB did not write {mode} C_ell (out_{name}.dat)")
        table = np.loadtxt(out)
    ell = table[:, 0].astype(int)
    if ell[0] != 2 or ell[-1] < lmax:
        raise RuntimeError(f"CAMB {mode} output covers l={ell[0]}..{ell[-1]}, need 2..{lmax}")
    cl = np.zeros((lmax + 1, 4))
    sel = ell <= lmax
    factor = 2 * np.pi / (ell[sel] * (ell[sel] + 1.0))
    cl[np.ix_(ell[sel], slots)] = table[sel, 1:1 + len(slots)] * factor[:, None]
    return cl
