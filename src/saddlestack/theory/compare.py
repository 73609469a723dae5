"""Residuals and χ² of a stack against a model (paper section 4.3 and eq. for the α likelihood).

Two covariances are offered, both per field and per bin of the stack image:

* the paper's diagonal one (following Bunn et al. 1990): the variance of bin i is
  σ²_pix / hits_i, with σ_pix the rms per map pixel of the fluctuation that does *not*
  average away (the noise, or for a signal-only sky the field itself). It assumes bins are
  independent, which holds only for bins wider than the beam; it ignores the sky's own
  fluctuations correlated across points, so for a noise-free sky it is optimistic.
* a covariance estimated from simulated stacks with the same settings: the sample
  variance per bin (``full=False``), or the full bin-by-bin covariance over the compared
  bins with the Hartlap et al. (2007) de-biasing of its inverse (``full=True``, needs more
  simulations than bins).

:func:`compare` refuses a model made with other conventions than the stack (radial sign,
beam, pixel window, orientation, kind, field set). :func:`compare_stack` is the analysis
policy of ``saddlestack run``: it builds the model that matches a stack from the stack's own
``meta`` and compares them.

Units: µK throughout; radii (``r_max``, rings) are in radians.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy import special

from .. import _healpix as hpx
from ..conventions import RADIAL_SIGN
from ..errors import InputError
from ..sky import sky_fingerprint
from .points import KINDS
from .profiles import ModelStack, model_stack

__all__ = ["Comparison", "compare", "check_conventions", "simulation_covariance", "StackComparison", "compare_stack",
           "SPOT_THRESHOLDS", "select_spots", "FLAT_MAX_SIZE", "PIXEL_BIN_AVERAGE", "SPOT_T_RADIUS", "SPOT_T_RING",
           "stack_profiles", "ProfileComparison", "compare_profiles", "region_of", "PROFILE_MODES", "JACKKNIFE_NSIDE"]

#: Paper App. A: hot spots are maxima with ν > 0, cold spots minima with ν < 0.
SPOT_THRESHOLDS = {"max": {"nu_min": 0.0}, "min": {"nu_max": 0.0}}


def select_spots(points, kind: str):
    """The ``kind`` ("max" or "min") points of a catalogue within :data:`SPOT_THRESHOLDS`:
    hot spots (maxima with ν > 0) or cold spots (minima with ν < 0), paper App. A."""
    pts = points.select(kind)
    cut = SPOT_THRESHOLDS[kind]
    return pts[(pts.nu >= cut.get("nu_min", -np.inf)) & (pts.nu <= cut.get("nu_max", np.inf))]
#: Patches up to this side (radians, 5°) use the flat-sky kernels; 20° tensor stacks the curved.
FLAT_MAX_SIZE = math.radians(5.0)
#: Sub-bins per side of the model of a pixel-sampler stack (bin averages): 5² leave < 0.05 %
#: in 3′ bins (benchmarks/check_normalisation.py).
PIXEL_BIN_AVERAGE = 5
#: Hot/cold-spot T is compared within this fraction of the patch side (1° of 4°), each image
#: taken relative to its mean over the ring between these fractions (1.5°–2° of 4°).
SPOT_T_RADIUS = 0.25
SPOT_T_RING = (0.375, 0.5)


@dataclass(frozen=True)
class Comparison:
    """Result of :func:`compare`, one entry per field.

    Attributes
    ----------
    residuals : dict field -> (ny, nx) ndarray
        Stack minus model, µK (0 outside the compared bins).
    chi2, dof, p_value : dict field -> float / int / float
        χ² of the residual over the compared bins, their number, and the probability of a
        larger χ² if the model is right.
    amplitude, amplitude_error : dict field -> float
        Best-fit A of stack ≈ A·model with the same covariance, and its 1σ error
        (NaN where the model is zero).
    covariance : str
        "diagonal (noise/hits)", "simulations (diagonal)" or "simulations (full, Hartlap)".
    """

    residuals: dict
    chi2: dict
    dof: dict
    p_value: dict
    amplitude: dict
    amplitude_error: dict
    covariance: str
    meta: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain numbers (no images), for JSON summaries."""
        return {f: {"chi2": self.chi2[f], "dof": self.dof[f], "chi2_per_dof": self.chi2[f] / max(self.dof[f], 1),
                    "p_value": self.p_value[f], "amplitude": self.amplitude[f],
                    "amplitude_error": self.amplitude_error[f]} for f in self.chi2} | {"covariance": self.covariance}


