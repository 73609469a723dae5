"""The main job behind ``saddlestack run``: a configuration and the steps it runs.

sky (simulated by default, a saddlestack sky file, or a Planck/healpy map with a mask) →
a_ℓm (stored, or a least-squares analysis, :func:`saddlestack.sims.analyse`) → derivatives →
critical points (exact, and the neighbour method's hot/cold spots) → oriented stacks of
T, Q, U, Qr, Ur on saddles, un-oriented stacks on maxima and minima → theory comparisons
(compressed profiles with a jackknife covariance) → FITS outputs, figures and a JSON summary
with timings in the output directory. Every file is written atomically, so an interrupted
run leaves only complete files.

Masked skies. The maps are analysed as stored (masked pixels keep their values; bad ones are
zero), so the a_ℓm, derivatives and E/B are those of the whole map. A critical point is kept
when its pixel is usable and no masked pixel centre lies within ``mask_margin`` (default half
the beam FWHM: inside it a masked pixel carries more than half the beam's peak weight in the
value at the point). Stacks skip masked samples, so their ``hits`` — and the comparison —
use the masked patch coverage. E and B on a masked sky are those of the map as stored, not
pure E/B: where the masked pixels hold foregrounds, E near the mask carries their E part.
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

import numpy as np

from . import _healpix as hpx
from ._atomic import atomic_path
from .errors import InputError, check_choice
from .io import PLANCK_NATIVE_FWHM, MapFileInfo, SkyFileInfo, inspect_map_file, inspect_sky_file, write_sky
from .sky import Sky
from .spectra import default_lmax
from .stacking import MAX_NPIX, MAX_SIZE, MIN_NPIX, MIN_SIZE

__all__ = ["RunConfig", "ConfigError", "run_pipeline", "sky_summary", "check_simulation", "check_patch", "LIMITS"]

log = logging.getLogger(__name__)

STACK_FIELDS = ("T", "Q", "U", "Qr", "Ur")

MODES = ("scalar", "vector", "tensor")
#: Relative accuracy of the run's analysis of maps given without a_ℓm (:func:`saddlestack.sims.analyse`).
#: Measured on a sky with power to 3 nside at Nside 512 (20′, seed 7), against the catalogue of a
#: 1e-12 analysis: 1e-7 (7 iterations, a_ℓm within 1.8e-8) and even 1e-5 (4) find the same 146,632
#: points, moved by at most 2e-4 and 6e-3 pixel. 1e-7 is also the precision of a float32 map file.
RUN_ANALYSIS_EPSILON = 1e-7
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
    "native_fwhm": (0.0, math.radians(20.0)),
    "map_fwhm": (0.0, math.radians(20.0)),
    "mask_margin": (0.0, math.radians(5.0)),
    "min_patch_usable": (0.0, 1.0),
    "nbins": (3, 40),
    "covariance_sims": (4, 100000),
    "workers": (0, 256),
}
UNITS = ("K_CMB", "mK_CMB", "uK_CMB")
WHAT = {"nside": "the HEALPix Nside", "fwhm": "the beam FWHM", "alpha": "the birefringence angle",
        "pol_noise": "the polarisation noise", "seed": "the seed", "npix": "the bins per side",
        "size": "the patch side", "lmax": "the band limit", "sky": "the sky file", "out": "the output folder",
        "mode": "the mode", "field": "the field", "map": "the map file", "mask": "the mask file",
        "unit": "the map unit", "native_fwhm": "the native beam FWHM of the map",
        "map_fwhm": "the target beam FWHM", "mask_margin": "the mask margin",
        "min_patch_usable": "the usable fraction of a patch", "nbins": "the radial bins of the profiles",
        "covariance_sims": "the simulations for the profiles' covariance",
        "workers": "the worker processes for the simulations"}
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
            value = self.value
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                value = f"{value * scale:g}"
            return f"{name} {value}: {self.message}"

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


ANGLES = ("fwhm", "alpha", "size", "native_fwhm", "map_fwhm", "mask_margin")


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
        from .spectra import MAX_LMAX

        hi = min(3 * nside - 1, MAX_LMAX)
        _in_range("lmax", lmax, 2, hi, integer=True,
                  why=f" (3·nside − 1 for nside {nside})" if hi == 3 * nside - 1 else " (the CAMB spectra's highest ℓ)")
    return nside


def check_patch(size, npix, nside) -> None:
    """Check a patch side (radians) and its bins against :data:`LIMITS` and the sky's pixel."""
    _in_range("npix", npix, *LIMITS["npix"], integer=True)
    pixel = hpx.nside2resol(nside)
    lo = max(LIMITS["size"][0], MIN_PATCH_PIXELS * pixel)
    why = (f" (at least {MIN_PATCH_PIXELS} pixels of {math.degrees(pixel) * 60:.3g}′ at nside {nside})"
           if lo > LIMITS["size"][0] and size < lo else "")
    _in_range("size", size, lo, LIMITS["size"][1], why=why)


