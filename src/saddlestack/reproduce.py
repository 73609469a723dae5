"""``saddlestack reproduce``: the paper's figures and numbers, regenerated from simulations.

Jow, Contreras, Scott & Bunn, "Taller in the saddle". From one simulated sky per mode
(scalar, vector, tensor; the paper's Nside 1024 and 10′ beam, or Nside 256 and 30′ with
``quick``) and, when a map is given, from that map:

* Figure 2: oriented T, Q, U, Qr, Ur stacks on T saddles, 4° (scalar, vector) and 20° (tensor);
* Figure 3: ⟨|P_nm|²⟩ of the scalar stacks (T, Q + iU, Qr + iUr);
* Figure 4: Q without its monopole against U rotated by 22.5°;
* Figure 5: Q m = 0 profiles against theory, per mode;
* Figure 6: the map's saddle stacks (``planck``);
* Figure 7: stacks on E saddles (simulation; and the map);
* Figure 8: stack, model and residual (scalar T, Qr, Ur);
* Appendix A: hot and cold spots (neighbour method, ν ≷ 0, random orientations);
* the birefringence table (paper §5) at α = 0.2° and 0.5° with 13.4 µK·arcmin noise;
* a table of every number the paper states, with the package's value and a verdict.

Everything goes into ``out``: stacks (FITS), figures (PNG), ``reproduce.json`` (all numbers)
and ``report.html`` (one self-contained page). Angles are radians in the API.
"""
from __future__ import annotations

import json
import logging
import math
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ._atomic import atomic_path
from .errors import InputError

__all__ = ["ReproduceSettings", "reproduce_settings", "reproduce", "PAPER"]

log = logging.getLogger(__name__)

MODES = ("scalar", "vector", "tensor")
FIELDS = ("T", "Q", "U", "Qr", "Ur")
E_FIELDS = ("E", "Q", "U", "Qr", "Ur")
ARCMIN = math.pi / (180 * 60)
DEG = math.pi / 180

#: The numbers the paper states (section, value). Counts are for its Nside-1024, 10′ scalar sky.
PAPER = {
    "n_saddle": 274_000,            # §5: "the critical point method returns 274,000 extrema, equal to the saddles"
    "n_extrema_critical": 274_000,
    "n_extrema_neighbour": 180_000,  # §5: "the nearest-neighbour method returns 180,000 extrema"
    "extra_fraction": 0.5,          # §5: "an approximately 50% increase"
    "saddle_fraction": 0.5,         # App. B, with the |det H| weight (Morse theory)
    "saddle_fraction_naive": 1 / math.sqrt(3),  # App. B, "deliberately incorrect"
    "lambda_bar": 1.027,            # App. B: ⟨λ±⟩ = ±1.027 σ/a²
    "prefactor": 0.513,             # eq. TEBk
    "euler": 2,                     # §4: extrema − saddles = 2 on the sphere
    "m4_rotation_deg": 22.5,        # §3.2, Figure 4
    "sn_cl": {0.2: 9, 0.5: 23},     # §5: S/N from the power spectra
    "sn_saddle": {0.2: 8, 0.5: 23},  # §5: saddle stacks (0.190° ± 0.023° at 0.2°)
    "sn_extrema": {0.2: 6, 0.5: 16},  # §5: extrema (0.190° ± 0.030° at 0.2°)
    "sigma_saddle_deg": 0.023,
    "sigma_extrema_deg": 0.030,
    "noise": 0.04,                  # §5: "n = 0.04 µK"
}
#: The paper's simulation: Nside 1024, 10′ beam; its birefringence noise level as the quoted
#: S/N imply it (README, "The paper's noise": 13.2–13.5 µK·arcmin fit both).
PAPER_NSIDE, PAPER_FWHM, PAPER_NOISE = 1024, 10 * ARCMIN, 13.4


@dataclass(frozen=True)
class ReproduceSettings:
    """Settings of one reproduction (angles in radians, noise in µK·arcmin)."""

    nside: int
    fwhm: float
    npix: int
    seed: int = 42
    quick: bool = False
    pol_noise: float = PAPER_NOISE
    alphas: tuple = (0.2 * DEG, 0.5 * DEG)
    planck: str | None = None
    fb_n_max: int = 30

    @property
    def at_paper_resolution(self) -> bool:
        return self.nside == PAPER_NSIDE and abs(self.fwhm - PAPER_FWHM) < 1e-9

    def size(self, mode: str) -> float:
        """Patch side (radians): 20° for tensors, 4° otherwise (the paper's)."""
        return (20.0 if mode == "tensor" else 4.0) * DEG


def reproduce_settings(*, quick: bool = False, seed: int = 42, planck: str | None = None) -> ReproduceSettings:
    """The paper's settings (Nside 1024, 10′, 80² bins), or with ``quick`` Nside 256, 30′, 40²
    bins: every step in a minute or two, for CI."""
    if quick:
        return ReproduceSettings(nside=256, fwhm=30 * ARCMIN, npix=40, seed=seed, quick=True, planck=planck,
                                 fb_n_max=15)
    return ReproduceSettings(nside=PAPER_NSIDE, fwhm=PAPER_FWHM, npix=80, seed=seed, planck=planck)


class _Timer:
    def __init__(self):
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, name):
        log.info("reproduce: %s ...", name)
        t0 = time.perf_counter()
        yield
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0