def simulation_covariance(stacks, fields=None, *, full: bool = False, r_max: float | None = None) -> dict:
    """Covariance of stack bins estimated from simulated stacks (same grid and settings).

    Parameters
    ----------
    stacks : sequence of Stack
        At least 2 (diagonal) or more than the number of compared bins + 2 (full).
    fields : sequence of str, optional
        Default: the fields of the first stack.
    full : bool
        Full covariance over the bins within ``r_max`` (else the per-bin variance).
    r_max : float, optional
        Radius (radians) of the disc of bins compared; default the whole square.

    Returns
    -------
    dict
        ``{"fields": {field: variance image (ny, nx) or (nbin, nbin) matrix}, "n_sims": N,
        "full": bool, "r_max": r_max}`` — pass it as ``covariance=`` to :func:`compare`.
    """
    stacks = list(stacks)
    if len(stacks) < 2:
        raise InputError(f"a covariance from simulations needs at least 2 stacks, got {len(stacks)}")
    first = stacks[0]
    fields = tuple(fields or first.fields)
    for s in stacks[1:]:
        if s.x.shape != first.x.shape or not np.allclose(s.x, first.x) or not np.allclose(s.y, first.y):
            raise InputError("simulated stacks have different grids; make them with the same size and npix")
    sel = _selection(first, r_max)
    out = {}
    for f in fields:
        cube = np.stack([s[f] for s in stacks])
        if full:
            vec = cube[:, sel]
            if len(stacks) <= vec.shape[1] + 2:
                raise InputError(f"a full covariance of {vec.shape[1]} bins needs more than {vec.shape[1] + 2} "
                                 f"simulations, got {len(stacks)}; use full=False or a smaller r_max")
            out[f] = np.cov(vec, rowvar=False)
        else:
            out[f] = cube.var(axis=0, ddof=1)
    return {"fields": out, "n_sims": len(stacks), "full": bool(full), "r_max": r_max}


