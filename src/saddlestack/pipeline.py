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
import os
import time
from contextlib import contextmanager
import dataclasses
from dataclasses import asdict, dataclass
from pathlib import Path

import healpy as hp
import numpy as np

from ._atomic import atomic_path
from .errors import InputError, check_choice
from .io import SkyFileInfo, inspect_sky_file
from .sky import Sky
from .spectra import default_lmax
from .stacking import MAX_NPIX, MAX_SIZE, MIN_NPIX, MIN_SIZE

__all__ = ["RunConfig", "ConfigError", "run_pipeline", "sky_summary", "check_simulation", "check_patch", "LIMITS"]

log = logging.getLogger(__name__)

STACK_FIELDS = ("T", "Q", "U", "Qr", "Ur")

MODES = ("scalar", "vector", "tensor")
#: Ranges of the run's numeric settings (radians for angles, µK·arcmin for the noise):
#: one table, read by RunConfig (errors in radians) and by the CLI (errors in its units).
LIMITS = {
    "nside": (1, 8192),
    "fwhm": (0.0, math.radians(20.0)),
    "alpha": (-math.pi / 2, math.pi / 2),
    "pol_noise": (0.0, 1e4),
    "seed": (0, 2**63 - 1),
    "npix": (MIN_NPIX, MAX_NPIX),
    "size": (MIN_SIZE, MAX_SIZE),
}
WHAT = {"nside": "the HEALPix Nside", "fwhm": "the beam FWHM", "alpha": "the birefringence angle",
        "pol_noise": "the polarisation noise", "seed": "the seed", "npix": "the bins per side",
        "size": "the patch side", "lmax": "the band limit", "sky": "the sky file", "out": "the output folder",
        "mode": "the mode", "field": "the field"}
#: A patch must span at least this many map pixels (healpy.nside2resol) per side.
MIN_PATCH_PIXELS = 4


class ConfigError(InputError):
    """A setting of the run outside its range. Carries the setting's name, value and bounds
    in API units (radians), so that the CLI can say it again in the units the user typed."""

    def __init__(self, param: str, value, *, lo=None, hi=None, why: str = "", message: str | None = None):
        self.param, self.value, self.lo, self.hi, self.why, self.message = param, value, lo, hi, why, message
        super().__init__(self.render(param, 1.0, "rad" if param in ANGLES else ""))

    def render(self, name: str, scale: float = 1.0, unit: str = "") -> str:
        """The message with ``name`` for the setting and its numbers multiplied by ``scale``."""
        if self.message is not None:
            return f"{name} {self.value}: {self.message}"

        def num(v):
            return f"{v * scale:.4g}{' ' + unit if unit else ''}"

        value = self.value
        shown = f"{value * scale:g}" if isinstance(value, (int, float)) and math.isfinite(value) else repr(value)
        what = WHAT.get(self.param, self.param)
        if isinstance(value, (int, float)) and not math.isfinite(value):
            rule = "must be a finite number"
        elif self.lo is not None and value < self.lo:
            rule = f"must be ≥ {num(self.lo)}"
        elif self.hi is not None and value > self.hi:
            rule = f"must be ≤ {num(self.hi)}"
        else:
            rule = "is not allowed"
        return f"{name} {shown}: {what} {rule}{self.why}"


ANGLES = ("fwhm", "alpha", "size")


def _in_range(param, value, lo, hi, *, integer=False, why=""):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(param, value, message=f"{WHAT.get(param, param)} must be a number")
    if integer and int(value) != value:
        raise ConfigError(param, value, message=f"{WHAT.get(param, param)} must be an integer")
    value = int(value) if integer else float(value)
    if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(param, value, lo=lo, hi=hi, why=why)
    return value


def check_simulation(*, nside, fwhm, alpha=0.0, pol_noise=0.0, seed=None, lmax=None) -> int:
    """Check the settings of a simulated sky against :data:`LIMITS` (radians); return nside."""
    nside = _in_range("nside", nside, *LIMITS["nside"], integer=True)
    if nside & (nside - 1):
        raise ConfigError("nside", nside, message="the HEALPix Nside must be a power of two")
    _in_range("fwhm", fwhm, *LIMITS["fwhm"])
    _in_range("alpha", alpha, *LIMITS["alpha"])
    _in_range("pol_noise", pol_noise, *LIMITS["pol_noise"])
    if seed is not None:
        _in_range("seed", seed, *LIMITS["seed"], integer=True)
    if lmax is not None:
        _in_range("lmax", lmax, 2, 3 * nside - 1, integer=True, why=f" (3·nside − 1 for nside {nside})")
    return nside