@dataclass(frozen=True)
class RunConfig:
    """Settings of the main job, validated on construction; the defaults are the paper's
    simulated scalar sky (Nside 1024, 10′ beam).

    Angles are in radians (``fwhm``, ``alpha``, ``size``, ``native_fwhm``, ``map_fwhm``,
    ``mask_margin``); ``pol_noise`` is the white Q/U noise in µK·arcmin. ``lmax=None`` takes
    :func:`saddlestack.spectra.default_lmax` of the beam and pixel. ``size=None`` is the
    paper's patch: 4° (20° for tensor skies).

    Instead of a simulation: ``sky``, a saddlestack sky file, or ``map``, a Planck PR3 CMB
    product or any healpy IQU file read by :func:`saddlestack.read_planck` (``unit`` when its
    TUNIT is missing, ``native_fwhm`` its beam, ``map_fwhm`` a larger total beam to re-smooth
    to, None to keep the native one). ``mask`` (either) is a HEALPix mask file of the same
    Nside (1 = usable). Their headers are checked here, before any work. ``mask_margin``
    (None: half the beam FWHM) and ``min_patch_usable`` set which points a masked sky keeps
    (module docstring). ``nbins`` radial bins per compared profile (None: min(8, npix // 2)).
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
    map: str | None = None
    mask: str | None = None
    unit: str | None = None
    native_fwhm: float = PLANCK_NATIVE_FWHM
    map_fwhm: float | None = None
    mask_margin: float | None = None
    min_patch_usable: float | None = None
    nbins: int | None = None
    covariance_sims: int | None = None
    workers: int = 0
    # The paper's Appendix A stacks on the neighbour-method hot and cold spots (pixels above or
    # below their 8 neighbours): a comparison with the paper, not an input of the theory, so
    # off by default (``saddlestack reproduce`` draws them). Their catalogue is always written.
    neighbour_stacks: bool = False
    sky_info: SkyFileInfo | MapFileInfo | None = dataclasses.field(default=None, init=False, repr=False,
                                                                   compare=False)

    def __post_init__(self):
        check_choice(self.mode, MODES, "mode")
        check_choice(self.field, ("T", "E"), "field")
        if self.sky is not None and self.map is not None:
            raise ConfigError("map", self.map, message="give a sky file or a map, not both")
        for name in ("mask_margin", "min_patch_usable", "map_fwhm"):
            if getattr(self, name) is not None:
                _in_range(name, getattr(self, name), *LIMITS[name])
        if self.nbins is not None:
            _in_range("nbins", self.nbins, *LIMITS["nbins"], integer=True)
        _in_range("workers", self.workers, *LIMITS["workers"], integer=True)
        if self.covariance_sims is not None:
            _in_range("covariance_sims", self.covariance_sims, *LIMITS["covariance_sims"], integer=True)
            if self.sky is not None or self.map is not None or self.field != "T":
                raise ConfigError("covariance_sims", self.covariance_sims,
                                  message="simulated covariances are made for the simulated sky of T critical "
                                          "points only (not yet for a sky file, a map or field E)")
        if self.map is None:
            for name, default in (("unit", None), ("map_fwhm", None), ("native_fwhm", PLANCK_NATIVE_FWHM)):
                if getattr(self, name) != default:
                    raise ConfigError(name, getattr(self, name), message="only applies to a map (map=)")
        if self.mask is not None and self.sky is None and self.map is None:
            raise ConfigError("mask", self.mask, message="a mask needs a sky file or a map to apply to")
        if self.map is not None:
            if self.unit is not None and self.unit not in UNITS:
                raise ConfigError("unit", self.unit, message=f"the map unit must be one of {', '.join(UNITS)}")
            native = _in_range("native_fwhm", self.native_fwhm, *LIMITS["native_fwhm"])
            if native <= 0:
                raise ConfigError("native_fwhm", native, lo=0.0, message="the native beam FWHM must be > 0")
            if self.map_fwhm is not None and self.map_fwhm < native * (1 - 1e-12):
                raise ConfigError("map_fwhm", self.map_fwhm, lo=native,
                                  why=" (the native beam: a map cannot be deconvolved)")
            info = inspect_map_file(self.map, unit=self.unit, mask=self.mask)
            has_pol = info.has_pol
        elif self.sky is not None:
            info = inspect_sky_file(self.sky)
            has_pol = info.has_pol
            if self.mask is not None:
                from .io import inspect_mask_nside

                inspect_mask_nside(self.mask, info.nside, self.sky)
        else:
            info, has_pol = None, True
        object.__setattr__(self, "sky_info", info)
        if info is not None:
            nside = info.nside
            if self.field == "E" and not has_pol:
                raise ConfigError("map" if self.map else "sky", self.map or self.sky,
                                  message="field 'E' needs a sky with polarisation; this file is temperature-only")
        else:
            nside = check_simulation(nside=self.nside, fwhm=self.fwhm, alpha=self.alpha, pol_noise=self.pol_noise,
                                     seed=self.seed, lmax=self.lmax)
        check_patch(self.patch_size, self.npix, nside)
        if self.nbins is not None and self.nbins > self.npix // 2:
            raise ConfigError("nbins", self.nbins, hi=self.npix // 2, why=f" (half the {self.npix} bins per side)")
        if self.covariance_sims is not None and self.covariance_sims < self.profile_bins + 3:
            raise ConfigError("covariance_sims", self.covariance_sims, lo=self.profile_bins + 3,
                              why=f" (a covariance of {self.profile_bins}-bin profiles needs more than "
                                  f"{self.profile_bins + 2} simulations)")
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ConfigError("out", self.out, message="exists and is not a folder")
        parent = next(p for p in (out, *out.parents) if p.exists()) if not out.exists() else out
        if not os.access(parent, os.W_OK):
            raise ConfigError("out", self.out, message=f"cannot be written ({parent} is read-only)")

    @property
    def profile_bins(self) -> int:
        """Radial bins of the compared profiles: ``nbins``, or min(8, npix/2)."""
        return self.nbins if self.nbins is not None else min(8, self.npix // 2)

    @property
    def patch_size(self) -> float:
        """Patch side in radians (the paper: 4° for scalar and vector skies, 20° for tensors)."""
        if self.size is not None:
            return self.size
        return math.radians(20.0 if self.mode == "tensor" else 4.0)

    def band_limit(self) -> tuple[int | None, str]:
        """(lmax, why) of the simulated sky; for a sky or map file, its own band limit (None:
        analysed to ``floor(2.5 nside)``, :data:`saddlestack.sims.ANALYSIS_LMAX_PER_NSIDE`)."""
        from .sims import ANALYSIS_LMAX_PER_NSIDE

        if self.sky is not None or self.map is not None:
            info = self.sky_info
            cap = int(ANALYSIS_LMAX_PER_NSIDE * info.nside)
            if self.map is not None and self.map_fwhm is not None:
                lmax, _ = default_lmax(self.map_fwhm, info.nside)
                return min(lmax, cap), (f"re-smoothed to {math.degrees(self.map_fwhm) * 60:.3g}′ up to "
                                        f"min(beam limit {lmax}, 2.5·nside = {cap})")
            if getattr(info, "lmax", None) is not None:
                return info.lmax, "the sky file's a_lm"
            return cap, (f"the file has no a_lm: maps analysed (least squares, sims.analyse) to 2.5·nside = {cap}, "
                         "the highest band limit at which that is well conditioned")
        if self.lmax is not None:
            return int(self.lmax), "set explicitly"
        return default_lmax(self.fwhm, self.nside)


def sky_summary(sky: Sky) -> dict:
    """Plain-number description of a sky: resolution, beam, rms of T, Q, U in µK, provenance."""
    def rms(m):  # a dot product: no copy of an unmasked map (the mean of m[all True] ** 2 took 0.38 s at Nside 1024)
        v = m if sky.mask is None else m[sky.mask]
        return float(np.sqrt(np.dot(v, v) / v.size)) if v.size else math.nan

    return {
        "nside": sky.nside,
        "npix": sky.npix,
        "fwhm_arcmin": math.degrees(sky.fwhm) * 60,
        "lmax": sky.lmax,
        "usable_fraction": 1.0 if sky.mask is None else float(np.mean(sky.mask)),
        "rms_uK": {name: rms(m) for name, m in zip("TQU", sky.maps)},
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


class _Background:
    """Work off the critical path (file writes; the neighbour-method stacks beside the
    refinement, here and in ``saddlestack birefringence``): each job runs in its own thread;
    :meth:`wait` joins them all, raising the first error, and records each job's own duration
    in ``timings[name + "_background"]``. It takes a core from the steps it overlaps: at Nside
    1024 the sky's write takes 5.3 s beside the derivatives (2.7 s alone) and slows them by
    1.4 s, a net 1.3 s off the run."""

    def __init__(self, timer: "_Timer"):
        self.timer = timer
        self.jobs: list = []

    def submit(self, name: str, fn, *args, share=None) -> None:
        """Run ``fn(*args)`` in a new thread. ``share``: a function that another thread may call
        to take part in the job's work, returning when the job is done (:meth:`share`)."""
        import threading

        box: dict = {"share": share}

        def work():
            t0 = time.perf_counter()
            try:
                fn(*args)
            except BaseException as exc:  # re-raised by wait()
                box["error"] = exc
            box["seconds"] = time.perf_counter() - t0

        thread = threading.Thread(target=work, name=f"saddlestack-{name}", daemon=False)
        thread.start()
        self.jobs.append((name, thread, box))

    def has(self, name: str) -> bool:
        return any(n == name for n, _, _ in self.jobs)

    def future(self, name: str):
        """A function that waits for the job ``name`` (from any thread) and raises its error."""
        (thread, box), = [(t, b) for n, t, b in self.jobs if n == name]

        def result() -> None:
            thread.join()
            if "error" in box:
                raise box["error"]

        return result

    def running(self, name: str) -> bool:
        """True while the job ``name`` is still at work."""
        return any(n == name and t.is_alive() for n, t, _ in self.jobs)

    def share(self, name: str) -> None:
        """Take part, in this thread, in the work of the job ``name`` while it runs (if it was
        submitted with a ``share`` function); returns when the job's work is done."""
        for n, thread, box in self.jobs:
            if n == name and thread.is_alive() and box.get("share") is not None:
                box["share"]()

    def wait_for(self, name: str) -> None:
        """Wait for the job ``name`` alone (booked as the step ``name``), raising its error."""
        mine = [job for job in self.jobs if job[0] == name]
        self.jobs = [job for job in self.jobs if job[0] != name]
        self._join(mine)

    def wait(self) -> None:
        jobs, self.jobs = self.jobs, []
        self._join(jobs)

    def _join(self, jobs) -> None:
        error = None
        for name, thread, box in jobs:
            with self.timer(name):  # the time the run waits for it
                thread.join()
            self.timer.timings[f"{name}_background"] = box.get("seconds", 0.0)
            error = error or box.get("error")
        if error is not None:
            raise error