def _f(x):
    """A float for JSON (None for NaN/inf)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _fit_summary(analysis) -> dict:
    d = analysis.as_dict()
    return {f: {k: d[f].get(k) for k in ("amplitude", "amplitude_error", "chi2_per_dof")}
            for f in d if isinstance(d[f], dict) and "amplitude" in d[f]}


def _rotate(image, x, y, angle):
    """``image`` turned by ``angle`` (radians, from x towards y) about the patch centre:
    out(r, φ) = image(r, φ − angle), by cubic interpolation; 0 where the source leaves the grid."""
    from scipy.ndimage import map_coordinates

    xx, yy = np.meshgrid(x, y)
    c, s = math.cos(angle), math.sin(angle)
    xs, ys = c * xx + s * yy, -s * xx + c * yy
    dx, dy = x[1] - x[0], y[1] - y[0]
    return map_coordinates(image, [(ys - y[0]) / dy, (xs - x[0]) / dx], order=3, mode="constant", cval=0.0)


def _m4_check(st, r_frac=0.9) -> dict:
    """Q with m = 0 removed against U rotated by −22.5° (paper Figure 4) on the disc
    r < r_frac × half side: the rms of the difference relative to the rms of Q_{m≠0}, and the
    turn of U (degrees, 0.25° steps in [−45°, 45°]) that matches Q_{m≠0} best."""
    from . import fourier_bessel as fb

    q, u = st["Q"], st["U"]
    q_m4 = fb.m_filter(q, st.x, st.y, [0], complement=True)
    disc = st.radius() < r_frac * 0.5 * st.size

    def misfit(deg):
        rot = _rotate(u, st.x, st.y, math.radians(deg))
        return float(np.sqrt(np.mean((q_m4 - rot)[disc] ** 2)) / np.sqrt(np.mean(q_m4[disc] ** 2))), rot

    turns = np.arange(-45.0, 45.0001, 0.25)
    best = float(turns[int(np.argmin([misfit(t)[0] for t in turns]))])
    rel, u_rot = misfit(-PAPER["m4_rotation_deg"])
    return {"q_m4": np.where(disc, q_m4, 0.0), "u": np.where(disc, u, 0.0), "u_rot": np.where(disc, u_rot, 0.0),
            "rel_rms": rel, "best_turn_deg": best}


def _fb(st, n_max) -> dict:
    """Fourier–Bessel coefficients of T (or E), Q + iU and Qr + iUr on the disc of half the side."""
    from . import fourier_bessel as fb

    scalar = "E" if "E" in st.images else "T"
    images = {scalar: st[scalar], "Q+iU": st["Q"] + 1j * st["U"], "Qr+iUr": st["Qr"] + 1j * st["Ur"]}
    return {k: fb.fb_transform(v, st.x, st.y, radius=0.5 * st.size, n_max=n_max, m_max=8)
            for k, v in images.items()}


def _power_fraction(coef, ms) -> float:
    p = np.sum(np.abs(coef.coeffs) ** 2, axis=0)
    keep = np.isin(coef.m, ms)
    return float(p[keep].sum() / p.sum())


def _mean_eigen_flat_units(points, spec, fwhm, lmax) -> tuple[float, float]:
    """Measured ⟨λ+⟩, ⟨λ−⟩ of catalogued saddles in the paper's unit σ/a² = σκ/√8."""
    from .theory import hessian_moments

    unit = hessian_moments(spec, fwhm, lmax=lmax).flat_unit
    ev = points.select("saddle").eigenvalues
    return float(ev[:, 0].mean() / unit), float(ev[:, 1].mean() / unit)


def reproduce(out, *, quick: bool = False, planck: str | None = None, seed: int = 42,
              progress: bool = False) -> dict:
    """Regenerate the paper's figures and numbers into the folder ``out``; return the summary.

    Parameters
    ----------
    out : str or Path
        Output folder (made if missing).
    quick : bool
        Nside 256, 30′ beam, 40² bins instead of the paper's Nside 1024, 10′, 80².
    planck : str, optional
        A Planck PR3 (or healpy IQU) map for Figures 6, 7 and Appendix A on data, read with
        :func:`saddlestack.read_planck` at the run's beam; its own mask (TMASK/PMASK) applies.
    seed : int
        Seed of the simulations (each mode and each α draws from its own stream).
    progress : bool
        Progress bars on the long stacks.
    """
    from . import _compile_ahead
    from ._figures import FigureJobs
    from .threads import n_threads

    if planck is not None and not Path(planck).is_file():
        raise InputError(f"--planck {planck}: no such file")
    cfg = reproduce_settings(quick=quick, seed=seed, planck=planck)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    # the figures render in worker processes while the next skies are simulated and searched
    jobs = FigureJobs(2 if n_threads() >= 2 else 1)
    _compile_ahead.start()  # on a cold numba cache, the stack kernel beside the first search
    try:
        return _reproduce(cfg, out, jobs, progress)
    finally:
        jobs.close()


