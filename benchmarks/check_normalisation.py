"""Check the normalisation of the mean-stack model on simulated skies (issue 5).

For each seed: one Gaussian scalar sky (T, Q, U; beam ``--fwhm``, no pixel window, band
limit ``--lmax``), three critical-point catalogues of T (the paper's grid method, the
Newton-refined one, optionally the exhaustive one), oriented stacks of all saddles and
randomly oriented stacks of hot spots (maxima with ν > 0, refined and neighbour method),
each compared with ``theory.profiles.model_stack`` by a least-squares amplitude

    A = Σ d·m / Σ m²      (uniform weights over the patch bins; d stack, m model),

so A = 1 means the prediction is right. The pixel sampler averages each field over the
pixel centres that fall in a bin, so the model is averaged over each bin too (evaluated on
``--oversample``² sub-bin centres); the column "A_T centre" uses the model at the bin
centres instead, to show the size of that correction. Hot-spot T is fitted within
``--hot-radius`` of the centre (outside it the realisation scatter of the large-scale
ν > 0 plateau dominates); "Ur/Qr" is U_r projected on the Q_r model, zero without
birefringence; "alpha" is the rotation angle of the complex fit
Q_r + iU_r ≈ c (Q_r + iU_r)_model, c = A e^{2iα} (zero without birefringence).

Rows: "grid" = all grid saddles; "refined" = refine=True saddles; "extra" = grid saddles
with no exact critical point within one pixel (the package's own "not a zero" criterion,
``meta['n_grid_not_zeros']``); "grid-extra" = the grid stack without them (from the stack
sums, no re-stacking). The statistical error of an amplitude is the scatter between skies
(points of one sky are correlated): the summary prints mean ± sd/√n and the per-sky sd.

    python benchmarks/check_normalisation.py                      # Nside 1024, 10', lmax 3000, seeds 1 2
    python benchmarks/check_normalisation.py --seeds 1 2 3 4
    python benchmarks/check_normalisation.py --nside 256 --fwhm 35 --lmax 767 --spectra-lmax 800 \
        --size 8 --npix 32 --oversample 11 --exhaustive --seeds 1000 1001 1002 1003
"""
import argparse
import math
import time

import healpy as hp
import numpy as np
from scipy.spatial import cKDTree

import saddlestack as ss
from saddlestack import Stack, derivatives, stack
from saddlestack.theory import model_stack

FIELDS = ("T", "Qr", "Ur")


def binned_model(spectra, x, oversample, **kw):
    """model_stack averaged over each bin of the grid with centres x (square patch)."""
    return model_stack(spectra, x, x, fields=FIELDS, bin_average=oversample, **kw)


def amplitude(data, model, where=None):
    if where is not None:
        data, model = data[where], model[where]
    return float(np.sum(data * model) / np.sum(model * model))


def rotation(st, model):
    """(|c|, α in degrees) of Q_r + iU_r ≈ c (Q_r + iU_r)_model."""
    pd = st.images["Qr"] + 1j * st.images["Ur"]
    pm = model["Qr"] + 1j * model["Ur"]
    c = np.sum(pd * np.conj(pm)) / np.sum(np.abs(pm) ** 2)
    return float(abs(c)), float(np.degrees(0.5 * np.angle(c)))


def subtract(full: Stack, part: Stack) -> Stack:
    """The stack of the points of ``full`` that are not in ``part`` (a subset), from the sums."""
    hits = full.hits - part.hits
    images = {}
    for f in full.images:
        sums = full.images[f] * full.hits - part.images[f] * part.hits
        images[f] = np.where(hits > 0, sums / np.maximum(hits, 1), 0.0)
    return Stack(images=images, x=full.x, y=full.y, hits=hits, n_points=full.n_points - part.n_points,
                 meta=full.meta)


def unit(points):
    st = np.sin(points.theta)
    return np.stack([st * np.cos(points.phi), st * np.sin(points.phi), np.cos(points.theta)], -1)