def _idle_priority(fn, *args) -> None:
    """``fn(*args)`` in this thread at the lowest priority (Linux: a thread's own niceness): work
    beside a step of parallel kernels should take only the CPU they leave. At equal priority
    it slows them by all it takes, since each parallel loop waits for its slowest thread: the
    Q, U synthesis on two threads beside the search at Nside 1024 took 4.6 s and made the
    search 4.7 s longer (three runs); at this priority the search took as long as without it."""
    import threading

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):
        pass
    fn(*args)


def _after(wait, fn, *args) -> None:
    """``fn(*args)`` once ``wait()`` has returned (a background job that needs another's result)."""
    wait()
    fn(*args)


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


def simulate_with_derivatives(spectra, nside: int, *, fwhm: float, rng=None, lmax: int | None = None,
                              alpha: float = 0.0, pol_noise: float = 0.0, nthreads: int | None = None,
                              timer: "_Timer | None" = None, defer_polarization: bool = False):
    """``simulate_sky(...)`` and ``derivatives(sky)`` (field T) at one spin-0 synthesis fewer: the
    T map is the value row of the derivative transforms, which is the same map bit for bit
    (:mod:`saddlestack._legendre`). Returns (Sky, Derivatives); their T maps share memory.
    ``timer``: a run's :class:`_Timer`, to book the steps "simulate" and "derivatives".

    ``defer_polarization``: return (Sky, Derivatives, fill) with the sky's Q, U rows still zero;
    ``fill()`` synthesises them in place (the same maps bit for bit: the same ducc0 call), for a
    caller that runs it beside the work that needs T alone (:func:`_get_sky`)."""
    from contextlib import nullcontext

    from .hessian import derivatives
    from .sims import simulate_alm, sky_from_alm

    step = timer if timer is not None else (lambda name: nullcontext())
    with step("simulate"):
        alm, meta = simulate_alm(spectra, nside, fwhm=fwhm, rng=rng, lmax=lmax, alpha=alpha, pol_noise=pol_noise)
    with step("derivatives"):
        derivs = derivatives(alm[0], nside, nthreads=nthreads)
    if defer_polarization:
        from .sims import polarization_later

        sky, fill = polarization_later(alm, nside, fwhm=fwhm, meta=meta, t_map=derivs.value, nthreads=1)
        return sky, dataclasses.replace(derivs, value=sky.maps[0], field="T"), fill
    with step("simulate"):
        sky = sky_from_alm(alm, nside, fwhm=fwhm, meta=meta, t_map=derivs.value, nthreads=nthreads)
    return sky, dataclasses.replace(derivs, value=sky.maps[0], field="T")