def compare(stack, model, *, fields=None, noise_rms=None, covariance=None, r_max: float | None = None) -> Comparison:
    """Residual images and χ² of ``stack`` against ``model`` (µK), per field.

    Parameters
    ----------
    stack : Stack
        Data stack (its ``hits`` set the diagonal covariance).
    model : ModelStack, Stack or dict field -> (ny, nx) array
        Model on the same grid, e.g. :func:`~saddlestack.theory.model_stack` at ``stack.x, stack.y``.
        A :class:`~saddlestack.theory.ModelStack` is checked by :func:`check_conventions`
        (InputError on a mismatch); a plain dict carries no conventions and is not.
    fields : sequence of str, optional
        Default: every field of the stack for a ModelStack (all must be modelled), the fields
        present in both for a dict.
    noise_rms : float or dict field -> float, optional
        σ_pix in µK per map pixel for the paper's diagonal covariance σ²_pix / hits.
    covariance : dict, optional
        From :func:`simulation_covariance`. Exactly one of ``noise_rms`` and ``covariance``.
    r_max : float, optional
        Compare only bins whose centre is within this radius (radians).

    Returns
    -------
    Comparison
    """
    images = model.images if hasattr(model, "images") else dict(model)
    if isinstance(model, ModelStack):
        if fields is None:
            missing = [f for f in stack.fields if f not in images]
            if missing:
                raise InputError(f"field set differs: the stack has {', '.join(missing)}, the model only "
                                 f"{', '.join(images)}; make the model with fields=stack.fields or pass fields=")
            fields = tuple(stack.fields)
        check_conventions(stack, model, fields)
    fields = tuple(fields) if fields is not None else tuple(f for f in stack.fields if f in images)
    if not fields:
        raise InputError(f"stack ({', '.join(stack.fields)}) and model ({', '.join(images)}) share no field")
    if (noise_rms is None) == (covariance is None):
        raise InputError("give exactly one of noise_rms (the paper's diagonal noise/hits covariance) "
                         "and covariance (from simulation_covariance)")
    shape = stack.hits.shape
    sel = _selection(stack, r_max)
    if covariance is not None and covariance.get("full") and covariance.get("r_max") != r_max:
        raise InputError(f"the full covariance was estimated within r_max={covariance.get('r_max')}, "
                         f"not {r_max}; compare the same bins")
    out = {k: {} for k in ("residuals", "chi2", "dof", "p_value", "amplitude", "amplitude_error")}
    label = "diagonal (noise/hits)"
    for f in fields:
        if f not in images:
            raise InputError(f"the model has no {f!r} image; it has {', '.join(images)}")
        data, theory = np.asarray(stack[f], float), np.asarray(images[f], float)
        if theory.shape != shape:
            raise InputError(f"model {f!r} has shape {theory.shape}, the stack {shape}")
        resid = np.where(sel, data - theory, 0.0)
        d, m = data[sel], theory[sel]
        if covariance is None:
            sigma = noise_rms[f] if isinstance(noise_rms, dict) else noise_rms
            sigma = float(sigma)
            if not math.isfinite(sigma) or sigma <= 0:
                raise InputError(f"noise_rms for {f!r} must be a positive number of µK, got {sigma!r}")
            hits = stack.hits[sel]
            good = hits > 0
            d, m = d[good], m[good]
            inv = hits[good] / sigma**2
            icov = lambda v: inv * v  # noqa: E731
        else:
            label = "simulations (full, Hartlap)" if covariance["full"] else "simulations (diagonal)"
            cov = np.asarray(covariance["fields"][f], float)
            if covariance["full"]:
                n_sims, n_bins = covariance["n_sims"], d.size
                if cov.shape != (n_bins, n_bins):
                    raise InputError(f"covariance for {f!r} is {cov.shape}, the compared bins {n_bins}")
                hartlap = (n_sims - n_bins - 2) / (n_sims - 1)
                prec = hartlap * np.linalg.inv(cov)
                icov = lambda v: prec @ v  # noqa: E731
            else:
                if cov.shape != shape:
                    raise InputError(f"variance image for {f!r} is {cov.shape}, the stack {shape}")
                var = cov[sel]
                good = var > 0
                d, m, var = d[good], m[good], var[good]
                icov = lambda v: v / var  # noqa: E731
        r = d - m
        chi2 = float(r @ icov(r))
        fisher = float(m @ icov(m))
        out["residuals"][f] = resid
        out["chi2"][f] = chi2
        out["dof"][f] = int(d.size)
        # the χ² survival function: chdtrc(k, x) is scipy.stats.chi2.sf(x, k), without
        # scipy.stats (1.2 s to import, a tenth of the run's theory and figures budget)
        out["p_value"][f] = float(special.chdtrc(d.size, chi2))
        out["amplitude"][f] = float(m @ icov(d)) / fisher if fisher > 0 else math.nan
        out["amplitude_error"][f] = 1.0 / math.sqrt(fisher) if fisher > 0 else math.nan
    return Comparison(**out, covariance=label, meta={"r_max": r_max, "n_points": stack.n_points})


