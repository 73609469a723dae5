"""The main job behind ``saddlestack run``: a configuration and the steps it runs.

sky (simulated by default, or read) → derivatives → critical points → oriented stacks of
T, Q, U, Qr, Ur on saddles and un-oriented stacks on hot and cold spots → FITS outputs,
figures and a JSON summary with timings in the output directory. Every file is written
atomically, so an interrupted run leaves only complete files.
"""
from __future__ import annotations

import json
import logging
import math
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ._atomic import atomic_path
from .errors import InputError, check_choice
from .sky import Sky

__all__ = ["RunConfig", "run_pipeline", "sky_summary"]

log = logging.getLogger(__name__)

STACK_FIELDS = ("T", "Q", "U", "Qr", "Ur")
# T of hot/cold-spot stacks is compared within a quarter of the patch side (1 deg of the
# default 4 deg), relative to its mean over the ring from 3/8 to 1/2 of the side (1.5-2 deg)
EXTREMUM_T_RADIUS = 0.25
EXTREMUM_T_RING = (0.375, 0.5)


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
    field: str = "T"  # the field whose critical points are stacked on
    # True critical points (Newton-refined): the theory describes them. The paper's grid
    # catalogue (refine=False) keeps ~37% minima of |grad T|^2 that are not zeros and misses
    # close pairs, which leaves its saddle stack ~9% below theory at Nside 1024, 10'.
    refine: bool = True
    size_deg: float | None = None  # patch side; default 4 deg (20 deg for tensor skies)
    npix: int = 80
    progress: bool = False

    def __post_init__(self):
        check_choice(self.mode, ("scalar", "vector", "tensor"), "mode")
        check_choice(self.field, ("T", "E"), "field")

    @property
    def patch_size(self) -> float:
        """Patch side in radians (the paper: 4° for scalar and vector skies, 20° for tensors)."""
        deg = self.size_deg if self.size_deg is not None else (20.0 if self.mode == "tensor" else 4.0)
        return math.radians(deg)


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


class _Timer:
    def __init__(self):
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, name):
        t0 = time.perf_counter()
        yield
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
        log.info("%s: %.1f s", name, self.timings[name])


def _get_sky(config: RunConfig, out: Path, timer: _Timer):
    """The sky and the spectra it was drawn from (for a sky read from a file: the fiducial
    spectra of its mode, rotated by its birefringence angle, for the theory overlays)."""
    from .io import read_sky
    from .sims import simulate_sky
    from .spectra import camb_spectra

    if config.sky is not None:
        with timer("read_sky"):
            sky = read_sky(config.sky)
        mode = sky.meta.get("mode") if sky.meta.get("mode") in ("scalar", "vector", "tensor") else "scalar"
        with timer("spectra"):
            spec = camb_spectra(mode, lmax=max(sky.lmax or 3 * sky.nside - 1, 2))
            alpha = float(sky.meta.get("alpha") or 0.0)
            spec = spec.rotated(alpha) if alpha else spec
        return sky, spec
    lmax = config.lmax if config.lmax is not None else min(3 * config.nside - 1, 3000)
    with timer("spectra"):
        spec = camb_spectra(config.mode, lmax=max(lmax, 2))
    alpha = math.radians(config.alpha_deg)
    with timer("simulate"):
        sky = simulate_sky(spec, config.nside, fwhm=math.radians(config.fwhm_arcmin / 60), rng=config.seed,
                           lmax=lmax, alpha=alpha, pol_noise=config.pol_noise)
    with timer("write_sky"):
        sky.write(out / "sky.fits")
    return sky, (spec.rotated(alpha) if alpha else spec)