def _get_sky(config: RunConfig, out: Path, timer: _Timer, background: _Background):
    """The sky (with a_ℓm: stored, or from :func:`saddlestack.sims.analyse`), the spectra for
    the theory (a file's: the fiducial spectra of its mode, rotated by its birefringence angle),
    a provenance dict (the analysis record, a unit warning), for a simulated sky searched
    in T its derivatives (their value row is its T map: :func:`simulate_with_derivatives`;
    else None), and for maps with polarisation but no a_ℓm the a_ℓm of the search (searched in
    T: T analysed, E and B rows zero; in E: E and B analysed from Q, U, T's row zero; else None:
    the sky's own)."""
    from .io import read_mask, read_planck, read_sky
    from .sims import analyse, simulate_sky
    from .spectra import camb_spectra

    provenance = {}
    if config.sky is None and config.map is None:
        lmax, _ = config.band_limit()
        with timer("spectra"):
            spec = camb_spectra(config.mode, lmax=max(lmax, 2))
        kw = dict(fwhm=config.fwhm, rng=config.seed, lmax=lmax, alpha=config.alpha, pol_noise=config.pol_noise)
        derivs = None
        if config.field == "T" and not config.neighbour_stacks:  # the derivative transforms give the T map too
            # and the search in T needs no Q, U: they are synthesised beside it, on the CPU its
            # serial parts leave idle, and the run waits for them after it (_run_steps)
            sky, derivs, fill = simulate_with_derivatives(spec, config.nside, timer=timer, defer_polarization=True,
                                                          **kw)
            background.submit("polarization", _idle_priority, fill, share=fill)
            # the sky's file after them, at idle priority too: at normal priority its write ran
            # beside the stacks, which seemed to cost them 0.5-1 s (35.0-36.4 s in three runs,
            # 34.3-34.7 s in two at idle priority: within the machine's noise, but no worse)
            background.submit("write_sky", _idle_priority, _after, background.future("polarization"), write_sky, sky,
                              out / "sky.fits")
        elif config.field == "T":  # (the neighbour-method stacks run beside the search: they need Q, U)
            sky, derivs = simulate_with_derivatives(spec, config.nside, timer=timer, **kw)
            background.submit("write_sky", write_sky, sky, out / "sky.fits")
        else:
            with timer("simulate"):
                sky = simulate_sky(spec, config.nside, **kw)
            # the seed reproduces the sky: the later steps need not wait for its file
            background.submit("write_sky", write_sky, sky, out / "sky.fits")
        return sky, (spec.rotated(config.alpha) if config.alpha else spec), provenance, derivs, None
    lmax, _ = config.band_limit()
    if config.map is not None:
        with timer("read_map"):
            resmooth = config.map_fwhm is not None
            sky = read_planck(config.map, fwhm=config.map_fwhm, mask=config.mask, native_fwhm=config.native_fwhm,
                              unit=config.unit, lmax=lmax if resmooth else None,
                              epsilon=RUN_ANALYSIS_EPSILON if resmooth else None)
        if "unit_warning" in sky.meta:
            provenance["unit_warning"] = sky.meta["unit_warning"]
        if "analysis" in sky.meta:
            provenance["analysis"] = sky.meta["analysis"]
    else:
        with timer("read_sky"):
            sky = read_sky(config.sky)
            if config.mask is not None:
                user = read_mask(config.mask, sky.nside)
                sky = sky.with_mask(user if sky.mask is None else sky.mask & user)
    search_alm = None
    if sky.alm is None:
        # A search in T needs only T's a_lm: the stacks are of the pixel maps. Analysing Q, U too
        # would cost twice as much again (a spin-2 iteration takes ~2x a spin-0 one). A search in
        # E needs E and B (Q, U) alone: the T analysis would be a third of the work, unused.
        t_only = config.field == "T" or not sky.has_polarization
        pol_only = config.field == "E" and sky.has_polarization
        with timer("analysis"):
            rows = sky.maps[:1] if t_only else sky.maps[1:] if pol_only else sky.maps
            alm, info = analyse(rows, lmax, epsilon=RUN_ANALYSIS_EPSILON)
            alm = np.atleast_2d(alm)
            blank = np.zeros((3 - alm.shape[0], alm.shape[-1]), complex)
            alm = np.vstack([alm, blank] if t_only else [blank, alm])
        if (t_only and sky.has_polarization) or pol_only:
            info["fields"] = ("T only (the search is in T; the stacks use the Q, U maps)" if t_only else
                              "E, B only, from Q, U (the search and the E stacks are in E)")
            search_alm = alm  # for the search alone: its other rows are not the sky's
        else:
            sky = dataclasses.replace(sky, alm=alm, meta=dict(sky.meta, analysis=info))
        provenance["analysis"] = info
        from .report import analysis_text

        log.info("analysed the maps to lmax %d: %s", info["lmax"], analysis_text(info))
    mode = sky.meta.get("mode") if sky.meta.get("mode") in MODES else "scalar"
    with timer("spectra"):
        spec = camb_spectra(mode, lmax=max(lmax if sky.lmax is None else sky.lmax, 2))
        alpha = float(sky.meta.get("alpha") or 0.0)
        spec = spec.rotated(alpha) if alpha else spec
    return sky, spec, provenance, None, search_alm