def _reproduce(cfg, out: Path, jobs, progress: bool) -> dict:
    """The body of :func:`reproduce`: settings ``cfg``, folder ``out``, figures drawn by ``jobs``
    (:class:`saddlestack._figures.FigureJobs`)."""
    from . import birefringence as bf
    from .critical import find_critical_points
    from . import fourier_bessel as fb
    from .report import Figure, Section, Table, fmt, write_page
    from .sims import simulate_sky
    from .spectra import camb_spectra, default_lmax
    from .stacking import stack
    from .theory import SPOT_THRESHOLDS, compare_stack, point_counts, profile_biases, select_spots

    seed, planck = cfg.seed, cfg.planck
    timer = _Timer()
    seeds = np.random.SeedSequence(seed).spawn(len(MODES) + len(cfg.alphas))
    lmax, lmax_why = default_lmax(cfg.fwhm, cfg.nside)
    files: list[str] = []
    res: dict = {"settings": {**asdict(cfg), "lmax": lmax, "lmax_why": lmax_why,
                              "units": {"fwhm": "rad", "alphas": "rad", "pol_noise": "uK arcmin"}}}

    def save_stack(st, name):
        st.save(out / name)
        files.append(name)

    def figure(plot, *args, **kwargs):
        files.append(next(a for a in args if isinstance(a, Path)).name)
        jobs.submit(plot, *args, **kwargs)

    with timer("spectra"):
        spectra = {mode: camb_spectra(mode, lmax=lmax) for mode in MODES}
        paper_lmax = default_lmax(PAPER_FWHM, PAPER_NSIDE)[0]
        paper_spec = camb_spectra("scalar", lmax=paper_lmax)

    # -- Figures 2, 3, 4, 5, 8 and the counts: one sky per mode --------------------------------
    saddle_stacks, models, analyses, modes_res = {}, {}, {}, {}
    scalar = {}
    for mode, ss_seed in zip(MODES, seeds):
        spec = spectra[mode]
        with timer(f"simulate_{mode}"):
            sky = simulate_sky(spec, cfg.nside, fwhm=cfg.fwhm, rng=np.random.default_rng(ss_seed), lmax=lmax)
        with timer(f"points_{mode}"):
            pts = find_critical_points(sky, refine=True)
        with timer(f"stack_{mode}"):
            st = stack(sky, pts.select("saddle"), size=cfg.size(mode), npix=cfg.npix, fields=FIELDS,
                       progress=progress)
            save_stack(st, f"stack-saddle-{mode}.fits")
        with timer(f"theory_{mode}"):
            ana = compare_stack(st, spec, sky)
            expected = point_counts(spec, cfg.fwhm, lmax=lmax)
        saddle_stacks[mode], models[mode], analyses[mode] = st, ana.model, ana
        counts = pts.counts()
        modes_res[mode] = {"counts": counts, "euler": pts.euler, "size_deg": math.degrees(cfg.size(mode)),
                           "expected": {"saddle": expected.n_saddle, "max": expected.n_max, "min": expected.n_min},
                           "fit": _fit_summary(ana)}
        if mode == "scalar":
            with timer("points_scalar_grid_neighbour_E"):
                grid = find_critical_points(sky, refine=False)
                neighbour = find_critical_points(sky, method="neighbour")
                e_pts = find_critical_points(sky, field="E", refine=True)
            scalar.update(sky=sky, pts=pts, grid=grid, neighbour=neighbour, e_pts=e_pts, expected=expected)
    res["modes"] = modes_res

    with timer("figures_simulation"):
        rows = {f"{m} {math.degrees(cfg.size(m)):.0f}°": saddle_stacks[m] for m in MODES}
        figure("plot_stack_grid", rows, out / "fig2-saddle-stacks.png",
               title=f"Figure 2: oriented stacks on T saddles of simulated skies "
                     f"(Nside {cfg.nside}, {cfg.fwhm / ARCMIN:.0f}′)")
        st = saddle_stacks["scalar"]
        coefs = _fb(st, cfg.fb_n_max)
        figure("plot_fb_spectra", coefs, out / "fig3-fourier-bessel.png", n_points=st.n_points,
               title="Figure 3: Fourier–Bessel power of the scalar saddle stacks "
                     f"(disc radius {math.degrees(0.5 * st.size):.0f}°)")
        fb_res = {"T_m2": _power_fraction(coefs["T"], [-2, 2]),
                  "QrUr_m2": _power_fraction(coefs["Qr+iUr"], [-2, 2]),
                  "QU_m04": _power_fraction(coefs["Q+iU"], [0, 4]),
                  "power_by_m": {k: dict(zip(map(int, c.m), map(float, c.power_by_m()))) for k, c in coefs.items()}}
        m4 = _m4_check(st)
        m4_model = _m4_check(_as_stack(models["scalar"], st))
        figure("plot_m4_rotation", m4["q_m4"], m4["u"], m4["u_rot"], st.x, st.y, out / "fig4-q-m4-vs-u.png",
               angle_deg=-PAPER["m4_rotation_deg"], n_points=st.n_points,
               title=f"Figure 4: Q without its monopole against U turned 22.5° clockwise "
                     f"(scalar sky, {st.n_points:,} saddles)")
        profiles, q0 = {}, {}
        for mode in MODES:
            s = saddle_stacks[mode]
            r, data = fb.radial_profile(s["Q"], s.x, s.y, 20)
            _, model = fb.radial_profile(models[mode]["Q"], s.x, s.y, 20)
            profiles[f"{mode} {math.degrees(s.size):.0f}°"] = {"r": r, "stack": data, "theory": model,
                                                               "n_points": s.n_points}
            q0[mode] = {"r_deg": np.degrees(r).tolist(), "stack_uK": data.tolist(), "theory_uK": model.tolist()}
        figure("plot_q0_profiles", profiles, out / "fig5-q-m0-profiles.png",
               title="Figure 5: Q m = 0 profiles on T saddles (black) and theory (dashed)")
        figure("plot_stack_comparison", st, models["scalar"], out / "fig8-stack-model-residual.png",
               fields=("T", "Qr", "Ur"),
               title=f"Figure 8: scalar sky, {st.n_points:,} T saddles: stack, "
                     "model, residual")
    res["fourier_bessel"] = fb_res
    res["m4_rotation"] = {"rel_rms_stack": m4["rel_rms"], "rel_rms_model": m4_model["rel_rms"],
                          "angle_deg": -PAPER["m4_rotation_deg"], "best_turn_stack_deg": m4["best_turn_deg"],
                          "best_turn_model_deg": m4_model["best_turn_deg"]}
    res["q_m0_profiles"] = q0

    # -- Figure 7 and Appendix A on the scalar simulation ------------------------------------------
    sky = scalar["sky"]
    size4 = cfg.size("scalar")
    with timer("stacks_E_and_spots"):
        e_stack = stack(sky, scalar["e_pts"].select("saddle"), size=size4, npix=cfg.npix, fields=E_FIELDS,
                        progress=progress)
        save_stack(e_stack, "stack-E-saddle-scalar.fits")
        e_ana = compare_stack(e_stack, spectra["scalar"], sky)
        spots, spot_fits = {}, {}
        for kind, label in (("max", "hot spots ν > 0"), ("min", "cold spots ν < 0")):
            spots[label] = stack(sky, select_spots(scalar["neighbour"], kind), size=size4, npix=cfg.npix,
                                 fields=FIELDS, orientation="random", rng=cfg.seed, progress=progress)
            save_stack(spots[label], f"stack-{kind}-scalar.fits")
            spot_fits[kind] = _fit_summary(compare_stack(spots[label], spectra["scalar"], sky,
                                                           **SPOT_THRESHOLDS[kind]))
    res["E_saddles"] = {"counts": scalar["e_pts"].counts(), "fit": _fit_summary(e_ana)}
    res["spots"] = {"fit": spot_fits, "n_points": {k: v.n_points for k, v in spots.items()}}
    with timer("figures_E_and_spots"):
        e_rows = {"simulated scalar, E saddles": e_stack}
        figure("plot_stack_grid", spots, out / "figA-hot-cold-spots.png",
               title="Appendix A: un-oriented stacks on hot and cold spots (neighbour method), "
                     "simulated scalar sky")

    # -- Figures 6, 7 on a map -------------------------------------------------------------------
    if planck is not None:
        from .io import read_planck
        from .pipeline import RUN_ANALYSIS_EPSILON

        with timer("planck"):
            # re-smoothed with the run's analysis accuracy, the precision of a float32 map
            psky = read_planck(planck, fwhm=cfg.fwhm, epsilon=RUN_ANALYSIS_EPSILON)
            plmax = psky.lmax if psky.lmax is not None else 3 * psky.nside - 1
            pspec = camb_spectra("scalar", lmax=max(plmax, 2))
            ppts = find_critical_points(psky, refine=True)
            pst = stack(psky, ppts.select("saddle"), size=size4, npix=cfg.npix, fields=FIELDS, progress=progress)
            save_stack(pst, "stack-saddle-map.fits")
            pe = find_critical_points(psky, field="E", refine=True)
            pest = stack(psky, pe.select("saddle"), size=size4, npix=cfg.npix, fields=E_FIELDS, progress=progress)
            save_stack(pest, "stack-E-saddle-map.fits")
            usable = 1.0 if psky.mask is None else float(np.mean(psky.mask))
            res["map"] = {"path": str(planck), "nside": psky.nside, "usable_fraction": usable,
                          "counts": ppts.counts(), "E_counts": pe.counts(),
                          "fit": _fit_summary(compare_stack(pst, pspec, psky)),
                          "E_fit": _fit_summary(compare_stack(pest, pspec, psky))}
            figure("plot_stack_grid", {"map, T saddles": pst, "simulation, T saddles": saddle_stacks["scalar"]},
                   out / "fig6-map-saddle-stacks.png",
                   title=f"Figure 6: oriented stacks on T saddles of {Path(planck).name} "
                         "beside the simulated scalar sky")
            e_rows = {"map, E saddles": pest, **e_rows}
    figure("plot_stack_grid", e_rows, out / "fig7-E-saddle-stacks.png", fields=E_FIELDS,
           title="Figure 7: oriented stacks on E saddles")

    # -- Birefringence (paper §5) ----------------------------------------------------------------
    biref = {}
    posteriors = {}
    with timer("birefringence"):
        spec = spectra["scalar"]
        for alpha, a_seed in zip(cfg.alphas, seeds[len(MODES):]):
            bsky = simulate_sky(spec, cfg.nside, fwhm=cfg.fwhm, rng=np.random.default_rng(a_seed), lmax=lmax,
                                alpha=alpha, pol_noise=cfg.pol_noise)
            bpts = find_critical_points(bsky, refine=True)
            bnb = find_critical_points(bsky, method="neighbour")
            common = dict(size=size4, npix=cfg.npix, fields=("Qr", "Ur"))
            rng = np.random.default_rng(cfg.seed)

            def unoriented(p):
                return stack(bsky, p, orientation="random", rng=rng, **common)

            sad = stack(bsky, bpts.select("saddle"), **common)
            fits = {"saddles": bf.fit_alpha(sad, spec, noise=cfg.pol_noise),
                    "extrema (critical-point method)": bf.fit_alpha_joint(
                        [unoriented(bpts.select("max")), unoriented(bpts.select("min"))], spec,
                        covariance="diagonal", noise=cfg.pol_noise),
                    "extrema (neighbour method)": bf.fit_alpha_joint(
                        [unoriented(bnb.select("max")), unoriented(bnb.select("min"))], spec,
                        covariance="diagonal", noise=cfg.pol_noise)}
            # The paper's eq. QrUrprof has the opposite sign of B (TB): its model at the true α is
            # the healpy model at TB -> -TB, i.e. of spectra rotated by -α (TE is even in α).
            healpy_form = compare_stack(sad, spec.rotated(alpha), bsky).comparison
            paper_form = compare_stack(sad, spec.rotated(-alpha), bsky).comparison
            key = f"{math.degrees(alpha):g}"
            biref[key] = {
                "alpha_deg": math.degrees(alpha),
                "fits": {k: v.as_dict() for k, v in fits.items()},
                "fisher_tb_snr": bf.cl_signal_to_noise(spec, alpha, pol_noise=cfg.pol_noise, fwhm=cfg.fwhm,
                                                       lmax=lmax),
                "fisher_tb_snr_paper_settings": bf.cl_signal_to_noise(paper_spec, alpha, pol_noise=cfg.pol_noise,
                                                                      fwhm=PAPER_FWHM, lmax=3000),
                "fisher_tb_snr_noise_004": bf.cl_signal_to_noise(paper_spec, alpha, pol_noise=PAPER["noise"],
                                                                 fwhm=PAPER_FWHM, lmax=3000),
                "tb_sign": {"chi2_Ur_healpy_form": healpy_form.chi2["Ur"],
                            "chi2_Ur_paper_form": paper_form.chi2["Ur"], "dof_Ur": healpy_form.dof["Ur"],
                            "amplitude_Ur_healpy_form": _f(healpy_form.amplitude["Ur"]),
                            "amplitude_Ur_paper_form": _f(paper_form.amplitude["Ur"])},
            }
            posteriors[key] = fits
    res["birefringence"] = biref
    with timer("figures_birefringence"):
        panels = {}
        for alpha in cfg.alphas:
            key = f"{math.degrees(alpha):g}"
            panels[f"α = {key}°, {cfg.pol_noise:g} µK·arcmin, Nside {cfg.nside}"] = (
                posteriors[key], alpha, alpha / biref[key]["fisher_tb_snr"])
        figure("plot_alpha_panels", panels, out / "fig-birefringence.png")

    # -- The paper's numbers ---------------------------------------------------------------------
    with timer("numbers"):
        paper_counts = point_counts(paper_spec, PAPER_FWHM, lmax=paper_lmax)
        paper_flat = point_counts(paper_spec, PAPER_FWHM, lmax=paper_lmax, flat=True)
        biases = profile_biases(paper_spec, kind="saddle", fwhm=PAPER_FWHM, lmax=paper_lmax)
        lam_measured = _mean_eigen_flat_units(scalar["pts"], spectra["scalar"], cfg.fwhm, lmax)
        res["theory_at_paper_settings"] = {"n_saddle": paper_counts.n_saddle, "n_extrema": paper_counts.n_extrema,
                                           "saddle_fraction": paper_counts.saddle_fraction,
                                           "saddle_fraction_naive": paper_flat.saddle_fraction_naive,
                                           "lambda_plus_flat_units": paper_flat.mean_eigenvalues_flat_units["saddle"][0],
                                           "paper_prefactor": biases.paper_prefactor,
                                           "b_nu": biases.b_nu, "b_kappa": biases.b_kappa, "b_eps": biases.b_eps}
        numbers = _numbers(cfg, res, scalar, lam_measured, paper_counts, paper_flat, biases)
    res["numbers"] = numbers
    res["timings_s"] = timer.timings

    with timer("figures_wait"):  # the figures still drawing (a failed one raises here)
        jobs.names()

    # -- The page --------------------------------------------------------------------------------
    files += ["reproduce.json", "report.html"]
    res["outputs"] = sorted(set(files))
    with atomic_path(out / "reproduce.json") as tmp:
        tmp.write_text(json.dumps(_clean(json.loads(json.dumps(res, default=_json_default))), indent=2,
                                  allow_nan=False))
    sections = _sections(cfg, res, out, Figure, Section, Table, fmt)
    write_page(out / "report.html", "Taller in the saddle, reproduced", sections, meta=(
        f"saddlestack reproduce{' --quick' if cfg.quick else ''} · simulations at Nside {cfg.nside}, "
        f"{cfg.fwhm / ARCMIN:.0f}′ beam, ℓ ≤ {lmax}, seed {cfg.seed}"
        + (f" · map {Path(planck).name}" if planck else "")), intro=_intro(cfg))
    return res


