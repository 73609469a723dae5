"""The ``saddlestack`` command line: ``simulate``, ``info``, ``points``, ``stack`` and ``run``.

Angles are given in arcmin or degrees here. Every command checks all of its arguments before
any expensive step, in the units typed, and only then converts them to radians for the library.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys

import numpy as np

from .errors import InputError

log = logging.getLogger("saddlestack")

EXIT_CODES = """exit status:
  0  success
  1  failure during the run (the output folder keeps its completed files and a FAILED marker)
  2  bad input: an argument, a file or a setting was refused before any work was done"""

ARCMIN = 180 * 60 / math.pi
DEG = 180 / math.pi
#: How each validated setting is spelled and scaled on the command line (for error messages).
OPTIONS = {"fwhm": ("--fwhm-arcmin", ARCMIN, "arcmin"), "alpha": ("--alpha-deg", DEG, "deg"),
           "size": ("--size-deg", DEG, "deg"), "pol_noise": ("--pol-noise", 1.0, "µK·arcmin"),
           "nside": ("--nside", 1.0, ""), "lmax": ("--lmax", 1.0, ""), "npix": ("--npix", 1.0, ""),
           "seed": ("--seed", 1.0, ""), "sky": ("--sky", 1.0, ""), "out": ("--out", 1.0, ""),
           "map": ("--map", 1.0, ""), "mask": ("--mask", 1.0, ""), "unit": ("--unit", 1.0, ""),
           "native_fwhm": ("--native-fwhm-arcmin", ARCMIN, "arcmin"), "map_fwhm": ("--fwhm-arcmin", ARCMIN, "arcmin"),
           "mask_margin": ("--mask-margin-arcmin", ARCMIN, "arcmin"),
           "min_patch_usable": ("--min-patch-usable", 1.0, ""), "nbins": ("--nbins", 1.0, ""),
           "mode": ("--mode", 1.0, ""), "field": ("--field", 1.0, ""),
           "covariance_sims": ("--covariance-sims", 1.0, ""), "workers": ("--local-workers", 1.0, "")}
#: Options of ``run`` that describe a simulation (refused together with --sky or --map; with --map,
#: --fwhm-arcmin is the beam to re-smooth to).
SIMULATION_OPTIONS = {"mode": "--mode", "nside": "--nside", "fwhm_arcmin": "--fwhm-arcmin", "seed": "--seed",
                      "alpha_deg": "--alpha-deg", "pol_noise": "--pol-noise", "lmax": "--lmax"}
#: Options of ``run`` that only apply to a map (refused without --map).
MAP_OPTIONS = {"unit": "--unit", "native_fwhm_arcmin": "--native-fwhm-arcmin"}


class Terminated(BaseException):
    """Raised in the main thread when the process receives SIGTERM.

    A BaseException, like KeyboardInterrupt, so that no ``except Exception`` on the way
    (numba's cache loader has one) can swallow it.
    """


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors on one stderr line (exit 2), like every other refusal."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    common = _Parser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="only print errors and the final summary (no progress bars, no log)")
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                        help="debug logging")
    p = _Parser(prog="saddlestack", parents=[common], epilog=EXIT_CODES,
                                formatter_class=argparse.RawDescriptionHelpFormatter, description=(
        "Saddle points, extrema and oriented stacks of CMB maps (Jow et al., 'Taller in the saddle')."))
    p.add_argument("--version", action="version", version=f"saddlestack {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def command(name, **kw):
        return sub.add_parser(name, parents=[common], epilog=EXIT_CODES,
                              formatter_class=argparse.RawDescriptionHelpFormatter, **kw)

    sim = command("simulate", help="simulate a Gaussian T, Q, U sky from CAMB spectra")
    sim.add_argument("--mode", default="scalar", choices=["scalar", "vector", "tensor"])
    sim.add_argument("--nside", type=int, default=1024)
    sim.add_argument("--fwhm-arcmin", type=float, default=10.0, help="Gaussian beam FWHM [arcmin]")
    sim.add_argument("--seed", type=int, default=None)
    sim.add_argument("--lmax", type=int, default=None,
                     help="band limit (default: first ℓ where the beam's b_ℓ² < 1e-6, at most 3 nside - 1)")
    sim.add_argument("--alpha-deg", type=float, default=0.0, help="birefringence angle [deg]")
    sim.add_argument("--pol-noise", type=float, default=0.0, help="white Q/U noise [µK arcmin]")
    sim.add_argument("--r", type=float, default=0.1, help="tensor-to-scalar ratio (tensor mode)")
    sim.add_argument("--unlensed", action="store_true", help="unlensed scalar spectra")
    sim.add_argument("--pixwin", action="store_true", help="apply the HEALPix pixel window")
    sim.add_argument("--out", required=True, help="output FITS file")

    pts = command("points", help="find saddles, maxima and minima of a sky")
    pts.add_argument("sky", help="sky FITS file (saddlestack or healpy layout)")
    pts.add_argument("--field", default="T", choices=["T", "E", "B"])
    pts.add_argument("--method", default="gradient", choices=["gradient", "neighbour"])
    pts.add_argument("--refine", action="store_true", help="Newton-refine to exact zeros of the gradient")
    pts.add_argument("--exhaustive", action="store_true", help="with --refine: seed every pixel (slow, complete)")
    pts.add_argument("--mask", default=None, help="HEALPix mask FITS (1 = usable)")
    pts.add_argument("--nu-min", type=float, default=None)
    pts.add_argument("--nu-max", type=float, default=None)
    pts.add_argument("--out", required=True, help="output catalogue (FITS table)")

    stk = command("stack", help="stack a sky around the points of a catalogue")
    stk.add_argument("sky", help="sky FITS file")
    stk.add_argument("points", help="catalogue written by 'saddlestack points' on this sky")
    stk.add_argument("--kind", default="saddle", choices=["saddle", "max", "min", "extrema", "all"],
                     help="which points of the catalogue to stack")
    stk.add_argument("--size-deg", type=float, default=4.0, help="patch side [deg], 0.1..20")
    stk.add_argument("--npix", type=int, default=80, help="bins per side")
    stk.add_argument("--unoriented", action="store_true", help="random orientations instead of the Hessian frame")
    stk.add_argument("--fields", default="T,Q,U,Qr,Ur", help="comma-separated, from T,Q,U,Qr,Ur,E,B")
    stk.add_argument("--method", default="auto", choices=["auto", "pixel", "exact"])
    stk.add_argument("--mask", default=None, help="HEALPix mask FITS (1 = usable)")
    stk.add_argument("--min-patch-usable", type=float, default=None,
                     help="drop points whose patch has a smaller usable pixel fraction (0..1)")
    stk.add_argument("--tangential-positive", action="store_true",
                     help="Qr > 0 for tangential polarisation (WMAP 2011) instead of radial (the paper)")
    stk.add_argument("--seed", type=int, default=0, help="random orientations (with --unoriented)")
    stk.add_argument("--out", required=True, help="output stack (multi-extension FITS)")
    stk.add_argument("--png", default=None, help="also draw the stack into this PNG")

    info = command("info", help="describe a sky FITS file")
    info.add_argument("path")

    run = command("run", help="run the main job (default: the paper's simulated scalar sky)")
    run.add_argument("--out", default="saddlestack-out", help="output directory (made once the arguments are checked)")
    run.add_argument("--mode", default=None, choices=["scalar", "vector", "tensor"], help="default scalar")
    run.add_argument("--nside", type=int, default=None, help="default 1024")
    run.add_argument("--fwhm-arcmin", type=float, default=None, help="Gaussian beam FWHM [arcmin], default 10")
    run.add_argument("--seed", type=int, default=None, help="default 42")
    run.add_argument("--alpha-deg", type=float, default=None, help="birefringence angle [deg], default 0")
    run.add_argument("--pol-noise", type=float, default=None, help="white Q/U noise [µK arcmin], default 0")
    run.add_argument("--lmax", type=int, default=None,
                     help="band limit (default: first ℓ where the beam's b_ℓ² < 1e-6, at most 3 nside - 1)")
    run.add_argument("--sky", default=None, help="use this saddlestack sky FITS instead of simulating")
    run.add_argument("--map", default=None,
                     help="use this Planck PR3 CMB map (SMICA, Commander, NILC, SEVEM; full or half-mission) or "
                          "healpy IQU file instead of simulating; --fwhm-arcmin then re-smooths it to that total beam")
    run.add_argument("--mask", default=None, help="HEALPix mask FITS of the same Nside (1 = usable), with --sky or --map")
    run.add_argument("--unit", default=None, choices=["K_CMB", "mK_CMB", "uK_CMB"],
                     help="unit of the map's columns when their TUNIT is missing")
    run.add_argument("--native-fwhm-arcmin", type=float, default=None,
                     help="beam FWHM of the map [arcmin], default 5 (Planck PR3 CMB maps)")
    run.add_argument("--mask-margin-arcmin", type=float, default=None,
                     help="masked sky: keep critical points with no masked pixel within this distance "
                          "[arcmin], default half the beam FWHM")
    run.add_argument("--min-patch-usable", type=float, default=None,
                     help="masked sky: drop points whose patch has a smaller usable fraction (0..1)")
    run.add_argument("--field", default="T", choices=["T", "E"], help="stack on critical points of this field")
    run.add_argument("--grid", action="store_true",
                     help="stack on the paper's grid catalogue (minima of |grad T|^2) instead of the "
                          "Newton-refined critical points; its saddle stack sits ~9%% below theory")
    run.add_argument("--size-deg", type=float, default=None, help="patch side [deg] (default 4; 20 for tensors)")
    run.add_argument("--npix", type=int, default=80, help="stack bins per side")
    run.add_argument("--nbins", type=int, default=None,
                     help="radial bins of the profiles compared with theory (default min(8, npix/2))")
    run.add_argument("--neighbour-stacks", action="store_true",
                     help="also stack the neighbour-method hot and cold spots (paper Appendix A; about a "
                          "third more stacking)")
    run.add_argument("--covariance-sims", type=int, default=None, metavar="N",
                     help="compare the profiles with theory through their covariance over N simulated skies of "
                          "the same settings (written to OUT/sims, resumable) instead of the jackknife")
    run.add_argument("--local-workers", type=int, default=0, metavar="K",
                     help="with --covariance-sims: simulate in K worker processes (default: in this process)")

    ens = command("ensemble", help="an ensemble of simulated skies: mean stacks, covariance (serial, processes or Dask)")
    ens.add_argument("--nsims", type=int, default=200, help="simulations (indices 0..nsims-1)")
    ens.add_argument("--seed", type=int, default=0, help="root seed: simulation i uses SeedSequence(seed).spawn(nsims)[i]")
    ens.add_argument("--mode", default="scalar", choices=["scalar", "vector", "tensor"])
    ens.add_argument("--nside", type=int, default=1024)
    ens.add_argument("--fwhm-arcmin", type=float, default=10.0, help="Gaussian beam FWHM [arcmin]")
    ens.add_argument("--lmax", type=int, default=None,
                     help="band limit (default: first ℓ where the beam's b_ℓ² < 1e-6, at most 3 nside - 1)")
    ens.add_argument("--alpha-deg", type=float, default=0.0, help="birefringence angle [deg]")
    ens.add_argument("--pol-noise", type=float, default=0.0, help="white Q/U noise [µK arcmin]")
    ens.add_argument("--kinds", default="saddle,max,min", help="comma-separated, from saddle,max,min")
    ens.add_argument("--fields", default="T,Q,U,Qr,Ur", help="comma-separated, from T,Q,U,Qr,Ur")
    ens.add_argument("--size-deg", type=float, default=4.0, help="patch side [deg]")
    ens.add_argument("--npix", type=int, default=80, help="stack bins per side")
    ens.add_argument("--nbins", type=int, default=15, help="radial bins of the compressed profiles")
    ens.add_argument("--grid", action="store_true", help="the paper's grid catalogue instead of exact critical points")
    ens.add_argument("--restart", action="store_true", help="recompute every simulation (default: resume)")
    where = ens.add_mutually_exclusive_group()
    where.add_argument("--local-workers", type=int, default=None,
                       help="start a Dask LocalCluster of N worker processes (memory limit from a measured simulation)")
    where.add_argument("--scheduler", default=None, help="join a running Dask scheduler, e.g. tcp://HOST:8786")
    where.add_argument("--serial", action="store_true", help="in this process")
    where.add_argument("--processes", type=int, default=None,
                       help="a process pool of N processes (the default, N = all cores; no Dask needed)")
    ens.add_argument("--out", required=True, help="output folder (per-simulation files and the products)")
    rep = command("reproduce", help="regenerate the paper's figures and numbers into DIR/report.html")
    rep.add_argument("--quick", action="store_true",
                     help="Nside 256, 30' beam, 40x40 bins: a few minutes (CI); default the paper's Nside 1024, 10'")
    rep.add_argument("--planck", default=None, metavar="FILE",
                     help="also stack on this Planck PR3 (or healpy IQU) map: Figures 6, 7 on data")
    rep.add_argument("--seed", type=int, default=42, help="seed of the simulations")
    rep.add_argument("--out", required=True, metavar="DIR", help="output folder (made once the arguments are checked)")
    bir = command("birefringence", help="fit a uniform birefringence angle on saddle and extremum stacks")
    bir.add_argument("--alpha-deg", type=float, required=True,
                     help="birefringence angle of the simulated sky [deg] (with --sky: the value to compare with)")
    bir.add_argument("--pol-noise", type=float, required=True, help="white Q/U noise [µK arcmin], > 0")
    bir.add_argument("--nside", type=int, default=None, help="default 1024 (simulations only)")
    bir.add_argument("--fwhm-arcmin", type=float, default=10.0, help="Gaussian beam FWHM [arcmin], default 10")
    bir.add_argument("--seed", type=int, default=None, help="sky seed, default 42 (simulations only)")
    bir.add_argument("--nsims", type=int, default=0,
                     help="simulations (through the ensemble runner, resumable in OUT/sims) for the joint fits "
                          "with cross-covariance: > 5 for the per-kind α̂ combination, > 8·n-bins + 2 for the "
                          "compressed profiles (0: none)")
    bir.add_argument("--local-workers", type=int, default=0,
                     help="run the --nsims simulations on this many local processes (default: serially)")
    bir.add_argument("--sky", default=None, help="use this sky FITS instead of simulating")
    bir.add_argument("--size-deg", type=float, default=4.0, help="patch side [deg]")
    bir.add_argument("--npix", type=int, default=40, help="stack bins per side")
    bir.add_argument("--n-bins", type=int, default=8, help="radial bins per profile of the compressed vector")
    bir.add_argument("--out", required=True, help="output directory (made once the arguments are checked)")
    return p


def _checked(fn, **kw):
    """Call a validator of :mod:`saddlestack.pipeline`; say a refusal in the CLI's units."""
    from .pipeline import ConfigError

    try:
        return fn(**kw)
    except ConfigError as exc:
        option, scale, unit = OPTIONS.get(exc.param, (exc.param, 1.0, ""))
        raise InputError(exc.render(option, scale, unit)) from None


def _simulate(args) -> int:
    from .io import write_sky
    from .pipeline import check_simulation
    from .sims import simulate_sky
    from .spectra import camb_spectra, default_lmax

    fwhm = args.fwhm_arcmin / ARCMIN
    _checked(check_simulation, nside=args.nside, fwhm=fwhm, alpha=args.alpha_deg / DEG, pol_noise=args.pol_noise,
             seed=args.seed, lmax=args.lmax)
    lmax = args.lmax if args.lmax is not None else default_lmax(fwhm, args.nside)[0]
    spec = camb_spectra(args.mode, lmax=max(lmax, 2), lensed=not args.unlensed, r=args.r)
    sky = simulate_sky(spec, args.nside, fwhm=fwhm, rng=args.seed, lmax=lmax,
                       alpha=args.alpha_deg / DEG, pol_noise=args.pol_noise, pixwin=args.pixwin)
    write_sky(sky, args.out)
    print(f"wrote {args.out}: {sky!r}")
    return 0


def _points(args) -> int:
    from . import theory
    from .critical import find_critical_points
    from .io import read_mask, read_sky
    from .spectra import camb_spectra

    from .io import inspect_sky_file

    if args.exhaustive and not args.refine:
        raise InputError("--exhaustive only applies with --refine")
    if args.nu_min is not None and args.nu_max is not None and args.nu_min > args.nu_max:
        raise InputError(f"--nu-min {args.nu_min} is above --nu-max {args.nu_max}: no point can pass")
    info = inspect_sky_file(args.sky)
    if args.field != "T" and not info.has_pol:
        raise InputError(f"--field {args.field}: {args.sky} is temperature-only")
    sky = read_sky(args.sky)
    mask = read_mask(args.mask, sky.nside) if args.mask else None
    refine = ("exhaustive" if args.exhaustive else True) if args.refine else False
    points = find_critical_points(sky, field=args.field, method=args.method, refine=refine, mask=mask,
                                  nu_min=args.nu_min, nu_max=args.nu_max)
    points.save(args.out)
    counts = points.counts()
    lmax = sky.lmax if sky.lmax is not None else 3 * sky.nside - 1
    mode = sky.meta.get("mode", "scalar") if sky.meta.get("mode") in ("scalar", "vector", "tensor") else "scalar"
    spec = camb_spectra(mode, lmax=max(lmax, 2))
    expected = theory.point_counts(spec, sky.fwhm, field=args.field, lmax=min(lmax, spec.lmax),
                                   nu_min=args.nu_min, nu_max=args.nu_max)
    usable_map = np.ones(sky.npix, bool)
    for m in (sky.mask, mask):
        if m is not None:
            usable_map &= m
    usable = float(usable_map.mean())
    print(f"{args.out}: {len(points)} points ({args.field}, {args.method}"
          f"{', refined' if refine else ''}{', exhaustive' if refine == 'exhaustive' else ''})")
    print(f"  {'kind':<8}{'found':>10}{'expected':>12}   (Kac-Rice, {mode} fiducial spectra, signal only"
          f"{f', scaled to {usable:.1%} of the sky' if usable < 1 else ''})")
    for kind, n_exp in (("saddle", expected.n_saddle), ("max", expected.n_max), ("min", expected.n_min)):
        print(f"  {kind:<8}{counts[kind]:>10}{n_exp * usable:>12.0f}")
    if usable == 1.0 and args.nu_min is None and args.nu_max is None and args.method == "gradient":
        print(f"  Euler characteristic N_max + N_min - N_saddle = {points.euler} (2 for a complete catalogue)")
    return 0


def _stack(args) -> int:
    from .critical import CriticalPoints
    from .io import inspect_sky_file, read_mask, read_sky
    from .pipeline import check_patch
    from .stacking import stack

    info = inspect_sky_file(args.sky)
    _checked(check_patch, size=args.size_deg / DEG, npix=args.npix, nside=info.nside)
    if args.min_patch_usable is not None and not 0 <= args.min_patch_usable <= 1:
        raise InputError(f"--min-patch-usable {args.min_patch_usable}: a usable fraction must be in 0..1")
    sky = read_sky(args.sky)
    points = CriticalPoints.load(args.points)
    if args.kind != "all":
        points = points.select(args.kind)
    mask = read_mask(args.mask, sky.nside) if args.mask else None
    fields = tuple(f.strip() for f in args.fields.split(",") if f.strip())
    result = stack(sky, points, size=args.size_deg / DEG, npix=args.npix, orientation="random" if args.unoriented else "hessian", rng=args.seed, fields=fields,
                   method=args.method, mask=mask, min_patch_usable=args.min_patch_usable,
                   radial_sign=-1 if args.tangential_positive else 1, progress=_progress(args))
    result.save(args.out)
    print(f"wrote {args.out}: {result!r}")
    if args.png:
        from .plots import plot_stack

        print(f"wrote {plot_stack(result, args.png)}")
    return 0


def _info(args) -> int:
    from .io import read_sky
    from .pipeline import sky_summary

    summary = sky_summary(read_sky(args.path))
    print(f"{args.path}")
    print(f"  nside {summary['nside']}  npix {summary['npix']}  fwhm {summary['fwhm_arcmin']:.2f} arcmin  "
          f"lmax {summary['lmax']}  usable {summary['usable_fraction']:.1%}")
    rms = summary["rms_uK"]
    print(f"  rms T {rms['T']:.2f} µK  Q {rms['Q']:.3f} µK  U {rms['U']:.3f} µK")
    for key, value in summary["meta"].items():
        print(f"  {key}: {value}")
    return 0


def _progress(args) -> bool:
    """Progress bars only on a terminal, and never with --quiet (a log file gets no \\r updates)."""
    return not args.quiet and sys.stderr.isatty()


def _run(args) -> int:
    from . import _allocator, _figures
    from .threads import n_threads

    _allocator.keep_freed_memory()  # the job's large arrays reuse freed memory (fewer page faults)
    _figures.prestart(2 if n_threads() >= 2 else 1)  # their imports beside this process's
    try:
        return _run_prestarted(args)
    finally:
        _figures.discard_prestarted()  # if the run did not take them (bad options)


def _run_prestarted(args) -> int:
    from .pipeline import PLANCK_NATIVE_FWHM, RunConfig, run_pipeline

    source = "--sky" if args.sky is not None else "--map" if args.map is not None else None
    typed = {name: getattr(args, name) for name in SIMULATION_OPTIONS if getattr(args, name) is not None}
    if args.map is not None:
        typed.pop("fwhm_arcmin", None)  # the target beam of a map
    if source and typed:
        names = ", ".join(SIMULATION_OPTIONS[n] for n in typed)
        raise InputError(f"{source} {args.sky or args.map}: {names} {'describes' if len(typed) == 1 else 'describe'} "
                         "a simulation and cannot be used with a sky file or map")
    for name, option in MAP_OPTIONS.items():
        if args.map is None and getattr(args, name) is not None:
            raise InputError(f"{option} only applies to a map (--map)")

    def given(name, default, scale=1.0):  # ``default`` in the option's own unit
        value = getattr(args, name)
        value = default if value is None else value
        return value if value is None or scale == 1.0 else value / scale

    is_map = args.map is not None
    config = _checked(RunConfig, out=args.out, mode=given("mode", "scalar"), nside=given("nside", 1024),
                      fwhm=10.0 / ARCMIN if is_map else given("fwhm_arcmin", 10.0, ARCMIN), seed=given("seed", 42),
                      alpha=given("alpha_deg", 0.0, DEG), pol_noise=given("pol_noise", 0.0), lmax=args.lmax,
                      sky=args.sky, field=args.field, refine=not args.grid, size=given("size_deg", None, DEG),
                      npix=args.npix, progress=_progress(args), map=args.map, mask=args.mask, unit=args.unit,
                      native_fwhm=PLANCK_NATIVE_FWHM if args.native_fwhm_arcmin is None else args.native_fwhm_arcmin / ARCMIN,
                      map_fwhm=given("fwhm_arcmin", None, ARCMIN) if is_map else None,
                      mask_margin=given("mask_margin_arcmin", None, ARCMIN), min_patch_usable=args.min_patch_usable,
                      nbins=args.nbins, covariance_sims=args.covariance_sims, workers=args.local_workers,
                      neighbour_stacks=args.neighbour_stacks)
    summary = run_pipeline(config)
    from .report import analysis_text, sky_source

    sky, pts, band = summary["sky"], summary["points"], summary["band_limit"]
    print(f"saddlestack run -> {config.out}/")
    print(f"  sky: {sky_source(summary['config'])}, nside {sky['nside']}, fwhm {sky['fwhm_arcmin']:.1f} arcmin, "
          f"usable {sky['usable_fraction']:.1%}, rms T {sky['rms_uK']['T']:.1f} µK, Q {sky['rms_uK']['Q']:.2f} µK, U {sky['rms_uK']['U']:.2f} µK")
    prov = summary["provenance"]
    if "unit_warning" in prov:
        print(f"  WARNING: {prov['unit_warning']}")
    print(f"  lmax {band['lmax']}: {band['why']}")
    if "analysis" in prov:
        print(f"  a_lm from the maps: {analysis_text(prov['analysis'])}")
    print(f"  {config.field} critical points ({pts['method']}): {pts['saddle']} saddles, {pts['max']} maxima, "
          f"{pts['min']} minima (Euler {pts['euler']}); neighbour method: {pts['neighbour']['max']} hot, "
          f"{pts['neighbour']['min']} cold spots")
    if pts.get("completeness"):
        print(f"  NOTE: {pts['completeness']}")
    if pts["mask"]:
        m = pts["mask"]
        print(f"  mask: kept {m['points']['kept']} of {m['points']['before_mask']} critical points (pixel usable, "
              f"no masked pixel within {m['margin_arcmin']:.3g} arcmin)")
    for kind, st in summary["stacks"].items():
        peaks = ", ".join(f"{f} {v:.2f}" for f, v in st["peak_abs_uK"].items())
        print(f"  stack on {kind}: {st['n_points']} points; peak |value| [µK]: {peaks}")
    for kind, res in summary["theory"].items():
        if "not_compared" in res:
            print(f"  {kind}: not compared with theory ({res['not_compared']})")
            continue
        prof = res.get("profiles", {})
        if "profiles" not in prof:
            print(f"  profiles on {kind}: not compared ({prof.get('not_compared')})")
            continue
        parts = []
        for name, r in prof["profiles"].items():
            parts.append(f"{name} {r['chi2_per_dof']:.2f}±{r['chi2_per_dof_scatter']:.2f}"
                         + (f" (A {r['amplitude']:.3f}±{r['amplitude_error']:.3f})" if r["amplitude"] is not None
                            and name != "joint" else ""))
        print(f"  profiles/theory on {kind} ({res['images_diagonal']['model']} sky), χ²/dof ± its scatter: "
              + ", ".join(parts))
    sims = summary["provenance"].get("covariance_sims")
    how = (f"covariance over {sims['n_sims']} simulated skies (OUT/sims; the jackknife's are in summary.json)"
           if sims else "covariance from a jackknife over sky regions")
    print(f"  (χ² of the compressed profiles, {how}: it knows the bins are correlated; summary.json also has "
          "the per-bin image χ² with the diagonal σ²/hits, which does not)")
    print("  timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in summary["timings_s"].items()))
    print("  outputs: " + ", ".join(summary["outputs"]))
    return 0


def _ensemble(args) -> int:
    import json
    import os
    from pathlib import Path

    from . import ensemble
    from ._atomic import atomic_path
    from .pipeline import check_patch, check_simulation

    if args.nsims < 2:
        raise InputError(f"--nsims {args.nsims}: an ensemble needs at least 2 simulations")
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: the root seed must be non-negative")
    for name in ("local_workers", "processes"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise InputError(f"--{name.replace('_', '-')} {value}: must be at least 1")
    fwhm, alpha, size = args.fwhm_arcmin / ARCMIN, args.alpha_deg / DEG, args.size_deg / DEG
    nside = _checked(check_simulation, nside=args.nside, fwhm=fwhm, alpha=alpha, pol_noise=args.pol_noise,
                     lmax=args.lmax)
    _checked(check_patch, size=size, npix=args.npix, nside=nside)
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    fields = tuple(f.strip() for f in args.fields.split(",") if f.strip())
    reductions = ("profiles",)
    if args.alpha_deg != 0.0:
        try:
            from . import birefringence  # noqa: F401
            reductions += ("alpha",)
        except ImportError:
            log.warning("--alpha-deg: α fits need saddlestack.birefringence, absent here; stacks and "
                        "profiles only")
    try:
        task = ensemble.StackTask(mode=args.mode, nside=nside, fwhm=fwhm, alpha=alpha, pol_noise=args.pol_noise,
                                  lmax=args.lmax, kinds=kinds, fields=fields, size=size, npix=args.npix,
                                  refine=not args.grid, nbins=args.nbins, reductions=reductions)
    except InputError as exc:
        raise InputError(f"--kinds/--fields/--nbins: {exc}") from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {args.out}: exists and is not a folder")
    seeds = ensemble.spawn_seeds(args.seed, args.nsims)
    sims = out / "sims"
    if not args.verbose:  # one line per stack of every simulation would bury the progress bar
        for name in ("refine", "critical", "stack", "sims"):
            logging.getLogger(f"saddlestack.{name}").setLevel(logging.WARNING)
    client = cluster = None
    memory = None
    try:
        if args.serial:
            executor, where = None, "serial"
        elif args.scheduler:
            from dask.distributed import Client

            client = Client(args.scheduler)
            executor, where = client, f"Dask scheduler {args.scheduler}"
        elif args.local_workers:
            from dask.distributed import Client, LocalCluster

            # measure one simulation's peak memory in a fresh process (its file is kept), then
            # give each worker that peak with 50% (at least 512 MB) headroom
            first = ensemble.run(task, seeds[:1], executor=1, out_dir=sims, resume=not args.restart,
                                 progress=False)
            peak = first.meta["peak_rss_mb_max"]
            memory = int(max(1.5 * peak, peak + 512) * 2**20)
            os.environ.setdefault("SADDLESTACK_THREADS", str(max(1, (os.cpu_count() or 1) // args.local_workers)))
            cluster = LocalCluster(n_workers=args.local_workers, threads_per_worker=1, processes=True,
                                   memory_limit=memory)
            client = Client(cluster)
            executor = client
            where = (f"Dask LocalCluster, {args.local_workers} workers x {memory / 2**30:.2f} GB "
                     f"(measured peak {peak:.0f} MB per simulation); dashboard {client.dashboard_link}")
        else:
            n = args.processes or os.cpu_count() or 1
            executor, where = n, f"process pool of {n}"
        if not args.quiet:
            print(f"saddlestack ensemble: {args.nsims} simulations on {where} -> {out}/", file=sys.stderr)
        result = ensemble.run(task, seeds, executor=executor, out_dir=sims, resume=not args.restart,
                              progress=_progress(args))
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    summary = result.summary()
    summary["theory"] = _ensemble_theory(result, task)
    summary["executor"] = where
    if memory is not None:
        summary["worker_memory_limit_bytes"] = memory
    outputs = []
    for kind in task.kinds:
        path = out / f"stack-mean-{kind}.fits"
        result.mean_stack(kind).save(path)
        outputs.append(path.name)
    outputs.append(ensemble.write_covariance(result, out / "covariance.fits").name)
    from .plots import plot_correlation

    labels = [(key.split("/", 1)[1], sl) for key, sl in result.slices().items()]
    outputs.append(plot_correlation(result.correlation, out / "correlation.png", labels=labels,
                                    title=f"correlation of the profiles, {result.n_sims} simulations").name)
    summary["outputs"] = outputs + ["ensemble.json", "sims/"]
    with atomic_path(out / "ensemble.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str, allow_nan=False) + "\n")

    dvec = summary["data_vector"]
    print(f"saddlestack ensemble -> {out}/: {result.n_sims} simulations "
          f"({len(result.meta['computed'])} computed now, {len(result.meta['reused'])} reused)")
    for kind, res in summary["theory"].items():
        fits = ", ".join(f"{f} χ² {r['chi2']:.1f}/{r['dof']}" for f, r in res.items())
        print(f"  mean stack on {kind} ({summary['n_points_per_sim'][kind]:.0f} points per sky) vs theory: {fits}")
    cond = dvec["condition_number"]
    cond = f"condition number {cond:.3g}" if cond is not None else "singular"
    print(f"  data vector: {dvec['length']} entries ({len(result.vector_keys)} profiles x {task.nbins} bins); "
          f"covariance {cond}, Hartlap factor {dvec['hartlap']:.3f}"
          f"{' (too few simulations to invert it)' if dvec['hartlap'] <= 0 else ''}")
    for kind, a in summary["alpha"].items():
        print(f"  α̂ on {kind}: {math.degrees(a['mean']):.3f}° ± {math.degrees(a['error_of_mean']):.3f}° "
              f"(scatter {math.degrees(a['std']):.3f}°, 68% coverage {a['coverage_68']:.0%})")
    print(f"  peak memory per worker {result.meta['peak_rss_mb_max']:.0f} MB, "
          f"{result.meta['seconds_per_sim_mean']:.1f} s per simulation")
    print("  (χ² of the mean stacks uses their per-bin standard errors from the ensemble: diagonal, indicative)")
    return 0


def _ensemble_theory(result, task) -> dict:
    """χ² of each mean stack against the theory, with the ensemble's per-bin variance of the mean."""
    from .theory import compare, model_stack

    spec = task.spectra()
    spec = spec.rotated(task.alpha) if task.alpha else spec
    out = {}
    for kind in task.kinds:
        st = result.mean_stack(kind)
        model = model_stack(spec, st.x, st.y, kind=kind, oriented=kind == "saddle", fields=st.fields,
                            fwhm=task.fwhm, flat=task.size <= math.radians(5.0), lmax=min(task.lmax, spec.lmax),
                            bin_average=5)
        var = {f: v ** 2 for f, v in result.stderr(kind).items()}
        fields = [f for f in st.fields if np.all(var[f] > 0)]
        if not fields:
            continue
        comp = compare(st, model, covariance={"fields": var, "n_sims": result.n_sims, "full": False}, fields=fields)
        finite = lambda v: float(v) if math.isfinite(v) else None  # noqa: E731 (amplitude of a zero model)
        out[kind] = {f: {"chi2": comp.chi2[f], "dof": comp.dof[f], "amplitude": finite(comp.amplitude[f]),
                         "amplitude_error": finite(comp.amplitude_error[f])} for f in fields}
    return out


def _birefringence(args) -> int:
    import json
    import time
    from pathlib import Path

    from . import _compile_ahead
    from . import birefringence as bf
    from ._atomic import atomic_path
    from .critical import find_critical_points
    from .hessian import derivatives
    from .pipeline import _Background, _Timer, check_patch, check_simulation, simulate_with_derivatives
    from .spectra import camb_spectra, default_lmax
    from .stacking import stack
    from .threads import can_overlap

    if args.sky is not None and (args.nside is not None or args.seed is not None):
        raise InputError(f"--sky {args.sky}: --nside and --seed describe a simulation and cannot be used with a sky file")
    if not math.isfinite(args.pol_noise) or args.pol_noise <= 0:
        raise InputError(f"--pol-noise {args.pol_noise}: the white Q/U noise must be > 0 µK·arcmin "
                         "(it sets the diagonal covariance)")
    if not math.isfinite(args.alpha_deg) or abs(args.alpha_deg) >= 45:
        raise InputError(f"--alpha-deg {args.alpha_deg}: must be inside the prior (-45, 45) deg")
    if args.nsims < 0 or args.nsims == 1:
        raise InputError(f"--nsims {args.nsims}: give 0 (no simulated covariance) or at least 2 simulations")
    nside = 1024 if args.nside is None else args.nside
    seed = 42 if args.seed is None else args.seed
    fwhm, alpha, size = args.fwhm_arcmin / ARCMIN, args.alpha_deg / DEG, args.size_deg / DEG
    if args.sky is None:
        _checked(check_simulation, nside=nside, fwhm=fwhm, alpha=alpha, pol_noise=args.pol_noise, seed=seed)
    else:
        from .io import inspect_sky_file

        info = inspect_sky_file(args.sky)
        nside = info.nside
    _checked(check_patch, size=size, npix=args.npix, nside=nside)
    if not 2 <= args.n_bins <= min(100, args.npix // 2):
        raise InputError(f"--n-bins {args.n_bins}: must be in 2..{min(100, args.npix // 2)} for --npix {args.npix}")
    if args.nsims and args.nsims <= 5:
        raise InputError(f"--nsims {args.nsims}: the joint fit of three per-kind α̂ needs more than 5 simulations "
                         "(a few tens for a stable result)")
    if args.local_workers < 0:
        raise InputError(f"--local-workers {args.local_workers}: must be >= 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _compile_ahead.start()  # on a cold numba cache, the stack kernel beside the search
    timings = {}
    t0 = time.perf_counter()
    if args.sky is None:
        lmax = default_lmax(fwhm, nside)[0]
        spec = camb_spectra("scalar", lmax=lmax)
        # one set of transforms for the T map and both catalogues
        sky, derivs = simulate_with_derivatives(spec, nside, fwhm=fwhm, rng=seed, lmax=lmax, alpha=alpha,
                                                pol_noise=args.pol_noise)
    else:
        from .io import read_sky

        sky = read_sky(args.sky)
        fwhm = float(sky.fwhm)
        lmax = sky.lmax if sky.lmax is not None else 3 * nside - 1
        spec = camb_spectra("scalar", lmax=max(lmax, 2))
        derivs = derivatives(sky)  # one set of transforms for both catalogues
    timings["sky_and_derivatives"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    neighbour = find_critical_points(sky, method="neighbour", derivs=derivs)
    common = dict(size=size, npix=args.npix, fields=("Qr", "Ur"))
    nb_stacks = {}
    # its own orientation stream (the other stacks draw from ``rng`` below, in order)
    nb_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])

    def stack_neighbours(nthreads=None):
        for kind in ("max", "min"):
            nb_stacks[f"nb_{kind}"] = stack(sky, neighbour.select(kind), orientation="random", rng=nb_rng,
                                            nthreads=nthreads, **common)

    clock = _Timer()
    side = _Background(clock)
    if can_overlap():  # on one thread while the refinement runs (its serial parts leave a core idle)
        side.submit("neighbour_stacks", stack_neighbours, 1)
    points = find_critical_points(sky, refine=True, derivs=derivs)
    del derivs
    timings["points"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)

    def unoriented(pts):
        return stack(sky, pts, orientation="random", rng=rng, **common)

    saddles = points.select("saddle")
    # the matched-weight and the uniform saddle stacks from one pass over the patches
    weighted, uniform = bf.weighted_stack(sky, saddles, bf.matched_weights(saddles), rng=rng, with_plain=True,
                                          **common)
    stacks = {"saddle": uniform, "weighted": weighted, "max": unoriented(points.select("max")),
              "min": unoriented(points.select("min"))}
    if side.jobs:
        side.wait()  # raises the side thread's error, if any
        timings["neighbour_stacks_beside_points"] = clock.timings["neighbour_stacks_background"]
    else:
        stack_neighbours()
    stacks.update(nb_stacks)
    timings["stacks"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    noise = args.pol_noise
    fits = {"saddles, uniform": bf.fit_alpha(stacks["saddle"], spec, noise=noise),
            "saddles, weighted (λ+ − λ−)": bf.fit_alpha(stacks["weighted"], spec, noise=noise),
            "hot spots": bf.fit_alpha(stacks["max"], spec, noise=noise),
            "cold spots": bf.fit_alpha(stacks["min"], spec, noise=noise),
            "hot + cold": bf.fit_alpha_joint([stacks["max"], stacks["min"]], spec, covariance="diagonal", noise=noise),
            "neighbour-method extrema": bf.fit_alpha_joint([stacks["nb_max"], stacks["nb_min"]], spec,
                                                           covariance="diagonal", noise=noise)}
    joint = [stacks["saddle"], stacks["max"], stacks["min"]]
    fits["joint (diagonal, as if independent)"] = bf.fit_alpha_joint(joint, spec, covariance="diagonal", noise=noise)
    if args.nsims:
        from . import ensemble

        t1 = time.perf_counter()
        task = ensemble.StackTask(nside=nside, fwhm=fwhm, alpha=alpha, pol_noise=noise, lmax=lmax,
                                  kinds=("saddle", "max", "min"), fields=("Qr", "Ur"), size=size, npix=args.npix,
                                  nbins=args.n_bins, reductions=(bf.ensemble_reduction,))
        res = ensemble.run(task, ensemble.spawn_seeds(seed + 1, args.nsims), out_dir=out / "sims",
                           executor=args.local_workers or None, progress=_progress(args))
        timings["simulations"] = time.perf_counter() - t1
        per_kind = [fits["saddles, uniform"], fits["hot spots"], fits["cold spots"]]
        fits[f"joint (α̂ covariance, {args.nsims} sims)"] = bf.combine_alpha(per_kind, res.alpha_covariance,
                                                                            n_sims=args.nsims)
        fits[f"hot + cold (α̂ covariance, {args.nsims} sims)"] = bf.combine_alpha(
            per_kind[1:], res.alpha_covariance[1:, 1:], n_sims=args.nsims)
        cov = bf.SimulatedCovariance(vectors=ensemble.collect(out / "sims", args.nsims),
                                     layout=(("saddle", True), ("max", False), ("min", False)),
                                     n_bins=args.n_bins, r_max=0.5 * size, meta={"n_sims": args.nsims})
        for label, idx in (("saddles", [0]), ("hot + cold", [1, 2]), ("joint", [0, 1, 2])):
            sub = cov.subset(idx)
            if args.nsims > sub.dim + 2:
                fits[f"{label} (compressed covariance)"] = bf.fit_alpha_joint([joint[i] for i in idx], spec,
                                                                             covariance=sub)
            else:
                print(f"  note: {label} (compressed covariance) skipped: its {sub.dim} entries need more than "
                      f"{sub.dim + 2} simulations")
    timings["fits"] = time.perf_counter() - t0 - timings.get("simulations", 0.0)
    fisher = {}
    for label, eb in (("Fisher TB", False), ("Fisher TB+EB", True)):
        sn = bf.cl_signal_to_noise(spec, alpha, pol_noise=noise, fwhm=fwhm, lmax=min(lmax, spec.lmax),
                                   include_eb=eb) if alpha != 0 else math.nan
        unit = bf.cl_signal_to_noise(spec, 1e-3, pol_noise=noise, fwhm=fwhm, lmax=min(lmax, spec.lmax), include_eb=eb)
        fisher[label] = {"snr": sn, "sigma_deg": math.degrees(1e-3 / unit)}

    print(f"saddlestack birefringence -> {out}/  (true α = {args.alpha_deg:g}°, noise {noise:g} µK·arcmin, "
          f"nside {nside}, lmax {lmax})")
    print(f"  {'method':<38}{'N points':>10}{'α̂ [deg]':>11}{'σ(α) [deg]':>12}{'S/N':>7}{'χ²/dof':>8}")
    for label, post in fits.items():
        print(f"  {label:<38}{post.n_points:>10}{math.degrees(post.mean):>11.4f}{math.degrees(post.std):>12.4f}"
              f"{post.snr:>7.1f}{post.chi2_min / max(post.dof, 1):>8.2f}")
    for label, f in fisher.items():
        print(f"  {label:<38}{'':>10}{args.alpha_deg:>11.4f}{f['sigma_deg']:>12.4f}{f['snr']:>7.1f}")
    print("  (diagonal covariance = white noise per pixel / hits, the paper's: it ignores the CMB's own scatter "
          "in the stack, see χ²/dof)")
    summary = {"alpha_true_deg": args.alpha_deg, "pol_noise_uK_arcmin": noise, "nside": nside, "lmax": lmax,
               "fwhm_arcmin": args.fwhm_arcmin if args.sky is None else fwhm * ARCMIN, "seed": seed,
               "sky": args.sky, "size_deg": args.size_deg, "npix": args.npix, "n_bins": args.n_bins,
               "nsims": args.nsims, "fits": {k: v.as_dict() for k, v in fits.items()}, "fisher": fisher,
               "timings_s": timings}
    with atomic_path(out / "birefringence.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=float))
    from .plots import plot_alpha_posteriors

    gauss = {label: (alpha, math.radians(f["sigma_deg"])) for label, f in fisher.items()}
    png = plot_alpha_posteriors(fits, out / "birefringence.png", true_alpha=alpha, gaussians=gauss)
    print(f"  outputs: {out / 'birefringence.json'}, {png}")
    print("  timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return 0


def _reproduce(args) -> int:
    from pathlib import Path

    from .report import VERDICTS, verdict_class
    from .reproduce import reproduce

    if args.planck is not None:
        from .io import inspect_sky_file

        if not Path(args.planck).is_file():
            raise InputError(f"--planck {args.planck}: no such file")
        inspect_sky_file(args.planck)  # refuses a file that is not a HEALPix map before any work
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: the seed must be non-negative")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {args.out}: exists and is not a folder")
    res = reproduce(out, quick=args.quick, planck=args.planck, seed=args.seed, progress=_progress(args))
    names = {cls: name for name, cls in VERDICTS.items()}
    verdicts = [names.get(verdict_class(r["verdict"]), "other") for r in res["numbers"]]
    tally = {v: verdicts.count(v) for v in dict.fromkeys(verdicts)}
    settings = res["settings"]
    print(f"saddlestack reproduce -> {out}/report.html  (Nside {settings['nside']}, "
          f"{math.degrees(settings['fwhm']) * 60:.0f} arcmin, lmax {settings['lmax']}"
          f"{', map ' + args.planck if args.planck else ''})")
    print(f"  {len(verdicts)} numbers of the paper: " + ", ".join(f"{n} {v}" for v, n in tally.items()))
    print("  timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in res["timings_s"].items()))
    print("  outputs: " + ", ".join(res["outputs"]))
    return 0


def _terminate(signum, frame):
    raise Terminated(f"terminated by {signal.Signals(signum).name}")


def main(argv=None) -> int:
    """Entry point; returns the exit status: 0 ok, 2 bad input, 1 failure during the run.

    Errors are one line on stderr (the traceback only with ``-v``).
    """
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or an argparse usage error (2)
        return int(exc.code or 0)
    args.quiet = getattr(args, "quiet", False)
    args.verbose = getattr(args, "verbose", False)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)
    handlers = {"simulate": _simulate, "info": _info, "run": _run, "points": _points,
                "stack": _stack, "ensemble": _ensemble, "birefringence": _birefringence,
                "reproduce": _reproduce}
    previous = signal.signal(signal.SIGTERM, _terminate) if _main_thread() else None
    try:
        return handlers[args.command](args)
    except InputError as exc:
        print(f"saddlestack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (Exception, KeyboardInterrupt, Terminated) as exc:
        step = getattr(exc, "step", None)
        where = f" during step '{step}'" if step else ""
        log.debug("traceback", exc_info=True)
        print(f"saddlestack {args.command}: failed{where}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def console() -> None:
    """The ``saddlestack`` command (and ``python -m saddlestack``): :func:`main`, then exit
    without tearing the interpreter down (:func:`_exit_now`)."""
    _exit_now(main())


def _exit_now(status: int) -> None:
    """Exit with ``status`` once every thread has finished and the ``atexit`` handlers have
    run (logging's flush, the process pools' joins), without the rest of Python's finalisation.

    That finalisation tears every module down object by object: it took 0.66-1.06 s from the
    end of :func:`main` to the exit, against 0.16-0.22 s this way (four runs each at Nside 64;
    1.2 s against 0.3 s after one default run), with nothing left to write: every output is
    written atomically and its thread joined before :func:`main` returns. (Which part of the
    teardown costs most was not isolated.)
    """
    import atexit
    import threading

    run_exitfuncs = getattr(atexit, "_run_exitfuncs", None)
    if run_exitfuncs is None:  # another Python: its own finalisation
        sys.exit(status)
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # closed, or a broken pipe
            pass
    os._exit(status)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":  # pragma: no cover
    console()