def _mask_rule(points, usable, margin: float, sigma: float, nside: int):
    """Points of an unmasked search kept on a masked sky: pixel usable and no masked pixel
    centre within ``margin`` (radians); ν renormalised by σ over the usable sky."""
    from scipy.spatial import cKDTree

    n_before = len(points)
    keep = usable[points.pix]
    masked = np.flatnonzero(~usable)
    if margin > 0 and masked.size and len(points):
        import ducc0

        # only masked pixels with a usable neighbour can be the nearest to a usable point
        from .threads import n_threads

        nb = ducc0.healpix.Healpix_Base(nside, "RING").neighbors(masked, nthreads=n_threads())
        edge = masked[np.any(np.where(nb >= 0, usable[np.maximum(nb, 0)], False), axis=1)]
        chord, _ = cKDTree(np.transpose(hpx.pix2vec(nside, edge))).query(hpx.ang2vec(points.theta, points.phi),
                                                                        workers=n_threads())
        keep &= 2 * np.arcsin(np.minimum(chord / 2, 1.0)) >= margin
    meta = dict(points.meta, sigma=sigma, masked=True, mask_rule=f"pixel usable, no masked pixel within "
                f"{math.degrees(margin) * 60:.3g} arcmin", mask_margin=margin)
    points = dataclasses.replace(points, nu=points.value / sigma, meta=meta)[keep]
    return points, {"before_mask": n_before, "kept": int(keep.sum())}


