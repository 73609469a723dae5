"""The main job behind ``saddlestack run``: a configuration and the steps it runs.

For now the pipeline simulates the default sky (or reads a given one), writes it and a
JSON summary into the output directory. Later stages (critical points, stacks, theory)
append steps here.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ._atomic import atomic_path
from .errors import InputError, check_choice
from .sky import Sky

__all__ = ["RunConfig", "run_pipeline", "sky_summary"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunConfig:
    """Settings of the main job; the defaults are the paper's simulated scalar sky."""

    out: str = "saddlestack-out"
    mode: str = "scalar"
    nside: int = 1024
    fwhm_arcmin: float = 10.0
    seed: int = 42
    alpha_deg: float = 0.0
    pol_noise: float = 0.0
    lmax: int | None = None
    sky: str | None = None  # path of an existing sky FITS instead of a simulation

    def __post_init__(self):
        check_choice(self.mode, ("scalar", "vector", "tensor"), "mode")


def sky_summary(sky: Sky) -> dict:
    """Plain-number description of a sky: resolution, beam, rms of T, Q, U in µK, provenance."""
    usable = np.ones(sky.npix, bool) if sky.mask is None else sky.mask
    rms = {name: float(np.sqrt(np.mean(m[usable] ** 2))) for name, m in zip("TQU", sky.maps)}
    return {
        "nside": sky.nside,
        "npix": sky.npix,
        "fwhm_arcmin": math.degrees(sky.fwhm) * 60,
        "lmax": sky.lmax,
        "usable_fraction": float(usable.mean()),
        "rms_uK": rms,
        "meta": sky.meta,
    }


def run_pipeline(config: RunConfig) -> dict:
    """Run the main job; return (and write as ``summary.json``) its summary."""
    from .io import read_sky
    from .sims import simulate_sky
    from .spectra import camb_spectra

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if config.sky is not None:
        sky = read_sky(config.sky)
        timings["read_sky"] = time.perf_counter() - t0
    else:
        lmax = config.lmax if config.lmax is not None else min(3 * config.nside - 1, 3000)
        spec = camb_spectra(config.mode, lmax=max(lmax, 2))
        timings["spectra"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        sky = simulate_sky(spec, config.nside, fwhm=math.radians(config.fwhm_arcmin / 60), rng=config.seed,
                           lmax=lmax, alpha=math.radians(config.alpha_deg), pol_noise=config.pol_noise)
        timings["simulate"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        sky.write(out / "sky.fits")
        timings["write_sky"] = time.perf_counter() - t1
    summary = {"config": asdict(config), "sky": sky_summary(sky), "timings_s": timings,
               "outputs": sorted(p.name for p in out.iterdir() if not p.name.startswith("."))}
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str))
    summary["outputs"] = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    return summary
