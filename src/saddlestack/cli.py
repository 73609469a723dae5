"""The ``saddlestack`` command line: ``simulate``, ``info``, ``points`` and ``run``.

Angles are given in arcmin or degrees here and converted to radians for the library.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys

import numpy as np

from .errors import InputError

log = logging.getLogger("saddlestack")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="saddlestack", description=(
        "Saddle points, extrema and oriented stacks of CMB maps (Jow et al., 'Taller in the saddle')."))
    p.add_argument("-q", "--quiet", action="store_true", help="only print errors and the final summary")
    sub = p.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="simulate a Gaussian T, Q, U sky from CAMB spectra")
    sim.add_argument("--mode", default="scalar", choices=["scalar", "vector", "tensor"])
    sim.add_argument("--nside", type=int, default=1024)
    sim.add_argument("--fwhm-arcmin", type=float, default=10.0, help="Gaussian beam FWHM [arcmin]")
    sim.add_argument("--seed", type=int, default=None)
    sim.add_argument("--lmax", type=int, default=None, help="band limit (default min(3 nside - 1, 3000))")
    sim.add_argument("--alpha-deg", type=float, default=0.0, help="birefringence angle [deg]")
    sim.add_argument("--pol-noise", type=float, default=0.0, help="white Q/U noise [µK arcmin]")
    sim.add_argument("--r", type=float, default=0.1, help="tensor-to-scalar ratio (tensor mode)")
    sim.add_argument("--unlensed", action="store_true", help="unlensed scalar spectra")
    sim.add_argument("--pixwin", action="store_true", help="apply the HEALPix pixel window")
    sim.add_argument("--out", required=True, help="output FITS file")

    pts = sub.add_parser("points", help="find saddles, maxima and minima of a sky")
    pts.add_argument("sky", help="sky FITS file (saddlestack or healpy layout)")
    pts.add_argument("--field", default="T", choices=["T", "E", "B"])
    pts.add_argument("--method", default="gradient", choices=["gradient", "neighbour"])
    pts.add_argument("--refine", action="store_true", help="Newton-refine to exact zeros of the gradient")
    pts.add_argument("--exhaustive", action="store_true", help="with --refine: seed every pixel (slow, complete)")
    pts.add_argument("--mask", default=None, help="HEALPix mask FITS (1 = usable)")
    pts.add_argument("--nu-min", type=float, default=None)
    pts.add_argument("--nu-max", type=float, default=None)
    pts.add_argument("--out", required=True, help="output catalogue (FITS table)")

    stk = sub.add_parser("stack", help="stack a sky around the points of a catalogue")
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
    stk.add_argument("--min-coverage", type=float, default=None, help="drop points whose patch is less usable")
    stk.add_argument("--tangential-positive", action="store_true",
                     help="Qr > 0 for tangential polarisation (WMAP 2011) instead of radial (the paper)")
    stk.add_argument("--seed", type=int, default=0, help="random orientations (with --unoriented)")
    stk.add_argument("--out", required=True, help="output stack (multi-extension FITS)")
    stk.add_argument("--png", default=None, help="also draw the stack into this PNG")

    info = sub.add_parser("info", help="describe a sky FITS file")
    info.add_argument("path")

    run = sub.add_parser("run", help="run the main job (default: the paper's simulated scalar sky)")
    run.add_argument("--out", default="saddlestack-out", help="output directory")
    run.add_argument("--mode", default="scalar", choices=["scalar", "vector", "tensor"])
    run.add_argument("--nside", type=int, default=1024)
    run.add_argument("--fwhm-arcmin", type=float, default=10.0)
    run.add_argument("--seed", type=int, default=42)
    run.add_argument("--alpha-deg", type=float, default=0.0)
    run.add_argument("--pol-noise", type=float, default=0.0)
    run.add_argument("--lmax", type=int, default=None)
    run.add_argument("--sky", default=None, help="use this sky FITS instead of simulating")
    run.add_argument("--field", default="T", choices=["T", "E"], help="stack on critical points of this field")
    run.add_argument("--grid", action="store_true",
                     help="stack on the paper's grid catalogue (minima of |grad T|^2) instead of the "
                          "Newton-refined critical points; its saddle stack sits ~9%% below theory")
    run.add_argument("--size-deg", type=float, default=None, help="patch side [deg] (default 4; 20 for tensors)")
    run.add_argument("--npix", type=int, default=80, help="stack bins per side")
    return p


def _simulate(args) -> int:
    from .sims import simulate_sky
    from .spectra import camb_spectra

    lmax = args.lmax if args.lmax is not None else min(3 * args.nside - 1, 3000)
    spec = camb_spectra(args.mode, lmax=max(lmax, 2), lensed=not args.unlensed, r=args.r)
    sky = simulate_sky(spec, args.nside, fwhm=math.radians(args.fwhm_arcmin / 60), rng=args.seed, lmax=lmax,
                       alpha=math.radians(args.alpha_deg), pol_noise=args.pol_noise, pixwin=args.pixwin)
    sky.write(args.out)
    print(f"wrote {args.out}: {sky!r}")
    return 0


def _points(args) -> int:
    from . import theory
    from .critical import find_critical_points
    from .io import read_mask, read_sky
    from .spectra import camb_spectra

    sky = read_sky(args.sky)
    mask = read_mask(args.mask, sky.nside) if args.mask else None
    refine = ("exhaustive" if args.exhaustive else True) if args.refine else False
    if args.exhaustive and not args.refine:
        raise InputError("--exhaustive only applies with --refine")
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
    from .io import read_mask, read_sky
    from .stacking import stack

    sky = read_sky(args.sky)
    points = CriticalPoints.load(args.points)
    if args.kind != "all":
        points = points.select(args.kind)
    mask = read_mask(args.mask, sky.nside) if args.mask else None
    fields = tuple(f.strip() for f in args.fields.split(",") if f.strip())
    result = stack(sky, points, size=math.radians(args.size_deg), npix=args.npix, oriented=not args.unoriented,
                   orientation="random" if args.unoriented else None, rng=args.seed, fields=fields,
                   method=args.method, mask=mask, min_coverage=args.min_coverage,
                   radial_sign=-1 if args.tangential_positive else 1, progress=not args.quiet)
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


def _run(args) -> int:
    from .pipeline import RunConfig, run_pipeline

    config = RunConfig(out=args.out, mode=args.mode, nside=args.nside, fwhm_arcmin=args.fwhm_arcmin,
                       seed=args.seed, alpha_deg=args.alpha_deg, pol_noise=args.pol_noise, lmax=args.lmax,
                       sky=args.sky, field=args.field, refine=not args.grid, size_deg=args.size_deg,
                       npix=args.npix, progress=not args.quiet)
    summary = run_pipeline(config)
    sky, pts = summary["sky"], summary["points"]
    print(f"saddlestack run -> {config.out}/")
    print(f"  sky: nside {sky['nside']}, fwhm {sky['fwhm_arcmin']:.1f} arcmin, lmax {sky['lmax']}, "
          f"rms T {sky['rms_uK']['T']:.1f} µK, Q {sky['rms_uK']['Q']:.2f} µK, U {sky['rms_uK']['U']:.2f} µK")
    print(f"  {config.field} critical points ({pts['method']}): {pts['saddle']} saddles, {pts['max']} maxima, "
          f"{pts['min']} minima (Euler {pts['euler']}); neighbour method: {pts['neighbour']['max']} hot, "
          f"{pts['neighbour']['min']} cold spots")
    for kind, st in summary["stacks"].items():
        peaks = ", ".join(f"{f} {v:.2f}" for f, v in st["peak_abs_uK"].items())
        print(f"  stack on {kind}: {st['n_points']} points; peak |value| [µK]: {peaks}")
    for kind, res in summary["theory"].items():
        fits = ", ".join(f"{f} {r['amplitude']:.3f}±{r['amplitude_error']:.3f} (χ²/dof {r['chi2_per_dof']:.2f})"
                         for f, r in res.items() if isinstance(r, dict) and math.isfinite(r.get("amplitude", math.nan)))
        print(f"  stack/theory on {kind} ({res['model']} sky): {fits}")
    print("  (amplitude of stack = A x model; errors and χ² from the diagonal rms/hits covariance: indicative)")
    print("  timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in summary["timings_s"].items()))
    print("  outputs: " + ", ".join(summary["outputs"]))
    return 0


def main(argv=None) -> int:
    """Entry point; returns the exit status (2 for bad input, with the reason on stderr)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    handlers = {"simulate": _simulate, "info": _info, "run": _run, "points": _points,
                "stack": _stack}
    try:
        return handlers[args.command](args)
    except InputError as exc:
        print(f"saddlestack {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