def _completeness(points, usable) -> str | None:
    """A sentence when a full-sky catalogue misses points (Euler characteristic ≠ 2), else None.

    Missing points are mostly one of a close saddle–extremum pair with small |det H|, so the
    catalogue over-represents sharp points and the stacks come out above the theory: measured
    A ≈ 1.02–1.03 and profile χ²/dof 3–4 at Nside 128 with a 30′ beam (Euler −1217), against
    A within 0.007 of 1 and χ²/dof 0.78–1.18 at 90′ (Euler −25), over 30 skies
    (benchmarks/check_profile_chi2.py).
    """
    if usable is not None or not len(points):
        return None
    missing = abs(points.euler - 2)
    if missing <= max(20, 0.001 * len(points)):
        return None
    return (f"the catalogue is incomplete: N_max + N_min - N_saddle = {points.euler}, not 2, so at least "
            f"{missing} points ({missing / len(points):.1%}) are missing, mostly close saddle-extremum pairs of "
            "small |det H| (a beam of under ~3 pixels); the stacks then sit a few per cent above the theory "
            "and their profile chi2/dof above 1 measures that, not the model")


def _theory(config: RunConfig, sky: Sky, rms: dict, spec, stacks: dict, regions: dict, out: Path, jobs,
            simulated: dict | None = None) -> dict:
    """Model stacks, their χ² (compressed profiles, jackknife covariance; and the images with
    the diagonal σ²/hits), the Q m = 0 profile and the Fourier–Bessel spectra.

    The model is :func:`saddlestack.theory.compare_stack` of each stack of exact critical points;
    the neighbour-method hot/cold spots (paper App. A) are not the critical points the theory
    describes and are not compared. ``rms`` is the sky's map rms (µK). The figures go to
    ``jobs`` (:class:`saddlestack._figures.FigureJobs`). ``simulated`` (kind -> (N, D) profile
    vectors of simulated skies, :func:`_simulated_profiles`) replaces the jackknife covariance
    of the profiles; the jackknife result is then kept as ``profiles_jackknife``.
    """
    from . import fourier_bessel as fb
    from .theory import SPOT_THRESHOLDS, compare_stack
    from .theory.compare import compare_profiles

    results = {}
    for kind, st in stacks.items():
        if kind.endswith("-neighbour"):
            results[kind] = {"not_compared": "neighbour-method extrema (pixels above/below their 8 neighbours) are "
                                             "not the critical points of the band-limited field the theory describes; "
                                             "kept for the paper's Appendix A figure"}
            continue
        if st.n_points == 0:
            continue
        analysis = compare_stack(st, spec, sky, map_rms=rms, **SPOT_THRESHOLDS.get(kind, {}))
        model = analysis.model
        results[kind] = {"images_diagonal": analysis.as_dict()}
        try:
            nbins = config.profile_bins
            prof = compare_profiles(st, model, regions[kind], nbins=nbins)
            if simulated is not None and kind in simulated:
                results[kind]["profiles_jackknife"] = prof.as_dict()
                prof = compare_profiles(st, model, None, nbins=nbins, simulated=simulated[kind])
            results[kind]["profiles"] = prof.as_dict()
        except InputError as exc:  # too few regions with points (a small unmasked patch)
            results[kind]["profiles"] = {"not_compared": str(exc)}
        jobs.submit("plot_stack_comparison", st, model, out / f"stack-{kind}-model.png",
                    fields=[f for f in (config.field, "Qr", "Ur") if f in st.fields])
        if kind != "saddle":
            continue
        half = 0.5 * st.size
        if "Q" in st.fields:  # paper Figure 5: the m = 0 part of Q on saddles
            r, q0 = fb.radial_profile(st["Q"], st.x, st.y, 20)
            _, q0_model = fb.radial_profile(model["Q"], st.x, st.y, 20)
            jobs.submit("plot_profiles", r, {"stack": q0, "theory": q0_model}, out / "profile-saddle-Q-m0.png",
                        ylabel="Q, m = 0 [µK]", title=f"Q m = 0 profile, {st.n_points:,} saddles")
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
            jobs.submit("plot_fb_power", spectra, out / "fb-power-saddle.png", n_points=st.n_points)
    return results


