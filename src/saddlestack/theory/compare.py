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

Units: µK throughout; the radius limit ``r_max`` is in radians.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from ..errors import InputError

__all__ = ["Comparison", "compare", "simulation_covariance"]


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
    model : Stack or dict field -> (ny, nx) array
        Model on the same grid, e.g. :func:`~saddlestack.theory.model_stack` at ``stack.x, stack.y``.
    fields : sequence of str, optional
        Default: the fields present in both.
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
        out["p_value"][f] = float(stats.chi2.sf(chi2, d.size))
        out["amplitude"][f] = float(m @ icov(d)) / fisher if fisher > 0 else math.nan
        out["amplitude_error"][f] = 1.0 / math.sqrt(fisher) if fisher > 0 else math.nan
    return Comparison(**out, covariance=label, meta={"r_max": r_max, "n_points": stack.n_points})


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