def only(points, keep, kind):
    out = points[keep]
    out.meta["selection"] = kind
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nside", type=int, default=1024)
    ap.add_argument("--fwhm", type=float, default=10.0, help="beam FWHM, arcmin")
    ap.add_argument("--lmax", type=int, default=3000)
    ap.add_argument("--spectra-lmax", type=int, default=None, help="lmax of the CAMB run (default --lmax)")
    ap.add_argument("--size", type=float, default=4.0, help="patch side, degrees")
    ap.add_argument("--npix", type=int, default=80, help="bins per side")
    ap.add_argument("--oversample", type=int, default=5, help="sub-bins per side for the bin-averaged model")
    ap.add_argument("--hot-radius", type=float, default=1.0, help="hot-spot T fit radius, degrees")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--exhaustive", action="store_true", help="also refine='exhaustive' (slow above Nside 256)")
    ap.add_argument("--no-grid", action="store_true", help="skip the grid catalogue stacks")
    args = ap.parse_args()

    fwhm = math.radians(args.fwhm / 60)
    size = math.radians(args.size)
    pixsize = hp.nside2resol(args.nside)  # radians
    t0 = time.perf_counter()
    spec = ss.camb_spectra("scalar", lmax=args.spectra_lmax or args.lmax)
    print(f"Nside {args.nside}, beam {args.fwhm:g}', lmax {args.lmax}, no pixel window; patch {args.size:g} deg "
          f"in {args.npix}x{args.npix} bins ({60 * args.size / args.npix:.2f}' vs pixel "
          f"{math.degrees(pixsize) * 60:.2f}'); pixel sampler; model averaged over "
          f"{args.oversample}x{args.oversample} sub-bins; hot-spot T within {args.hot_radius:g} deg")
    print(f"spectra: {time.perf_counter() - t0:.1f} s")

    models = None
    rows = {}  # (row, column) -> list over seeds
    for seed in args.seeds:
        times = {}
        t = time.perf_counter()
        sky = ss.simulate_sky(spec, args.nside, fwhm=fwhm, rng=seed, lmax=args.lmax)
        times["sky"] = time.perf_counter() - t
        kw = dict(fwhm=sky.fwhm, lmax=sky.lmax, pixwin_nside=sky.nside if sky.meta.get("pixwin") else None)
        t = time.perf_counter()
        der = derivatives(sky)
        times["derivatives"] = time.perf_counter() - t
        cats = {}
        if not args.no_grid:
            t = time.perf_counter()
            cats["grid"] = ss.find_critical_points(sky, derivs=der)
            times["grid"] = time.perf_counter() - t
        t = time.perf_counter()
        cats["refined"] = ss.find_critical_points(sky, derivs=der, refine=True)
        times["refine"] = time.perf_counter() - t
        if args.exhaustive:
            t = time.perf_counter()
            cats["exhaustive"] = ss.find_critical_points(sky, derivs=der, refine="exhaustive")
            times["exhaustive"] = time.perf_counter() - t
        t = time.perf_counter()
        cats["neighbour"] = ss.find_critical_points(sky, derivs=der, method="neighbour")
        times["neighbour"] = time.perf_counter() - t
        del der
        ref = cats["refined"]
        print(f"\nseed {seed}: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
        for name, c in cats.items():
            extra = f"; {c.meta['n_grid_not_zeros']} of its {c.meta['n_grid_candidates']} grid candidates " \
                    "have no exact root within 1 pixel" if name == "refined" else ""
            print(f"  {name:10s} {len(c):8d} points ({c.counts()}), euler {c.euler}{extra}")

        stacks, stimes = {}, {}

        def do(label, points, **skw):
            t = time.perf_counter()
            stacks[label] = stack(sky, points, size=size, npix=args.npix, fields=FIELDS, **skw)
            stimes[label] = time.perf_counter() - t

        if "grid" in cats:
            gs = cats["grid"].select("saddle")
            dist, _ = cKDTree(unit(ref)).query(unit(gs))
            do("grid", gs)
            do("extra", only(gs, dist > pixsize, "saddle"))
            t = time.perf_counter()
            stacks["grid-extra"] = subtract(stacks["grid"], stacks["extra"])
            stimes["grid-extra"] = time.perf_counter() - t
        do("refined", ref.select("saddle"))
        if "exhaustive" in cats:
            do("exhaustive", cats["exhaustive"].select("saddle"))
        for name in ("refined", "exhaustive", "neighbour"):
            if name not in cats:
                continue
            mx = cats[name].select("max")
            do(f"hot {name}", only(mx, mx.value > 0, "max"), orientation="random", rng=seed)

        if models is None:
            t = time.perf_counter()
            x = stacks["refined"].x
            models = {}
            for flat in (True, False):
                tag = "flat" if flat else "curved"
                models["saddle", tag] = binned_model(spec, x, args.oversample, flat=flat, **kw)
                models["max", tag] = binned_model(spec, x, args.oversample, kind="max",
                                                  nu_min=0.0, flat=flat, **kw)
            models["saddle", "centre"] = model_stack(spec, x, x, fields=FIELDS, **kw)
            models["max", "centre"] = model_stack(spec, x, x, fields=FIELDS, kind="max",
                                                  nu_min=0.0, **kw)
            radius = np.hypot(x[None, :], x[:, None])
            hot_disc = radius < math.radians(args.hot_radius)
            print(f"models (flat, curved, bin-centre): {time.perf_counter() - t:.1f} s")

        head = (f"  {'catalogue':16s} {'N':>8s} {'A_T':>7s} {'A_Qr':>7s} {'A_Ur':>7s} {'alpha':>7s} "
                f"{'A_T ctr':>7s} {'curv/flat-1 (T, Qr, Ur)':>28s} {'stack s':>7s}")
        print(head)
        for label, st in stacks.items():
            kind = "max" if label.startswith("hot") else "saddle"
            where = hot_disc if kind == "max" else None
            vals = {}
            for tag in ("flat", "curved", "centre"):
                m = models[kind, tag]
                vals["T", tag] = amplitude(st.images["T"], m["T"], where)
                vals["Qr", tag] = amplitude(st.images["Qr"], m["Qr"])
                vals["Ur", tag] = amplitude(st.images["Ur"], m["Qr" if kind == "max" else "Ur"])
            alpha = rotation(st, models[kind, "flat"])[1] if kind == "saddle" else math.nan
            for f in FIELDS:
                for tag in ("flat", "curved", "centre"):
                    rows.setdefault((label, f, tag), []).append(vals[f, tag])
            rows.setdefault((label, "alpha", "flat"), []).append(alpha)
            rows.setdefault((label, "N", ""), []).append(st.n_points)
            dev = "  ".join(f"{vals[f, 'curved'] / vals[f, 'flat'] - 1:+.1e}" for f in FIELDS)
            print(f"  {label:16s} {st.n_points:8d} {vals['T', 'flat']:7.4f} {vals['Qr', 'flat']:7.4f} "
                  f"{vals['Ur', 'flat']:7.4f} {alpha:+7.3f} {vals['T', 'centre']:7.4f} {dev:>28s} "
                  f"{stimes[label]:7.1f}")
        print("  (hot rows: A_T within the hot-spot radius, A_Ur = U_r on the Q_r model, i.e. ~0)")

    n = len(args.seeds)
    print(f"\nsummary over {n} seed(s) {args.seeds}: mean ± error of the mean (sd/sqrt(n)) [per-sky sd]"
          + ("" if n > 1 else "  (one seed: no error)"))
    labels = list(dict.fromkeys(k[0] for k in rows))

    def cell(name, v, fmt=".4f"):
        v = np.asarray(v, float)
        if n > 1:
            sd = v.std(ddof=1)
            return f"{name} {v.mean():{fmt}} ± {sd / math.sqrt(n):{fmt}} [{sd:{fmt}}]"
        return f"{name} {v.mean():{fmt}}"

    for tag in ("flat", "centre"):
        print(" model: " + ("flat, bin-averaged (alpha in degrees)" if tag == "flat" else "flat, at bin centres"))
        for label in labels:
            cells = []
            for f in FIELDS + (("alpha",) if tag == "flat" else ()):
                v = rows[label, f, tag]
                if not np.all(np.isnan(v)):
                    cells.append(cell({"Ur": "Ur/Qr" if label.startswith("hot") else "Ur"}.get(f, f), v))
            print(f"  {label:16s} " + "   ".join(cells))
    print(" model: curved, bin-averaged, as A_curved / A_flat - 1")
    for label in labels:
        cells = [cell(f, np.divide(rows[label, f, "curved"], rows[label, f, "flat"]) - 1, ".1e")
                 for f in FIELDS if not (label.startswith("hot") and f == "Ur")]
        print(f"  {label:16s} " + "   ".join(cells))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