def _simulated_profiles(config: RunConfig, fields) -> tuple[dict, dict]:
    """The run's profile data vectors on ``config.covariance_sims`` simulated skies of its own
    settings (saddles, and maxima ν > 0 and minima ν < 0 as stacked here), through the
    ensemble runner in ``OUT/sims`` (resumable; ``config.workers`` processes). Returns
    kind -> (N, D) arrays and a provenance dict."""
    from . import ensemble

    lmax, _ = config.band_limit()
    task = ensemble.StackTask(mode=config.mode, nside=config.nside, fwhm=config.fwhm, alpha=config.alpha,
                              pol_noise=config.pol_noise, lmax=lmax, kinds=("saddle", "max", "min"),
                              fields=tuple(fields), size=config.patch_size, npix=config.npix, refine=config.refine,
                              nbins=config.profile_bins, reductions=("run_profiles",), spots=True)
    folder = Path(config.out) / "sims"
    seeds = ensemble.spawn_seeds(config.seed, config.covariance_sims)
    result = ensemble.run(task, seeds, executor=config.workers or None, out_dir=folder, progress=config.progress)
    vectors = {kind: ensemble.collect(folder, config.covariance_sims, prefix=f"profile/{kind}/")
               for kind in task.kinds}
    info = {"n_sims": config.covariance_sims, "folder": "sims", "root_seed": config.seed,
            "computed": len(result.meta.get("computed", [])), "reused": len(result.meta.get("reused", [])),
            "what": "the same settings as this run's sky, other seeds (SeedSequence(seed).spawn(n))"}
    return vectors, info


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
    from . import _compile_ahead
    from ._figures import figure_jobs
    from .threads import n_threads

    folder = _RunFolder(config.out)
    out = folder.open()
    timer = _Timer()
    background = _Background(timer)
    # figures in worker processes, started now (or by the command line, before its imports):
    # they import matplotlib while the steps run
    jobs = figure_jobs(2 if n_threads() >= 2 else 1)
    # on a cold numba cache (a first run), the stack kernel compiles in a second process meanwhile
    _compile_ahead.start()
    try:
        summary = _run_steps(config, out, timer, background, jobs)
        with timer("report"):
            from .report import write_run_report

            write_run_report(summary, out)
    except BaseException as exc:
        exc.step = timer.current
        try:  # let a background write finish (atomically) before the folder is marked
            background.wait()
        except BaseException:
            pass
        folder.fail(exc.step, exc)
        raise
    finally:
        jobs.close()
    summary["outputs"] = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    with atomic_path(out / "summary.json") as tmp:  # again, now listing every output (itself included)
        tmp.write_text(json.dumps(summary, indent=2, default=str, allow_nan=False))
    return summary