def check_conventions(stack, model: ModelStack, fields=None) -> None:
    """Raise InputError naming every convention in which ``model`` differs from ``stack``.

    Each is compared where the stack's ``meta`` records it: ``radial_sign`` (when Qr or Ur
    are among ``fields``), ``fwhm``, the HEALPix pixel window (``pixwin_nside``, or
    ``pixwin`` with ``nside``), ``orientation`` ("hessian" against any other: "random",
    "natural" or its old name "none" all keep only the m = 0 part), ``kind`` and the field
    whose points were stacked (``catalogue_field``).

    Parameters
    ----------
    stack : Stack
    model : ModelStack
    fields : sequence of str, optional
        The fields to be compared (default: the stack's).
    """
    sm, mm = stack.meta, model.meta
    fields = tuple(stack.fields if fields is None else fields)
    problems = []
    if {"Qr", "Ur"} & set(fields) and sm.get("radial_sign") is not None:
        if int(sm["radial_sign"]) != mm.get("radial_sign", RADIAL_SIGN):
            problems.append(f"radial_sign (stack {int(sm['radial_sign']):+d}, model "
                            f"{mm.get('radial_sign', RADIAL_SIGN):+d})")
    # 1e-9 relative: the same beam in radians, whatever unit round trip (arcmin, FITS) it took
    if sm.get("fwhm") is not None and not math.isclose(float(sm["fwhm"]), float(mm.get("fwhm", 0.0)),
                                                         rel_tol=1e-9, abs_tol=1e-15):
        problems.append(f"fwhm (stack {float(sm['fwhm']):.6g} rad, model {float(mm.get('fwhm', 0.0)):.6g} rad)")
    if "pixwin_nside" in sm or ("pixwin" in sm and "nside" in sm):
        pix = sm["pixwin_nside"] if "pixwin_nside" in sm else (sm["nside"] if sm["pixwin"] else None)
        if pix != mm.get("pixwin_nside"):
            problems.append(f"pixel window (stack pixwin_nside={pix}, model {mm.get('pixwin_nside')})")
    if sm.get("orientation") is not None:
        oriented, model_oriented = sm["orientation"] == "hessian", mm.get("orientation") == "hessian"
        if oriented != model_oriented:
            problems.append(f"orientation (stack {sm['orientation']!r}, model {mm.get('orientation')!r})")
    if sm.get("kind") in KINDS and sm["kind"] != mm.get("kind"):
        problems.append(f"kind (stack {sm['kind']!r}, model {mm.get('kind')!r})")
    if sm.get("catalogue_field") is not None and sm["catalogue_field"] != mm.get("point_field"):
        problems.append(f"point field (stack of {sm['catalogue_field']} points, model of "
                        f"{mm.get('point_field')} points)")
    if problems:
        raise InputError("the model was made with other conventions than the stack: "
                         + "; ".join(problems) + ". Build it from the stack's meta (theory.compare_stack)")


@dataclass(frozen=True)
class StackComparison:
    """Result of :func:`compare_stack`: the matching model and its comparison with the stack.

    Attributes
    ----------
    comparison : Comparison
        Every field of the stack against ``model`` (paper's diagonal covariance σ²/hits).
    model : ModelStack
        The model built from the stack's meta.
    noise_rms : dict field -> float
        σ per map pixel used (µK).
    spot_t : Comparison or None
        Hot/cold spots only: T within ``spot_t_meta["r_max"]``, stack and model each taken
        relative to their mean over the ring ``spot_t_meta["ring"]`` (radians); None otherwise.
    spot_t_meta : dict
        ``r_max``, ``ring`` (radians) and ``plateau`` {"stack", "model"}: the ring means, µK.
    """

    comparison: Comparison
    model: ModelStack
    noise_rms: dict
    spot_t: Comparison | None = None
    spot_t_meta: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain numbers for a JSON summary (radii in degrees, keys suffixed ``_deg``): the model
        ("flat"/"curved") and per field χ², dof, p, amplitude; for spots T is the ring-relative fit."""
        out = {"model": "flat" if self.model.meta["flat"] else "curved", **self.comparison.as_dict()}
        if self.spot_t is not None:
            info = self.spot_t_meta
            out["T"] = dict(self.spot_t.as_dict()["T"], r_max_deg=math.degrees(info["r_max"]),
                            relative_to_ring_deg=[math.degrees(r) for r in info["ring"]],
                            plateau_uK=dict(info["plateau"]))
        return out


def _model_of(spectra, sky, x, y, size, fields, meta, nu_min=None, nu_max=None) -> ModelStack:
    """The model :func:`compare_stack` compares a stack with: its kind, orientation, beam, radial
    sign and catalogue field from the stack's ``meta``, the band limit and pixel window from ``sky``."""
    method = meta.get("method", "pixel")
    bin_average = PIXEL_BIN_AVERAGE if method == "pixel" else int(meta.get("oversample", 1))
    return model_stack(spectra, x, y, kind=meta["kind"], oriented=meta.get("orientation", "hessian") == "hessian",
                       fields=fields, fwhm=float(meta.get("fwhm", sky.fwhm)), flat=size <= FLAT_MAX_SIZE,
                       lmax=min(sky.lmax or spectra.lmax, spectra.lmax), nu_min=nu_min, nu_max=nu_max,
                       pixwin_nside=sky.nside if sky.meta.get("pixwin") else None,
                       point_field=meta.get("catalogue_field") or "T", bin_average=bin_average,
                       radial_sign=meta.get("radial_sign", RADIAL_SIGN))


