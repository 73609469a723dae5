"""Check: the default catalogue against ``refine="exhaustive"`` on one simulated full sky.

Issue 10's completeness target: Euler characteristic exactly 2 from the default catalogue, and
>= 99.9% of the exhaustive catalogue's points matched one to one. Prints, as one JSON line, the
counts, Euler characteristics and times of both searches, the one-to-one matches (mutual nearest
neighbours closer than 1e-6 rad, with their kinds), and where the exhaustive points the default
lacks sit: the distance to the nearest other exhaustive point and whether it is of the other
kind (a saddle beside an extremum). The exhaustive search seeds every pixel: at Nside 1024 it
takes minutes.

    python benchmarks/check_completeness.py --nside 256 --fwhm-arcmin 30 --seed 3 [--field E]
"""
import argparse
import json
import time

import healpy as hp
import numpy as np
from scipy.spatial import cKDTree

import saddlestack as ss


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nside", type=int, default=256)
    p.add_argument("--fwhm-arcmin", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--field", default="T", choices=["T", "E"])
    p.add_argument("--lmax", type=int, default=None, help="default: min(3 nside - 1, 3000)")
    args = p.parse_args()
    lmax = args.lmax or min(3 * args.nside - 1, 3000)
    spec = ss.camb_spectra("scalar", lmax=lmax)
    sky = ss.simulate_sky(spec, args.nside, fwhm=np.radians(args.fwhm_arcmin / 60), rng=args.seed, lmax=lmax)
    der = ss.derivatives(sky, field=args.field)
    out = {"nside": args.nside, "fwhm_arcmin": args.fwhm_arcmin, "seed": args.seed, "field": args.field,
           "lmax": lmax}
    cats = {}
    for name, refine in (("default", True), ("exhaustive", "exhaustive")):
        t = time.perf_counter()
        cats[name] = ss.find_critical_points(sky, field=args.field, refine=refine, derivs=der)
        out[name] = {"n": len(cats[name]), "euler": int(cats[name].euler),
                     "seconds": round(time.perf_counter() - t, 1)}
    d, e = cats["default"], cats["exhaustive"]
    vd, ve = hp.ang2vec(d.theta, d.phi), hp.ang2vec(e.theta, e.phi)
    dist, j = cKDTree(ve).query(vd)
    _, i = cKDTree(vd).query(ve)
    # two Newton searches converge on a root to within their tolerance (1e-9 rad): 1e-6 rad
    # (1/300 pixel at Nside 1024) separates the same root from a neighbour
    mutual = (dist < 1e-6) & (i[j] == np.arange(len(d)))
    out["matched"] = int(mutual.sum())
    out["matched_same_kind"] = int((mutual & (d.kind == e.kind[j])).sum())
    out["matched_fraction_of_exhaustive"] = round(float(mutual.sum() / len(e)), 6)
    out["default_only"] = int((~mutual).sum())
    miss = np.setdiff1d(np.arange(len(e)), j[mutual])
    out["exhaustive_only"] = int(miss.size)
    if miss.size:
        dd, nn = cKDTree(ve).query(ve[miss], k=2)
        pix = hp.nside2resol(args.nside)
        out["exhaustive_only_partner_pixels"] = {"median": round(float(np.median(dd[:, 1]) / pix), 3),
                                                 "max": round(float(dd[:, 1].max() / pix), 3)}
        out["exhaustive_only_beside_other_kind"] = int(np.count_nonzero(
            (e.kind[miss] == "saddle") != (e.kind[nn[:, 1]] == "saddle")))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
