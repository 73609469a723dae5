"""Is the theory comparison of ``saddlestack run`` right on ΛCDM skies? χ²/dof over an ensemble.

For N simulated skies: exact critical points → stacks on saddles (oriented) and on maxima
ν > 0, minima ν < 0 (random orientations) → compressed profiles compared with their models
through the jackknife covariance of ``theory.compare.compare_profiles``, as the run does.
Prints, per kind and profile, the mean χ²/dof over the skies with its standard error, the
mean amplitude A, and the Euler characteristic (2 for a complete catalogue). A correct
comparison gives χ²/dof ≈ 1 and A ≈ 1.

    python benchmarks/check_profile_chi2.py --nside 128 --fwhm-arcmin 90 --nsims 30
"""
import argparse
import time

import numpy as np

import saddlestack as ss
from saddlestack.spectra import default_lmax
from saddlestack.theory.compare import SPOT_THRESHOLDS, compare_profiles, compare_stack, region_of


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--nside", type=int, default=128)
    p.add_argument("--fwhm-arcmin", type=float, default=90.0)
    p.add_argument("--nsims", type=int, default=30)
    p.add_argument("--size-deg", type=float, default=4.0)
    p.add_argument("--npix", type=int, default=40)
    p.add_argument("--nbins", type=int, default=8)
    a = p.parse_args()
    fwhm, size = np.radians(a.fwhm_arcmin / 60), np.radians(a.size_deg)
    lmax = default_lmax(fwhm, a.nside)[0]
    spec = ss.camb_spectra("scalar", lmax=lmax)
    res, euler = {}, []
    t0, c0 = time.perf_counter(), time.process_time()
    for seed in range(a.nsims):
        sky = ss.simulate_sky(spec, a.nside, fwhm=fwhm, rng=seed, lmax=lmax)
        pts = ss.find_critical_points(sky, refine=True)
        euler.append(pts.euler)
        for kind in ("saddle", "max", "min"):
            sel, cut = pts.select(kind), SPOT_THRESHOLDS.get(kind, {})
            sel = sel[(sel.nu >= cut.get("nu_min", -np.inf)) & (sel.nu <= cut.get("nu_max", np.inf))]
            kw = dict(size=size, npix=a.npix)
            if kind != "saddle":
                kw.update(orientation="random", rng=seed)
            st = ss.stack(sky, sel, **kw)
            reg = region_of(sel)
            regions = [ss.stack(sky, sel[reg == r], **kw) for r in np.unique(reg)]
            comp = compare_profiles(st, compare_stack(st, spec, sky, **cut).model, regions, nbins=a.nbins)
            for name in comp.chi2:
                res.setdefault((kind, name), []).append((comp.chi2[name] / comp.dof[name], comp.amplitude[name]))
    print(f"Nside {a.nside}, {a.fwhm_arcmin:g}' beam, lmax {lmax}, {a.nsims} skies, {a.size_deg:g} deg x {a.npix}^2, "
          f"{a.nbins} radial bins; Euler characteristic {np.mean(euler):.0f} (2 if complete); "
          f"{time.perf_counter() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU")
    for (kind, name), rows in res.items():
        chi, amp = np.array(rows).T
        amp = amp[np.isfinite(amp)]
        a_text = f"A {amp.mean():.4f} ± {amp.std(ddof=1) / np.sqrt(amp.size):.4f}" if amp.size > 1 else "A -"
        print(f"  {kind:<7}{name:<8} chi2/dof {chi.mean():.2f} ± {chi.std(ddof=1) / np.sqrt(chi.size):.2f}   {a_text}")


if __name__ == "__main__":
    main()