def _theory(config: RunConfig, sky: Sky, rms: dict, spec, stacks: dict, out: Path) -> tuple[dict, list]:
    """Model stacks, residual χ², the Q m = 0 profile and the Fourier–Bessel spectra.

    The χ² uses the paper's diagonal covariance with σ_pix the rms of the stacked field's map
    (signal, plus noise if any): bins are treated as independent, which the beam-correlated
    sky violates, so χ²/dof and the amplitude errors are indicative, not exact.
    """
    from . import fourier_bessel as fb
    from .plots import plot_fb_power, plot_profiles, plot_stack_comparison
    from .theory import compare, model_stack

    lmax = min(sky.lmax or spec.lmax, spec.lmax)
    flat = config.patch_size <= math.radians(5.0)  # 20 deg tensor stacks need the curved-sky kernels
    results, figures = {}, []
    for kind, st in stacks.items():
        if st.n_points == 0:
            continue
        nu = {"max": dict(nu_min=0.0), "min": dict(nu_max=0.0)}.get(kind, {})
        # the pixel sampler measures bin averages: so must the model (5x5 sub-bins: < 0.05%)
        model = model_stack(spec, st.x, st.y, kind=kind, oriented=bool(st.meta.get("oriented")),
                            fields=st.fields, fwhm=sky.fwhm, flat=flat, lmax=lmax, field=config.field,
                            bin_average=5, **nu)
        sigma = {f: rms["T"] if f == "T" else math.hypot(rms["Q"], rms["U"]) / math.sqrt(2) for f in st.fields}
        fields = [f for f in st.fields if f in sigma and f in model]
        comp = compare(st, model, noise_rms=sigma, fields=fields).as_dict()
        if kind != "saddle" and "T" in fields:
            # T around nu > 0 hot spots sits on a plateau set by the sky's own large-scale power
            # (13.5 uK against the model's 10.1 on the default sky; ~8% scatter between skies,
            # which this diagonal covariance ignores): compare T within 1 deg, each image taken
            # relative to its mean over the outer ring 1.5-2 deg (for the default 4 deg patch),
            # so that the profile is tested
            r_max, ring_lo, ring_hi = (f * st.size for f in (EXTREMUM_T_RADIUS, *EXTREMUM_T_RING))
            ring = (st.radius() > ring_lo) & (st.radius() < ring_hi)
            if ring.any():
                rel = replace(st, images={"T": st["T"] - st["T"][ring].mean()})
                rel_model = {"T": model["T"] - model["T"][ring].mean()}
                comp["T"] = compare(rel, rel_model, noise_rms=sigma, r_max=r_max).as_dict()["T"]
                comp["T"].update(r_max_deg=math.degrees(r_max),
                                 relative_to_ring_deg=[math.degrees(ring_lo), math.degrees(ring_hi)],
                                 plateau_uK={"stack": float(st["T"][ring].mean()),
                                             "model": float(model["T"][ring].mean())})
        results[kind] = {"model": "flat" if flat else "curved", **comp}
        figures.append(plot_stack_comparison(st, model, out / f"stack-{kind}-model.png",
                                             fields=[f for f in ("T", "Qr", "Ur") if f in st.fields]).name)
        if kind != "saddle":
            continue
        half = 0.5 * st.size
        if "Q" in st.fields:  # paper Figure 5: the m = 0 part of Q on saddles
            r, q0 = fb.radial_profile(st["Q"], st.x, st.y, 20)
            _, q0_model = fb.radial_profile(model["Q"], st.x, st.y, 20)
            figures.append(plot_profiles(r, {"stack": q0, "theory": q0_model},
                                         out / "profile-saddle-Q-m0.png",
                                         ylabel="Q, m = 0 [µK]", title=f"Q m = 0 profile, {st.n_points} saddles").name)
            results[kind]["Q_m0_profile"] = {"r_deg": np.degrees(r).tolist(), "stack_uK": q0.tolist(),
                                             "theory_uK": q0_model.tolist()}
        spectra = {}  # paper Figure 3: <|P_nm|^2>_n against m
        images = {config.field: st[config.field]} if config.field in st.fields else {}
        if "Q" in st.fields and "U" in st.fields:
            images["Q+iU"] = st["Q"] + 1j * st["U"]
        if "Qr" in st.fields and "Ur" in st.fields:
            images["Qr+iUr"] = st["Qr"] + 1j * st["Ur"]
        for label, img in images.items():
            coef = fb.fb_transform(img, st.x, st.y, radius=half, n_max=30, m_max=8)
            power = coef.power_by_m()
            spectra[label] = (coef.m, power)
            results[kind].setdefault("fb_power_by_m", {})[label] = dict(zip(map(int, coef.m), map(float, power)))
        if spectra:
            figures.append(plot_fb_power(spectra, out / "fb-power-saddle.png").name)
    return results, figures


def run_pipeline(config: RunConfig) -> dict:
    """Run the main job; return (and write as ``summary.json``) its summary."""
    from .critical import find_critical_points
    from .derivatives import derivatives
    from .plots import plot_stack
    from .stacking import stack

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()
    sky, spec = _get_sky(config, out, timer)
    if config.field == "E" and sky.meta.get("has_pol") is False:
        raise InputError("field='E' needs a sky with polarisation")

    with timer("derivatives"):
        derivs = derivatives(sky, field=config.field)
    with timer("critical_points"):
        points = find_critical_points(sky, field=config.field, refine=config.refine, derivs=derivs)
        hot_cold = find_critical_points(sky, field=config.field, method="neighbour", derivs=derivs)
    with timer("write_points"):
        points.save(out / "points.fits")
        hot_cold.save(out / "points-neighbour.fits")

    size = config.patch_size
    fields = (config.field,) + STACK_FIELDS[1:] if config.field != "T" else STACK_FIELDS
    stacks = {}
    with timer("stacks"):
        stacks["saddle"] = stack(sky, points.select("saddle"), size=size, npix=config.npix, fields=fields,
                                 progress=config.progress)
        # Paper Appendix A: hot (cold) spots are neighbour-method maxima (minima) above
        # (below) nu = 0, stacked with random orientations.
        for kind, sel in (("max", dict(nu_min=0.0)), ("min", dict(nu_max=0.0))):
            pts = hot_cold.select(kind)
            keep = pts.nu >= sel["nu_min"] if "nu_min" in sel else pts.nu <= sel["nu_max"]
            stacks[kind] = stack(sky, pts[keep], size=size, npix=config.npix, fields=fields, oriented=False,
                                 orientation="random", rng=config.seed, progress=config.progress)
    figures = []
    with timer("write_stacks_and_figures"):
        for kind, st in stacks.items():
            st.save(out / f"stack-{kind}.fits")
            label = {"saddle": "saddles (oriented)", "max": "hot spots, ν > 0 (un-oriented)",
                     "min": "cold spots, ν < 0 (un-oriented)"}[kind]
            figures.append(plot_stack(st, out / f"stack-{kind}.png",
                                      title=f"{config.field} {label}: {st.n_points} points").name)

    with timer("theory"):
        summary_sky = sky_summary(sky)
        theory, theory_figures = _theory(config, sky, summary_sky["rms_uK"], spec, stacks, out)
    figures += theory_figures

    summary = {
        "config": asdict(config),
        "sky": summary_sky,
        "points": {"method": "gradient" + (" (refined)" if config.refine else ""), **points.counts(),
                   "euler": points.euler, "neighbour": hot_cold.counts()},
        "stacks": {kind: {"n_points": st.n_points,
                          "peak_abs_uK": {f: float(np.abs(st.images[f]).max()) for f in st.images}}
                   for kind, st in stacks.items()},
        "theory": theory,
        "figures": figures,
        "timings_s": timer.timings,
    }
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str))
    summary["outputs"] = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    return summary