def check_patch(size, npix, nside) -> None:
    """Check a patch side (radians) and its bins against :data:`LIMITS` and the sky's pixel."""
    _in_range("npix", npix, *LIMITS["npix"], integer=True)
    pixel = hp.nside2resol(nside)
    lo = max(LIMITS["size"][0], MIN_PATCH_PIXELS * pixel)
    why = (f" (at least {MIN_PATCH_PIXELS} pixels of {math.degrees(pixel) * 60:.3g}′ at nside {nside})"
           if lo > LIMITS["size"][0] and size < lo else "")
    _in_range("size", size, lo, LIMITS["size"][1], why=why)


@dataclass(frozen=True)
class RunConfig:
    """Settings of the main job, validated on construction; the defaults are the paper's
    simulated scalar sky (Nside 1024, 10′ beam).

    Angles are in radians (``fwhm``, ``alpha``, ``size``); ``pol_noise`` is the white Q/U noise
    in µK·arcmin. ``lmax=None`` takes :func:`saddlestack.spectra.default_lmax` of the beam and
    pixel. ``sky`` is the path of a sky FITS file to use instead of a simulation (then the
    simulation settings are not used, and the file's header is checked here). ``size=None``
    is the paper's patch: 4° (20° for tensor skies).
    """

    out: str = "saddlestack-out"
    mode: str = "scalar"
    nside: int = 1024
    fwhm: float = math.radians(10.0 / 60.0)
    seed: int = 42
    alpha: float = 0.0
    pol_noise: float = 0.0
    lmax: int | None = None
    sky: str | None = None
    field: str = "T"  # the field whose critical points are stacked on
    # True critical points (Newton-refined): the theory describes them. The paper's grid
    # catalogue (refine=False) keeps ~37% minima of |grad T|^2 that are not zeros and misses
    # close pairs, which leaves its saddle stack ~9% below theory at Nside 1024, 10'.
    refine: bool = True
    size: float | None = None
    npix: int = 80
    progress: bool = False
    sky_info: SkyFileInfo | None = dataclasses.field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        check_choice(self.mode, MODES, "mode")
        check_choice(self.field, ("T", "E"), "field")
        if self.sky is not None:
            info = inspect_sky_file(self.sky)
            object.__setattr__(self, "sky_info", info)
            nside = info.nside
            if self.field == "E" and not info.has_pol:
                raise ConfigError("sky", self.sky, message="field 'E' needs a sky with polarisation; "
                                                           "this file is temperature-only")
        else:
            nside = check_simulation(nside=self.nside, fwhm=self.fwhm, alpha=self.alpha, pol_noise=self.pol_noise,
                                     seed=self.seed, lmax=self.lmax)
        check_patch(self.patch_size, self.npix, nside)
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ConfigError("out", self.out, message="exists and is not a folder")
        parent = next(p for p in (out, *out.parents) if p.exists()) if not out.exists() else out
        if not os.access(parent, os.W_OK):
            raise ConfigError("out", self.out, message=f"cannot be written ({parent} is read-only)")

    @property
    def patch_size(self) -> float:
        """Patch side in radians (the paper: 4° for scalar and vector skies, 20° for tensors)."""
        if self.size is not None:
            return self.size
        return math.radians(20.0 if self.mode == "tensor" else 4.0)

    def band_limit(self) -> tuple[int | None, str]:
        """(lmax, why) of the simulated sky; for a sky file, its own band limit."""
        if self.sky is not None:
            info = self.sky_info
            return (info.lmax, "the sky file's a_lm") if info.lmax is not None else \
                (None, "the sky file has no a_lm: maps analysed to 3·nside − 1")
        if self.lmax is not None:
            return int(self.lmax), "set explicitly"
        return default_lmax(self.fwhm, self.nside)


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
    """Wall time per step, and the step running now (named in a failure)."""

    def __init__(self):
        self.timings: dict[str, float] = {}
        self.current: str | None = None

    @contextmanager
    def __call__(self, name):
        self.current = name
        log.info("step %s ...", name)
        t0 = time.perf_counter()
        yield
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
        log.info("%s: %.1f s", name, self.timings[name])
        self.current = None


class _RunFolder:
    """The output folder of one run, made only after the configuration was validated.

    On failure it keeps the files completed so far (each written atomically) and adds a
    ``FAILED`` marker naming the step and the error; a folder this run created and had not
    yet written into is removed instead, so a failed run never leaves an empty folder.
    """

    MARKER = "FAILED"

    def __init__(self, path):
        self.path = Path(path)
        self.created = False

    def open(self) -> Path:
        if not self.path.exists():
            self.path.mkdir(parents=True)
            self.created = True
        (self.path / self.MARKER).unlink(missing_ok=True)  # from an earlier failed run here
        return self.path

    def fail(self, step: str | None, exc: BaseException) -> None:
        done = [p for p in self.path.iterdir() if not p.name.startswith(".")] if self.path.is_dir() else []
        if self.created and not done:
            self.path.rmdir()
            return
        text = json.dumps({"step": step, "error": type(exc).__name__, "message": str(exc),
                           "completed": sorted(p.name for p in done)}, indent=2)
        with atomic_path(self.path / self.MARKER) as tmp:
            tmp.write_text(text + "\n")