def prepare_models(spectra, sky, metas: dict, *, size: float, npix: int, fields) -> None:
    """Compute (and so cache) the radial kernels that :func:`compare_stack` will need for pixel-sampler
    stacks of ``size`` (radians) and ``npix`` bins a side on ``sky``, one per kind: ``metas`` maps each
    kind to the meta its stack will have (``kind``, ``orientation``, ``fwhm``, ``radial_sign``,
    ``catalogue_field``). The kernels depend on the spectra, the band limit and the patch alone, so
    ``saddlestack run`` builds them while it waits for the sky's Q, U maps; the models themselves
    are recomputed with the stacks (they take ~0.06 s each once the kernels are cached)."""
    from ..stacking import _bin_centres

    centres = _bin_centres(size, npix)
    for kind, meta in metas.items():
        _model_of(spectra, sky, centres, centres.copy(), size, fields, dict(meta, kind=kind),
                  **SPOT_THRESHOLDS.get(kind, {}))


def compare_stack(stack, spectra, sky, *, nu_min: float | None = None, nu_max: float | None = None,
                  map_rms: dict | None = None) -> StackComparison:
    """Compare a stack (µK) with the model of its own settings: the analysis of ``saddlestack run``.

    The model (:func:`~saddlestack.theory.model_stack`) takes from ``stack.meta`` the kind,
    orientation, radial sign, beam and the field whose points were stacked; from ``sky``
    the band limit (with ``spectra``'s) and the pixel window (``sky.meta["pixwin"]``). Policy:

    * flat-sky kernels for patches up to :data:`FLAT_MAX_SIZE` (5°), curved beyond;
    * pixel-sampler stacks are bin averages, so the model is averaged over
      :data:`PIXEL_BIN_AVERAGE`² sub-bins; exact-sampler stacks over their ``oversample``²;
    * σ per map pixel (the paper's diagonal covariance σ²/hits) is the rms of the stacked
      field's map over the usable sky: T's for T, (rms Q ⊕ rms U)/√2 for every other field
      (signal, plus noise if any). Bins are treated as independent, which the beam-correlated
      sky violates, so χ²/dof and the amplitude errors are indicative, not exact;
    * hot/cold spots (un-oriented maxima, minima): T sits on a plateau set by the sky's own
      large-scale power (≈ 8 % scatter between skies, which this covariance ignores), so T is
      also compared within :data:`SPOT_T_RADIUS` of the side, stack and model each taken
      relative to their mean over the ring :data:`SPOT_T_RING` (``spot_t``).

    Parameters
    ----------
    stack : Stack
        A stack of one kind of point (``meta["kind"]`` "saddle", "max" or "min") on ``sky``.
    spectra : Spectra
        C_ℓ in µK² the sky is drawn from.
    sky : Sky
        The sky that was stacked (its fingerprint must match ``stack.meta["sky"]``).
    nu_min, nu_max : float, optional
        The threshold on ν of the stacked points (e.g. ``**SPOT_THRESHOLDS["max"]``).
    map_rms : dict, optional
        {"T", "Q", "U"} -> rms of the sky's maps over its usable pixels (µK), if already at hand
        (``pipeline.sky_summary``); default: computed from ``sky``.

    Returns
    -------
    StackComparison
    """
    meta = stack.meta
    kind = meta.get("kind")
    if kind not in KINDS:
        raise InputError(f"stack.meta['kind'] is {kind!r}; compare_stack needs a stack of one kind "
                         f"({', '.join(KINDS)}): stack points.select(kind)")
    if stack.n_points == 0:
        raise InputError("the stack is empty (n_points = 0): there is nothing to compare")
    if meta.get("sky") is not None and meta["sky"] != sky_fingerprint(sky):
        raise InputError("the stack was not made on this sky (its meta['sky'] fingerprint differs)")
    model = _model_of(spectra, sky, stack.x, stack.y, stack.size, stack.fields, meta, nu_min, nu_max)
    rms = map_rms
    if rms is None:
        usable = np.ones(sky.npix, bool) if sky.mask is None else sky.mask
        rms = {name: float(np.sqrt(np.mean(m[usable] ** 2))) for name, m in zip("TQU", sky.maps)}
    noise_rms = {f: rms["T"] if f == "T" else math.hypot(rms["Q"], rms["U"]) / math.sqrt(2)
                 for f in stack.fields}
    comparison = compare(stack, model, noise_rms=noise_rms)
    spot_t, spot_meta = None, {}
    if kind != "saddle" and "T" in stack.fields:
        r_max, ring_lo, ring_hi = (f * stack.size for f in (SPOT_T_RADIUS, *SPOT_T_RING))
        radius = stack.radius()
        ring = (radius > ring_lo) & (radius < ring_hi)
        if ring.any():
            plateau = {"stack": float(stack["T"][ring].mean()), "model": float(model["T"][ring].mean())}
            rel = replace(stack, images={"T": stack["T"] - plateau["stack"]})
            rel_model = replace(model, images={"T": model["T"] - plateau["model"]})
            spot_t = compare(rel, rel_model, noise_rms=noise_rms, r_max=r_max)
            spot_meta = {"r_max": r_max, "ring": (ring_lo, ring_hi), "plateau": plateau}
    return StackComparison(comparison=comparison, model=model, noise_rms=noise_rms,
                           spot_t=spot_t, spot_t_meta=spot_meta)