def _run_steps(config: RunConfig, out: Path, timer: _Timer, background: _Background, jobs) -> dict:
    """The steps of :func:`run_pipeline`; files written in ``background`` threads, figures drawn
    by ``jobs`` (:class:`saddlestack._figures.FigureJobs`)."""
    from .critical import find_critical_points
    from .hessian import derivatives
    from .sky import sky_fingerprint
    from .stacking import combine, eb_maps, stack, stack_groups
    from .theory import select_spots
    from .theory.compare import region_of
    from .threads import can_overlap

    sky, spec, provenance, derivs, search_alm = _get_sky(config, out, timer, background)
    lmax, lmax_why = config.band_limit()
    if config.field == "E" and not sky.has_polarization:
        raise InputError("field='E' needs a sky with polarisation")

    usable = sky.usable()
    search = sky if usable is None else dataclasses.replace(sky, mask=None)
    if search_alm is not None:
        search = dataclasses.replace(search, alm=search_alm)
    if derivs is None:  # (a simulated sky has no mask: its derivatives are the search's)
        with timer("derivatives"):
            derivs = derivatives(search, field=config.field)
    size = config.patch_size
    fields = (config.field,) + STACK_FIELDS[1:] if config.field != "T" else STACK_FIELDS
    common = dict(size=size, npix=config.npix, fields=fields, min_coverage=config.min_patch_usable,
                  progress=config.progress)
    if "E" in fields:  # one synthesis of the E map for the run's three to five stacks
        with timer("eb_maps"):  # (maps without a_lm: from the search's analysed E, B)
            common["_eb"] = eb_maps(sky if search_alm is None else search, fields)
    unoriented = dict(orientation="random", rng=config.seed)
    margin = config.mask_margin if config.mask_margin is not None else 0.5 * sky.fwhm
    sigma = float(np.std(derivs.value[usable])) if usable is not None else None
    with timer("critical_points"):
        mask_stats = {}
        hot_cold = find_critical_points(search, field=config.field, method="neighbour", derivs=derivs)
        if usable is not None:
            hot_cold, mask_stats["neighbour"] = _mask_rule(hot_cold, usable, margin, sigma, sky.nside)
        # paper App. A: maxima (minima) above (below) ν = 0
        neighbour = ({"max-neighbour": select_spots(hot_cold, "max"), "min-neighbour": select_spots(hot_cold, "min")}
                     if config.neighbour_stacks else {})
        neighbour_stacks: dict = {}
        side = _Background(timer)
        if neighbour and can_overlap():
            # The neighbour-method stacks on one thread while the refinement runs: its serial
            # parts leave a core idle (Nside 1024: 23 s wall, 35 s CPU on 2 cores); 4 s off the run.
            def stack_neighbours():
                for kind, pts in neighbour.items():
                    neighbour_stacks[kind] = stack(sky, pts, **dict(common, progress=False, nthreads=1), **unoriented)

            side.submit("stacks_neighbour", stack_neighbours)
        points = find_critical_points(search, field=config.field, refine=config.refine, derivs=derivs)
        if usable is not None:
            points, mask_stats["points"] = _mask_rule(points, usable, margin, sigma, sky.nside)
            mask_stats["margin_arcmin"] = math.degrees(margin) * 60
    if background.has("polarization"):  # the Q, U maps, synthesised beside the search
        if background.running("polarization"):
            # while the run waits for them, on the core their synthesis leaves idle, the theory's
            # radial kernels: they need only the spectra, the band limit and the patch
            from .theory.compare import prepare_models

            with timer("theory_kernels"):
                orientation = {"saddle": "hessian", "max": unoriented["orientation"], "min": unoriented["orientation"]}
                prepare_models(spec, sky, {k: {"orientation": o, "catalogue_field": config.field}
                                           for k, o in orientation.items()}, size=size, npix=config.npix, fields=fields)
            # then the chunks of the synthesis not yet started, on this thread's core (the
            # background thread, at idle priority, does one chunk at a time on the other)
            with timer("polarization"):
                background.share("polarization")
        background.wait_for("polarization")
        # the catalogues name their sky by a hash of its maps, taken while Q, U were still
        # being written: now that of the whole sky, as a search on the finished sky records
        # (in place: subsets of a catalogue share its meta, and they are all of this sky)
        for cat in (hot_cold, points):
            cat.meta["sky"] = sky_fingerprint(search)

    def write_points():
        points.save(out / "points.fits")
        hot_cold.save(out / "points-neighbour.fits")

    background.submit("write_points", write_points)  # off the critical path, like the sky

    selections = {"saddle": (points.select("saddle"), {}), "max": (select_spots(points, "max"), unoriented),
                  "min": (select_spots(points, "min"), unoriented)}
    stacks, regions = {}, {}
    with timer("stacks"):
        for kind, (pts, kw) in selections.items():
            # by sky region, for the profiles' jackknife covariance; the whole stack is their
            # hits-weighted combination (the same numbers, each point stacked once)
            # (random orientations: one stream per region, from the run's seed)
            regions[kind] = list(stack_groups(sky, pts, region_of(pts), **dict(common, progress=False), **kw).values())
            stacks[kind] = combine(regions[kind], meta={"n_input": len(pts)}) if regions[kind] else stack(sky, pts, **common, **kw)
        if not side.jobs:
            for kind, pts in neighbour.items():
                neighbour_stacks[kind] = stack(sky, pts, **common, **unoriented)
    side.wait()  # the neighbour-method stacks, if they ran beside the refinement
    stacks.update((kind, neighbour_stacks[kind]) for kind in neighbour)
    with timer("write_stacks_and_figures"):
        for kind, st in stacks.items():
            st.save(out / f"stack-{kind}.fits")
            label = {"saddle": "saddles (oriented)", "max": "maxima, ν > 0 (un-oriented)",
                     "min": "minima, ν < 0 (un-oriented)", "max-neighbour": "hot spots (neighbour method), ν > 0",
                     "min-neighbour": "cold spots (neighbour method), ν < 0"}[kind]
            jobs.submit("plot_stack", st, out / f"stack-{kind}.png",
                        title=f"{config.field} {label}: {st.n_points:,} points")

    simulated = None
    if config.covariance_sims:
        with timer("covariance_sims"):
            simulated, sims_info = _simulated_profiles(config, fields)
        provenance["covariance_sims"] = sims_info
    with timer("theory"):
        summary_sky = sky_summary(sky)
        theory = _theory(config, sky, summary_sky["rms_uK"], spec, stacks, regions, out, jobs, simulated)
    with timer("figures"):  # the wait for the worker processes
        figures = jobs.names()
    background.wait()  # the sky file, written while the steps above ran

    config_dict = {k: v for k, v in asdict(config).items() if k != "sky_info"}
    summary = {
        "config": config_dict,
        "units": {"fwhm": "rad", "alpha": "rad", "size": "rad", "pol_noise": "uK arcmin", "native_fwhm": "rad",
                  "map_fwhm": "rad", "mask_margin": "rad"},
        "band_limit": {"lmax": sky.lmax if sky.lmax is not None else lmax, "why": lmax_why},
        "sky": summary_sky,
        "provenance": provenance,
        "points": {"method": "gradient" + (" (refined)" if config.refine else ""), **points.counts(),
                   "euler": points.euler, "neighbour": hot_cold.counts(), "mask": mask_stats,
                   "completeness": _completeness(points, usable)},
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