def _get_sky(config: RunConfig, out: Path, timer: _Timer):
    """The sky and the spectra it was drawn from (for a sky read from a file: the fiducial
    spectra of its mode, rotated by its birefringence angle, for the theory overlays)."""
    from .io import read_sky
    from .sims import simulate_sky
    from .spectra import camb_spectra

    if config.sky is not None:
        with timer("read_sky"):
            sky = read_sky(config.sky)
        mode = sky.meta.get("mode") if sky.meta.get("mode") in MODES else "scalar"
        with timer("spectra"):
            spec = camb_spectra(mode, lmax=max(sky.lmax or 3 * sky.nside - 1, 2))
            alpha = float(sky.meta.get("alpha") or 0.0)
            spec = spec.rotated(alpha) if alpha else spec
        return sky, spec
    lmax, _ = config.band_limit()
    with timer("spectra"):
        spec = camb_spectra(config.mode, lmax=max(lmax, 2))
    with timer("simulate"):
        sky = simulate_sky(spec, config.nside, fwhm=config.fwhm, rng=config.seed, lmax=lmax, alpha=config.alpha,
                           pol_noise=config.pol_noise)
    with timer("write_sky"):
        sky.write(out / "sky.fits")
    return sky, (spec.rotated(config.alpha) if config.alpha else spec)


def _theory(config: RunConfig, sky: Sky, rms: dict, spec, stacks: dict, out: Path) -> tuple[dict, list]:
    """Model stacks, residual χ², the Q m = 0 profile and the Fourier–Bessel spectra.

    The analysis (model settings, σ, the hot/cold-spot T plateau) is
    :func:`saddlestack.theory.compare_stack`; here only its calls, the figures and the
    summary numbers. ``rms`` is the sky's map rms (µK), from which it takes σ per pixel.
    """
    from . import fourier_bessel as fb
    from .plots import plot_fb_power, plot_profiles, plot_stack_comparison
    from .theory import SPOT_THRESHOLDS, compare_stack

    results, figures = {}, []
    for kind, st in stacks.items():
        if st.n_points == 0:
            continue
        analysis = compare_stack(st, spec, sky, map_rms=rms, **SPOT_THRESHOLDS.get(kind, {}))
        model = analysis.model
        results[kind] = analysis.as_dict()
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


def _readable(summary: dict) -> dict:
    """Amplitudes that could not be fitted become ``None`` with a reason; no NaN reaches JSON."""
    def clean(obj):
        if isinstance(obj, dict):
            amp = obj.get("amplitude", 0.0)
            obj = {k: clean(v) for k, v in obj.items()}
            if amp is None or not math.isfinite(amp):  # compare() gives NaN when the model is zero
                obj.update(amplitude=None, amplitude_error=None,
                           not_fitted="no points" if amp is None else "the model is zero")
            return obj
        if isinstance(obj, list):
            return [clean(v) for v in obj]
        if isinstance(obj, float) and not math.isfinite(obj):
            return None
        return obj

    return clean(summary)


def run_pipeline(config: RunConfig) -> dict:
    """Run the main job; return (and write as ``summary.json``) its summary.

    The folder ``config.out`` is created only now (``config`` was validated when it was
    made). If a step fails, the files completed so far stay, with a ``FAILED`` marker that
    names the step and the error, and the exception propagates (its ``step`` attribute
    names the step).
    """
    folder = _RunFolder(config.out)
    out = folder.open()
    timer = _Timer()
    try:
        summary = _run_steps(config, out, timer)
    except BaseException as exc:
        exc.step = timer.current
        folder.fail(timer.current, exc)
        raise
    summary["outputs"] = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    return summary


def _run_steps(config: RunConfig, out: Path, timer: _Timer) -> dict:
    from .critical import find_critical_points
    from .hessian import derivatives
    from .plots import plot_stack
    from .theory import SPOT_THRESHOLDS
    from .stacking import stack

    sky, spec = _get_sky(config, out, timer)
    lmax, lmax_why = config.band_limit()
    if config.field == "E" and not sky.has_polarization:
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
        for kind in ("max", "min"):
            pts = hot_cold.select(kind)
            cut = SPOT_THRESHOLDS[kind]
            keep = (pts.nu >= cut.get("nu_min", -np.inf)) & (pts.nu <= cut.get("nu_max", np.inf))
            stacks[kind] = stack(sky, pts[keep], size=size, npix=config.npix, fields=fields,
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

    config_dict = {k: v for k, v in asdict(config).items() if k != "sky_info"}
    summary = {
        "config": config_dict,
        "units": {"fwhm": "rad", "alpha": "rad", "size": "rad", "pol_noise": "uK arcmin"},
        "band_limit": {"lmax": sky.lmax if sky.lmax is not None else lmax, "why": lmax_why},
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
    summary = _readable(summary)
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str, allow_nan=False))
    return summary