def _selection(stack, r_max):
    if r_max is None:
        return np.ones(stack.hits.shape, bool)
    r_max = float(r_max)
    if not r_max > 0:
        raise InputError(f"r_max must be a positive radius in radians, got {r_max!r}")
    sel = stack.radius() <= r_max
    if not sel.any():
        raise InputError(f"no bin centre lies within r_max={r_max!r} rad")
    return sel


# -- compressed profiles with a jackknife covariance ---------------------------------------------
#: Azimuthal modes compared, by kind of point: (field, m, part) with part "c" = 2 Re f_m (the
#: cos 2ψ amplitude), "s" = −2 Im f_m (sin), "0" = f_0. "*" is the field whose points were stacked.
PROFILE_MODES = {"saddle": (("*", 0, "0"), ("*", 2, "c"), ("Qr", 0, "0"), ("Qr", 2, "c"), ("Ur", 2, "s")),
                 "extremum": (("*", 0, "0"), ("Qr", 0, "0"), ("Ur", 0, "0"))}
#: Jackknife regions: HEALPix pixels of this Nside (48 regions of ~29°).
JACKKNIFE_NSIDE = 2


def stack_profiles(images, x, y, *, kind: str, point_field: str = "T", nbins: int = 8) -> dict:
    """Compressed data vector of a stack or model (µK): the radial profiles of :data:`PROFILE_MODES`.

    ``nbins`` radial bins of equal width out to half the patch side, each the circle average of
    the cubic interpolant (:func:`saddlestack.fourier_bessel.azimuthal_modes`, applied as its
    matrix :func:`~saddlestack.fourier_bessel.azimuthal_mode_operator`). Returns
    ``{"<field>_m<m><part>": (..., nbins) array}`` for the fields present in ``images``; an
    image may be a stack of images (..., npix, npix), profiled all at once.
    """
    from ..fourier_bessel import azimuthal_mode_operator

    out = {}
    for name, m, part in PROFILE_MODES["saddle" if kind == "saddle" else "extremum"]:
        name = point_field if name == "*" else name
        if name not in images:
            continue
        img = np.asarray(images[name], float)
        if img.ndim < 2 or not np.all(np.isfinite(img)):
            raise InputError(f"{name}: profiles need finite (..., npix, npix) images, got shape {img.shape}"
                             + ("" if img.ndim < 2 else " with NaN/inf values"))
        _, op = azimuthal_mode_operator(x, y, m, nr=nbins)
        flat = img.reshape(-1, img.shape[-2] * img.shape[-1])
        f_m = (flat @ op.reshape(op.shape[0], -1).T).reshape(img.shape[:-2] + (op.shape[0],))
        out[f"{name}_m{m}{'' if part == '0' else part}"] = {"0": f_m.real, "c": 2 * f_m.real, "s": -2 * f_m.imag}[part].copy()
    return out