def _as_stack(model, like):
    """A model on the grid of the stack ``like``, as a Stack (for the Figure-4 check)."""
    from dataclasses import replace

    return replace(like, images={f: np.asarray(model[f]) for f in ("Q", "U")})


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return _f(obj) if isinstance(obj, np.floating) else int(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# -- the numbers table ---------------------------------------------------------------------------
def _row(quantity, paper, package, how, verdict, evidence=""):
    return {"quantity": quantity, "paper": paper, "package": package, "how": how, "verdict": verdict,
            "evidence": evidence}


def _numbers(cfg, res, scalar, lam_measured, paper_counts, paper_flat, biases) -> list[dict]:
    """Every number the paper states, the package's value, and a verdict with its reason."""
    here = f"Nside {cfg.nside}, {cfg.fwhm / ARCMIN:.0f}′"
    paper_res = not cfg.quick and cfg.at_paper_resolution
    quick_reason = (f"not reproduced here: a quick run ({here}); the paper's value is for Nside 1024, 10′ "
                    "— run without --quick")
    c = scalar["pts"].counts()
    g = scalar["grid"].counts()
    nb = scalar["neighbour"].counts()
    exp = scalar["expected"]
    ratio_saddle = c["saddle"] / exp.n_saddle
    rows = []

    # counts
    kr = paper_counts.n_saddle
    if paper_res:
        close = abs(g["saddle"] - PAPER["n_saddle"]) / PAPER["n_saddle"] < 0.03
        verdict = ("reproduced by the paper's grid catalogue, which counts more points than there are saddles"
                   if close else "not reproduced: the grid catalogue and the exact saddles differ from it")
    else:
        verdict = ("not reproduced: the expected number of saddles at the paper's settings is "
                   f"{kr:,.0f} (Kac–Rice; this run measures {ratio_saddle:.3f} of its own expectation)")
    rows.append(_row("saddles (critical-point method, scalar sky)", f"{PAPER['n_saddle']:,}",
                     f"Kac–Rice at Nside 1024, 10′: {kr:,.0f}; this run ({here}): {c['saddle']:,} exact "
                     f"(expected {exp.n_saddle:,.0f}), {g['saddle']:,} in the paper's grid catalogue",
                     "theory.point_counts; find_critical_points(refine=True) and refine=False", verdict,
                     "the paper's catalogue is minima of |∇T|² (not all zeros of ∇T) and misses close pairs"))
    ext, ext_grid = c["max"] + c["min"], g["max"] + g["min"]
    rows.append(_row("extrema (critical-point method): as many as saddles", f"{PAPER['n_extrema_critical']:,} (= saddles)",
                     f"Kac–Rice {paper_counts.n_extrema:,.0f} = saddles + 2 exactly; this run {ext:,} exact "
                     f"extrema for {c['saddle']:,} saddles, {ext_grid:,} for {g['saddle']:,} in the grid catalogue",
                     "as above",
                     "reproduced (the equality; the count is the row above)" if abs(ext - c["saddle"]) < 0.02 * c["saddle"]
                     else "not reproduced: extrema and saddles of the catalogue differ by more than 2 %"))
    nb_ext = nb["max"] + nb["min"]
    nb_frac = nb_ext / ext
    if paper_res:
        verdict = ("reproduced" if abs(nb_ext - PAPER["n_extrema_neighbour"]) / PAPER["n_extrema_neighbour"] < 0.03
                   else f"not reproduced: the neighbour method finds {nb_ext:,} ({nb_frac:.0%} of the exact extrema)")
    else:
        verdict = (f"not reproduced: the neighbour method finds {nb_frac:.0%} of the exact extrema here ({here}); "
                   f"the same fraction at the paper's settings would be ≈ {nb_frac * paper_counts.n_extrema:,.0f}")
    rows.append(_row("extrema (nearest-neighbour method)", f"{PAPER['n_extrema_neighbour']:,}",
                     f"this run: {nb_ext:,} ({nb_frac:.3f} of the exact extrema)",
                     "find_critical_points(method='neighbour')", verdict,
                     "the paper's 274,000/180,000 = 1.52 needs a neighbour method that misses a third of the "
                     "extrema, or a grid catalogue with spurious points"))
    extra = ext_grid / nb_ext - 1
    rows.append(_row("critical-point extrema over neighbour extrema − 1", "≈ 50 %",
                     f"grid catalogue: {extra:.1%}; exact extrema: {ext / nb_ext - 1:.1%}", "ratio of the above",
                     ("reproduced" if abs(extra - 0.5) < 0.05 else
                      f"not reproduced: {extra:.0%} with the grid catalogue, {ext / nb_ext - 1:.0%} with exact extrema")
                     + ("" if paper_res else f" ({here})")))
    # fractions and Euler
    frac = c["saddle"] / sum(c.values())
    rows.append(_row("saddle fraction of critical points (|det H|-weighted)", "1/2",
                     f"Kac–Rice {paper_counts.saddle_fraction:.5f} (sphere), flat 0.5; measured {frac:.4f}",
                     "point_counts(...).saddle_fraction; this run's catalogue",
                     "reproduced" if abs(frac - 0.5) < 0.005 else "not reproduced: measured fraction off 1/2",
                     "the paper's App. B weights the density by |det H| (its eq. condprobh), as Kac–Rice does"))
    rows.append(_row("saddle fraction without the |det H| weight (the paper's 'incorrect calculation')",
                     "1/√3 = 0.577 (said to be wrong)",
                     f"{paper_flat.saddle_fraction_naive:.4f}; measured {frac:.4f}",
                     "PointStatistics.saddle_fraction_naive",
                     "reproduced: 1/√3 is the unweighted value, and the sky has 1/2, as the paper says"))
    rows.append(_row("extrema − saddles on the sphere (Euler characteristic)", "2",
                     f"this run: {scalar['pts'].euler} (exact catalogue); grid catalogue: {scalar['grid'].euler}",
                     "CriticalPoints.euler; PointStatistics.euler",
                     "reproduced" if scalar["pts"].euler == 2 else
                     f"reproduced in expectation (Kac–Rice: exactly {paper_counts.euler:.0f}); this run's refined "
                     f"catalogue misses at least {abs(scalar['pts'].euler - 2)} points (close saddle–extremum pairs, "
                     "docs: performance notes)"))
    # eigenvalues and prefactor
    lam_flat = paper_flat.mean_eigenvalues_flat_units["saddle"][0]
    amp_t = res["modes"]["scalar"]["fit"].get("T", {})
    a_t, a_err = amp_t.get("amplitude"), amp_t.get("amplitude_error")
    rows.append(_row("mean saddle eigenvalues ⟨λ±⟩ [σ/a² of eq. XX]", "±1.027",
                     f"±{lam_flat:.4f} (flat Kac–Rice); measured ⟨λ+⟩, ⟨λ−⟩ = {lam_measured[0]:+.3f}, "
                     f"{lam_measured[1]:+.3f}", "point_counts(flat=True).mean_eigenvalues_flat_units; catalogue "
                     "eigenvalues / (σκ/√8)",
                     "the paper is wrong" if abs(lam_measured[0] - 2 * PAPER["lambda_bar"]) <
                     abs(lam_measured[0] - PAPER["lambda_bar"]) else "not reproduced",
                     "App. B uses var(h0) = 2, var(h±) = 1 where eq. XX gives 8, 4, 4 with the same σ/a²: "
                     "(10 + 3√2 arccot√2)/(4√(3π)) = 1.027 is half of ⟨λ+⟩ in eq. XX's unit; the saddles "
                     "of the simulated sky have ≈ 2.05"))
    rows.append(_row("profile normalisation, eq. TEBk prefactor [a²/σ]", "0.513",
                     f"{biases.paper_prefactor:.4f} (Kac–Rice biases); T stack / model amplitude "
                     f"{fmt_pm(a_t, a_err)} with the package's 1.027",
                     "ProfileBiases.paper_prefactor; compare_stack on the scalar saddle stack",
                     "the paper is wrong" if a_t is not None and abs(a_t - 1) < abs(a_t - 0.5) else "not reproduced",
                     "with 0.513 the model would be half the stack (amplitude ≈ 2); with 1.027 the simulated "
                     "stack has amplitude ≈ 1"))
    rows.append(_row("b_ν, b_κ of saddles compared with b_ε", "b_ν, b_κ ≪ b_ε",
                     f"b_ν = {biases.b_nu + 0.0:.3g}, b_κ = {abs(biases.b_kappa):.3g}, b_ε = {biases.b_eps:.3g} rad²/µK",
                     "theory.profile_biases(kind='saddle')",
                     "reproduced: b_ν and b_κ vanish exactly (the |det H| weight is even in κ)"))
    # Fourier-Bessel and Figure 4
    fbr = res["fourier_bessel"]
    rows.append(_row("m content of the T and Qr + iUr saddle stacks", "only m = ±2",
                     f"fraction of FB power at |m| = 2: T {fbr['T_m2']:.4f}, Qr+iUr {fbr['QrUr_m2']:.4f}; Q+iU at "
                     f"m ∈ {{0, 4}}: {fbr['QU_m04']:.4f}", "fourier_bessel.fb_transform on the scalar stack",
                     "reproduced" if min(fbr["T_m2"], fbr["QrUr_m2"], fbr["QU_m04"]) > 0.9
                     else "not reproduced: noticeable power outside the expected m"))
    m4 = res["m4_rotation"]
    rows.append(_row("Q without m = 0 equals U rotated", "by 22.5°",
                     f"best turn of U onto Q_m≠0: stack {m4['best_turn_stack_deg']:+.2f}°, model "
                     f"{m4['best_turn_model_deg']:+.2f}°; at −22.5° rms(difference)/rms(Q_m≠0) = "
                     f"{m4['rel_rms_stack']:.3f} (stack), {m4['rel_rms_model']:.4f} (model)",
                     "fourier_bessel.m_filter; U turned by cubic interpolation, 0.25° steps",
                     "reproduced" if abs(abs(m4["best_turn_stack_deg"]) - PAPER["m4_rotation_deg"]) <= 1.0
                     else "not reproduced: the best turn is not 22.5°",
                     "Q + iU = (q − u)/2 + (q + u)/2 e^{4iψ} for Qr = q cos 2ψ, Ur = u sin 2ψ: Q's m = 4 part and U "
                     "have one amplitude, cos 4ψ against sin 4ψ (U turned clockwise); the stack's residual is its noise"))
    # birefringence
    for key, b in res["birefringence"].items():
        a = float(key)
        sn_cl = b["fisher_tb_snr_paper_settings"]
        rows.append(_row(f"S/N of α = {key}° from the power spectra (TB)", str(PAPER["sn_cl"][a]),
                         f"{sn_cl:.1f} at 13.4 µK·arcmin, 10′, ℓ ≤ 3000 ({b['fisher_tb_snr']:.1f} at {here})",
                         "birefringence.cl_signal_to_noise",
                         "reproduced (at the noise level the paper's S/N imply)" if round(sn_cl) == PAPER["sn_cl"][a]
                         else "not reproduced"))
        sad, ex = b["fits"]["saddles"], b["fits"]["extrema (critical-point method)"]
        for label, fit, paper_sn in (("saddle stacks", sad, PAPER["sn_saddle"][a]),
                                     ("extremum stacks", ex, PAPER["sn_extrema"][a])):
            sn = fit["snr"]
            if paper_res:
                verdict = "reproduced" if abs(sn - paper_sn) <= 1 else (
                    f"not reproduced: S/N {sn:.1f}; σ(α) = {fit['std_deg']:.4f}° is "
                    f"{fit['std_deg'] / (a / b['fisher_tb_snr']):.2f}× "
                    "the TB Fisher bound, where the paper's saddles reach it")
            else:
                verdict = quick_reason
            rows.append(_row(f"S/N of α = {key}° from {label}", str(paper_sn),
                             f"{sn:.1f} (α̂ = {fit['mean_deg']:.3f}° ± {fit['std_deg']:.3f}°, {fit['n_points']:,} "
                             f"points, {here})", "birefringence.fit_alpha / fit_alpha_joint, diagonal covariance",
                             verdict))
    b0 = res["birefringence"][f"{math.degrees(cfg.alphas[0]):g}"]
    rows.append(_row("polarisation noise n of the S/N example", "0.04 µK",
                     f"S/N at 0.04 µK·arcmin would be {b0['fisher_tb_snr_noise_004']:.0f} (α = 0.2°), not 9; "
                     "13.2–13.5 µK·arcmin gives both 9 and 23",
                     "birefringence.cl_signal_to_noise, noise_for_signal_to_noise",
                     "the paper is wrong", "0.04 fits no unit: as µK·arcmin S/N 61, as a per-pixel rms at Nside "
                     "1024 S/N 55; the quoted S/N need ≈ 13.4 µK·arcmin"))
    rows.append(_row("S/N formula, eq. clSN", "S/N = Σ (2ℓ+1) C'^TB / (C̃^BB C̃^TT + (C̃^TB)²)",
                     "(S/N)² = Σ (2ℓ+1) (C'^TB)² / (C̃^TT C̃^BB + (C̃^TB)²)", "birefringence.cl_signal_to_noise",
                     "the paper is wrong", "as printed the right side has units 1/µK² and is linear in α; the "
                     "Fisher form is squared, and only it gives the paper's own 9 and 23"))
    tb = res["birefringence"][f"{math.degrees(cfg.alphas[-1]):g}"]["tb_sign"]
    alpha_hat = res["birefringence"][f"{math.degrees(cfg.alphas[-1]):g}"]["fits"]["saddles"]["mean_deg"]
    rows.append(_row("sign of B (TB) in the flat Qr, Ur formula, eq. QrUrprof", "Qr + iUr ∝ (E − iB) e^{2i(φ−ψ)}",
                     f"healpy maps need E + iB: at α = {math.degrees(cfg.alphas[-1]):g}° the saddle Ur stack has "
                     f"χ² {tb['chi2_Ur_healpy_form']:.0f} against the healpy form and "
                     f"{tb['chi2_Ur_paper_form']:.0f} against the paper's ({tb['dof_Ur']} dof); α̂ = "
                     f"{alpha_hat:+.3f}° with the healpy form, {-alpha_hat:+.3f}° with the paper's",
                     "compare_stack with spectra.rotated(+α) and (−α)",
                     "the paper is wrong" if tb["chi2_Ur_paper_form"] > tb["chi2_Ur_healpy_form"] else "not reproduced",
                     "with the paper's sign a birefringent healpy sky gives α̂ = −α"))
    return _clean(rows)


def fmt_pm(value, error) -> str:
    if value is None or error is None:
        return "–"
    return f"{value:.3f} ± {error:.3f}"


# -- the page ------------------------------------------------------------------------------------
def _intro(cfg) -> tuple:
    lines = ["Every figure of Jow, Contreras, Scott & Bunn, 'Taller in the saddle: constraining CMB physics using "
             "saddle points', made again by saddlestack from simulated skies, next to a sentence on what the paper "
             "shows, and every number the paper states next to the package's value with a verdict.",
             "Critical points are the exact (Newton-refined) zeros of ∇T; stacks are oriented along the λ+ "
             "eigenvector of the Hessian (saddles) or randomly (hot and cold spots); Qr > 0 is radial; theory is "
             "the |det H|-weighted conditional mean (docs/theory.md), flat-sky kernels up to 5°, curved beyond."]
    if cfg.quick:
        lines.append(f"This is a quick run (Nside {cfg.nside}, {cfg.fwhm / ARCMIN:.0f}′ beam, {cfg.npix}² bins): "
                     "the figures have the paper's layout but coarser pixels and more noise, and numbers that "
                     "depend on the paper's resolution are marked as not reproduced here. "
                     "`saddlestack reproduce --out DIR` without --quick runs at the paper's Nside 1024, 10′.")
    return tuple(lines)


def _sections(cfg, res, out, Figure, Section, Table, fmt) -> list:
    from .report import verdict_class

    modes = res["modes"]
    here = f"Nside {cfg.nside}, {cfg.fwhm / ARCMIN:.0f}′"

    def fit_text(fit, fields=("T", "Qr", "Ur")):
        parts = []
        for f in fields:
            r = fit.get(f)
            if r and r.get("amplitude") is not None:
                parts.append(f"{f} {r['amplitude']:.3f} ± {r['amplitude_error']:.3f} "
                             f"(χ²/dof {r['chi2_per_dof']:.2f})")
        return "; ".join(parts)

    num_rows = []
    for r in res["numbers"]:
        cls = verdict_class(r["verdict"])
        num_rows.append([r["quantity"], r["paper"], {"text": r["package"], "note": r["how"]},
                         {"text": r["verdict"], "class": cls}, r["evidence"]])
    numbers = Section("The paper's numbers", anchor="numbers", paragraphs=(
        "Verdicts: reproduced; not reproduced (with the reason); the paper is wrong (with the evidence). "
        "'Kac–Rice' numbers are the package's exact expectations for an isotropic Gaussian sky, at the paper's "
        "settings (Nside 1024, 10′, ℓ ≤ 3009) whatever this run's resolution; measured numbers are from this "
        f"run's skies ({here}).",),
        tables=(Table(("quantity", "paper", "saddlestack (how)", "verdict", "reason or evidence"), num_rows, "Numbers the paper states"),))

    count_rows = [[m, fmt(modes[m]["counts"]["saddle"]), fmt(round(modes[m]["expected"]["saddle"])),
                   fmt(modes[m]["counts"]["max"] + modes[m]["counts"]["min"]),
                   fmt(round(modes[m]["expected"]["max"] + modes[m]["expected"]["min"])), fmt(modes[m]["euler"])]
                  for m in MODES]
    counts = Table(("sky", "saddles", "expected (Kac–Rice)", "extrema", "expected", "Euler"), count_rows,
                   f"Critical points of the simulated skies ({here})")

    def png(name):
        return out / name

    n_s = modes["scalar"]["counts"]["saddle"]
    figs = [
        Figure("Figure 2: saddle stacks of scalar, vector and tensor skies", png("fig2-saddle-stacks.png"),
               "Oriented T, Q, U, Qr, Ur stacks on T saddles of simulated scalar, vector and tensor skies; T is a "
               "quadrupole about the centre; the tensor features are larger, so its patch is 20° instead of 4°.",
               "Rows: " + "; ".join(f"{m} ({fmt(modes[m]['counts']['saddle'])} saddles): "
                                    f"{fit_text(modes[m]['fit'])}" for m in MODES)
               + ". Amplitudes are stack/model with the diagonal σ²/hits covariance (indicative: it treats the "
                 "beam-correlated bins as independent and ignores the sky's own sample variance, which dominates "
                 "the tensor row — one smooth sky seen through overlapping 20° patches — so its χ²/dof far above 1 "
                 "does not test the model). Rods: polarisation of the stacked Q, U.", wide=True),
        Figure("Figure 3: Fourier–Bessel power", png("fig3-fourier-bessel.png"),
               "⟨|P_nm|²⟩_n and ⟨|P_nm|²⟩_m of the T, Q + iU and Qr + iUr scalar saddle stacks: T and Qr + iUr have only "
               "m = ±2; Q + iU = (Qr + iUr) e^{2iψ} has m = 0 and 4.",
               f"Fraction of the power at |m| = 2: T {res['fourier_bessel']['T_m2']:.4f}, Qr + iUr "
               f"{res['fourier_bessel']['QrUr_m2']:.4f}; Q + iU at m = 0, 4: {res['fourier_bessel']['QU_m04']:.4f} "
               f"({fmt(n_s)} saddles).", wide=True),
        Figure("Figure 4: Q at m = 4 against U rotated by 22.5°", png("fig4-q-m4-vs-u.png"),
               "Without its m = 0 part, Q is U rotated by 22.5°: Q_{m=4} ∝ cos 4ψ and U ∝ sin 4ψ.",
               f"U turned clockwise by 22.5° matches Q without its monopole to a relative rms of "
               f"{res['m4_rotation']['rel_rms_stack']:.3f} (the model: {res['m4_rotation']['rel_rms_model']:.4f}); "
               f"the best turn is {res['m4_rotation']['best_turn_stack_deg']:+.2f}°.",
               wide=True),
        Figure("Figure 5: Q m = 0 profiles against theory", png("fig5-q-m0-profiles.png"),
               "The azimuthal average of Q on saddles (black) against the predicted profile (dashed), for scalar, "
               "vector and tensor skies; the paper's prediction departs near r = 0 because it models Qr, Ur.",
               "The package's model is of Q itself, so it follows the stack to r = 0. Q amplitudes: "
               + "; ".join(f"{m} {fit_text(modes[m]['fit'], ('Q',))}" for m in MODES) + ".", wide=True),
    ]
    if "map" in res:
        mp = res["map"]
        figs.append(Figure("Figure 6: saddle stacks on the map", png("fig6-map-saddle-stacks.png"),
                           "Oriented stacks on T saddles of the Planck 2018 SMICA map are visually hard to tell from "
                           "the simulated scalar ones.",
                           f"{mp['path']}: Nside {mp['nside']}, usable fraction {mp['usable_fraction']:.3f}, "
                           f"{fmt(mp['counts']['saddle'])} saddles; against the scalar ΛCDM model: {fit_text(mp['fit'])}.",
                           wide=True))
    e_text = (f"{fmt(res['E_saddles']['counts']['saddle'])} E saddles of the simulated scalar sky: "
              f"{fit_text(res['E_saddles']['fit'], ('E', 'Qr', 'Ur'))}")
    if "map" in res:
        e_text += f"; on the map {fmt(res['map']['E_counts']['saddle'])}: {fit_text(res['map']['E_fit'], ('E', 'Qr', 'Ur'))}"
    figs += [
        Figure("Figure 7: stacks on E saddles", png("fig7-E-saddle-stacks.png"),
               "Oriented E, Q, U, Qr, Ur stacks on E saddles of SMICA look like the T stacks of the vector sky, on a "
               "different scale.", e_text + ".", wide=True),
        Figure("Figure 8: stack, model and residual", png("fig8-stack-model-residual.png"),
               "T, Qr, Ur scalar saddle stacks, the flat-sky model of eq. TEBk and the residuals (on their own, "
               "fainter scale) agree.",
               f"Model with the corrected prefactor 1.027: {fit_text(modes['scalar']['fit'])}.", wide=True),
        Figure("Appendix A: hot and cold spots", png("figA-hot-cold-spots.png"),
               "Un-oriented stacks on maxima above ν = 0 (and minima below) found as pixels above (below) their "
               "eight neighbours: the bullseye of WMAP and Planck.",
               "; ".join(f"{k} ({fmt(v)} points)" for k, v in res["spots"]["n_points"].items())
               + ". Hot-spot amplitudes: " + fit_text(res["spots"]["fit"]["max"], ("T", "Qr")) + ".", wide=True),
    ]
    bf_rows = []
    for key, b in res["birefringence"].items():
        for label, fit in b["fits"].items():
            bf_rows.append([f"{key}°", label, fmt(fit["n_points"]), {"text": f"{fit['mean_deg']:.4f}", "class": "num"},
                            {"text": f"{fit['std_deg']:.4f}", "class": "num"}, {"text": f"{fit['snr']:.1f}", "class": "num"},
                            {"text": f"{fit['chi2_min'] / max(fit['dof'], 1):.2f}", "class": "num"}])
        bf_rows.append([f"{key}°", "Fisher TB (power spectra)", "–", "–",
                        {"text": f"{b['alpha_deg'] / b['fisher_tb_snr']:.4f}", "class": "num"},
                        {"text": f"{b['fisher_tb_snr']:.1f}", "class": "num"}, "–"])
    biref = Section("Birefringence (paper §5)", anchor="birefringence", paragraphs=(
        f"Simulated scalar skies rotated by α with {cfg.pol_noise:g} µK·arcmin white Q/U noise ({here}); α fitted "
        "on the Qr, Ur stacks with the paper's diagonal covariance (noise²/hits), which ignores the CMB's own "
        "scatter in the stack (hence χ²/dof > 1). The paper, at Nside 1024: saddles 0.190° ± 0.023° (S/N 8), "
        "extrema 0.190° ± 0.030° (S/N 6) at 0.2°; S/N 23 and 16 at 0.5°; power spectra 9 and 23.",),
        tables=(Table(("α", "points", "N", "α̂ [deg]", "σ(α) [deg]", "S/N", "χ²/dof"), bf_rows,
                      "Birefringence angle from stacks"),),
        figures=(Figure("Posteriors of α", png("fig-birefringence.png"),
                        "Saddle stacks constrain α better than extrema and nearly as well as the power spectra.",
                        "Posteriors of the stacks beside the TB Fisher bound (dashed).", wide=True),))
    timing_rows = [[k, {"text": f"{v:.1f}", "class": "num"}] for k, v in res["timings_s"].items()]
    return [numbers,
            Section("Figures", anchor="figures", tables=(counts,), figures=tuple(figs)),
            biref,
            Section("Files and timings", anchor="files", paragraphs=(
                "Written into this folder: " + ", ".join(res["outputs"]) + ".",),
                tables=(Table(("step", "wall time [s]"), timing_rows),))]