@dataclass(frozen=True)
class ProfileComparison:
    """χ² of a stack's compressed profiles against its model, with a jackknife covariance or
    one from simulations (``meta["covariance"]``).

    Attributes
    ----------
    r : ndarray (nbins,)
        Radial bin centres, radians.
    data, model : dict name -> ndarray (nbins,)
        Profiles of the stack and the model (µK).
    chi2, dof, p_value, amplitude, amplitude_error : dict name -> float
        Per profile, with the Hartlap-corrected inverse of its covariance; ``"joint"`` is all
        profiles together (when the regions or simulations outnumber its length + 2).
    covariance : ndarray (D, D)
        Covariance of the concatenated profiles (µK²).
    n_regions : int
        Jackknife regions with points (delete-one), or the number of simulations.
    """

    r: np.ndarray
    data: dict
    model: dict
    chi2: dict
    dof: dict
    p_value: dict
    amplitude: dict
    amplitude_error: dict
    covariance: np.ndarray
    n_regions: int
    meta: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain numbers for a JSON summary: per profile χ², dof, χ²/dof with its expected
        scatter √(2/dof), p, amplitude; the profiles themselves (µK) and r in degrees."""
        per = {k: {"chi2": self.chi2[k], "dof": self.dof[k], "chi2_per_dof": self.chi2[k] / self.dof[k],
                   "chi2_per_dof_scatter": math.sqrt(2.0 / self.dof[k]), "p_value": self.p_value[k],
                   "amplitude": self.amplitude[k], "amplitude_error": self.amplitude_error[k]}
               for k in self.chi2}
        if self.meta.get("covariance") == "simulations":
            how = {"covariance": f"{self.n_regions} simulated skies, Hartlap-corrected inverse",
                   "n_sims": self.n_regions}
        else:
            how = {"covariance": f"jackknife over {self.n_regions} sky regions (HEALPix Nside "
                                 f"{self.meta.get('jackknife_nside')}), Hartlap-corrected inverse",
                   "n_regions": self.n_regions}
        return {**how, "profiles": per, "r_deg": np.degrees(self.r).tolist(),
                "data_uK": {k: v.tolist() for k, v in self.data.items()},
                "model_uK": {k: v.tolist() for k, v in self.model.items()}}


def region_of(points, nside: int = JACKKNIFE_NSIDE) -> np.ndarray:
    """Jackknife region (HEALPix RING pixel at ``nside``) of each point of a catalogue."""
    return hpx.ang2pix(nside, points.theta, points.phi)


def compare_profiles(stack, model, region_stacks, *, nbins: int = 8,
                     jackknife_nside: int = JACKKNIFE_NSIDE, simulated=None) -> ProfileComparison:
    """Compare the compressed profiles of ``stack`` with those of ``model``, with a jackknife
    covariance or one from simulations.

    Parameters
    ----------
    stack : Stack
        The stack of all points (pixel sampler: each image is the mean per bin, so
        ``image · hits`` are the sums).
    model : ModelStack
        Its model on the same grid (from :func:`compare_stack`, checked for conventions).
    region_stacks : sequence of Stack
        The same points split by sky region (:func:`region_of`), stacked with the same settings.
        The delete-one-region stacks are (Σ sums − sums_k) / (Σ hits − hits_k); their profiles'
        scatter, times (K − 1)/K, is the covariance. It holds the correlations between bins and
        between nearby points that the diagonal σ²/hits ignores, but not modes larger than a
        region (ℓ ≲ 6 for Nside-2 regions).
    nbins : int
        Radial bins per profile.
    simulated : ndarray (N, D), optional
        The same concatenated profiles (:func:`stack_profiles`, in its order) of N simulated
        skies stacked the same way (e.g. ``saddlestack.ensemble`` with the ``run_profiles``
        reduction). Their sample covariance replaces the jackknife (``region_stacks`` is then
        not used); the Hartlap factor (N − p − 2)/(N − 1) corrects its inverse.

    Returns
    -------
    ProfileComparison
    """
    check_conventions(stack, model, stack.fields)
    meta = stack.meta
    kind, point_field = meta.get("kind"), meta.get("catalogue_field") or "T"
    opts = dict(kind=kind, point_field=point_field, nbins=nbins)
    data = stack_profiles(stack.images, stack.x, stack.y, **opts)
    theory = stack_profiles(model.images, stack.x, stack.y, **opts)
    if simulated is not None:
        return _compare_with(data, theory, _simulated_covariance(simulated, data, nbins), stack, nbins,
                             meta={"covariance": "simulations", "n_sims": int(np.shape(simulated)[0]),
                                   "nbins": nbins, "kind": kind})
    regions = [s for s in region_stacks if s.n_points > 0]
    k = len(regions)
    if k < nbins + 3:
        raise InputError(f"a jackknife covariance of {nbins}-bin profiles needs more than {nbins + 2} regions "
                         f"with points, got {k}")
    sums = {f: sum(s[f] * s.hits for s in regions) for f in stack.fields}
    hits = sum(s.hits for s in regions)
    rest = np.array([hits - s.hits for s in regions])  # the delete-one stacks, (k, npix, npix) per field
    with np.errstate(invalid="ignore", divide="ignore"):
        images = {f: np.where(rest > 0, (sums[f] - np.array([s[f] * s.hits for s in regions])) / rest, 0.0)
                  for f in stack.fields}
    prof = stack_profiles(images, stack.x, stack.y, **opts)  # all k at once
    vectors = np.concatenate([prof[n] for n in data], axis=1)
    cov = (k - 1) / k * ((vectors - vectors.mean(0)).T @ (vectors - vectors.mean(0)))
    return _compare_with(data, theory, (cov, k), stack, nbins,
                         meta={"covariance": "jackknife", "jackknife_nside": jackknife_nside, "nbins": nbins,
                               "kind": kind})


def _simulated_covariance(simulated, data: dict, nbins: int):
    sims = np.asarray(simulated, dtype=float)
    d = sum(v.size for v in data.values())
    if sims.ndim != 2 or sims.shape[1] != d:
        raise InputError(f"simulated profiles of shape {sims.shape}: expected (n_sims, {d}), the "
                         f"{len(data)} profiles of {nbins} bins ({', '.join(data)})")
    n = sims.shape[0]
    if n < nbins + 3:
        raise InputError(f"a simulated covariance of {nbins}-bin profiles needs more than {nbins + 2} "
                         f"simulations, got {n}")
    if not np.all(np.isfinite(sims)):
        raise InputError("simulated profiles hold NaN or inf values")
    return np.cov(sims, rowvar=False, ddof=1), n


def _compare_with(data, theory, cov_k, stack, nbins, meta) -> ProfileComparison:
    """χ², p-values and amplitudes of each profile and of all together (when the k samples
    behind ``cov`` outnumber its length + 2), with the Hartlap-corrected inverse."""
    cov, k = cov_k
    d_all = np.concatenate([data[n] for n in data])
    m_all = np.concatenate([theory[n] for n in data])
    blocks = {n: slice(i * nbins, (i + 1) * nbins) for i, n in enumerate(data)}
    if k > d_all.size + 2:
        blocks["joint"] = slice(0, d_all.size)
    out = {key: {} for key in ("chi2", "dof", "p_value", "amplitude", "amplitude_error")}
    for name, sl in blocks.items():
        c = cov[sl, sl]
        p = c.shape[0]
        prec = (k - p - 2) / (k - 1) * np.linalg.pinv(c, rcond=1e-12, hermitian=True)
        d, m = d_all[sl], m_all[sl]
        r = d - m
        chi2, fisher = float(r @ prec @ r), float(m @ prec @ m)
        out["chi2"][name], out["dof"][name] = chi2, p
        out["p_value"][name] = float(special.chdtrc(p, chi2))
        # a model below 3σ of the profile's noise (e.g. T m = 0 on saddles) has no amplitude to fit
        out["amplitude"][name] = float(m @ prec @ d) / fisher if fisher > 9 else math.nan
        out["amplitude_error"][name] = 1.0 / math.sqrt(fisher) if fisher > 9 else math.nan
    r_centres = (np.arange(nbins) + 0.5) * (0.5 * stack.size) / nbins
    return ProfileComparison(r=r_centres, data=data, model=theory, covariance=cov, n_regions=k, meta=meta, **out)
