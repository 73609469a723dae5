"""The mean-stack model (theory.profiles) against stacks of simulated skies: normalisation.

Issue 5: the stack of all saddles (oriented) and of hot spots (un-oriented, ν > 0) must
match ``model_stack`` within the statistical error. Each comparison is an amplitude

    A = Σ d·m / Σ m²    (least squares, uniform weights over the patch bins),

d the stack, m the model with the sky's beam, band limit and (no) pixel window, so A = 1
if the prediction is right; the paper's prefactor 0.513 instead of 1.027 would give A = 2.

Error bars come from the skies the test makes. Points of one sky are correlated (they share
its large-scale modes), so the error of A is the scatter between skies, which the test
estimates from the scatter between the 12 base HEALPix pixels of each sky (regions of
~3,400 deg², each stacked on its own): σ_sky² ≈ var(A_region)/12, pooled over the skies
(11 degrees of freedom per sky). On 8 skies this estimate gave 0.0050, 0.0071, 0.0073 for
saddle T, Q_r, U_r, against between-sky sds 0.0065, 0.0062, 0.0093 (and the regression
values of SD below). The whole-sky stack is the hits-weighted sum of the region stacks.
Each mean over the skies must lie within k σ_sky/√n_skies of its expectation, with k the
Student-t quantile of the pooled degrees of freedom for a false-alarm probability P_FALSE.

The pixel sampler averages each field over the pixel centres falling in a bin, so the model
is averaged over each bin (OVERSAMPLE² sub-bin centres, midpoint rule; 11² leaves < 0.03 %,
5² would leave 0.1-0.2 %): with the model at bin centres A would be 2.6 % (T) to 5 % (Q_r)
low here (15′ bins, 35′ beam), see ``test_pixel_sampler_measures_bin_averages``.
"""
import dataclasses
import math

import healpy as hp
import numpy as np
import pytest
from scipy import stats

import saddlestack as ss
from saddlestack.sky import sky_fingerprint
from saddlestack.theory import model_stack, point_counts

ARCMIN = math.pi / 180 / 60
FIELDS = ("T", "Qr", "Ur")

# Nside 256 with a 35' beam (2.5 pixels) and an 8° patch in 15' bins: the stacking scale
# spans many pixels and one sky takes a few seconds. lmax = 3 Nside − 1.
NSIDE, FWHM, LMAX = 256, 35 * ARCMIN, 767
SIZE, NPIX, OVERSAMPLE = math.radians(8.0), 32, 11
SEEDS = (1000, 1001, 1002, 1003)
ALPHA = math.radians(10.0)           # birefringence angle of the rotated skies
HOT_RADIUS = math.radians(1.0)       # hot-spot T is fitted within this radius (see below)
N_REGIONS = 12                       # base HEALPix pixels (Nside 1)
# A correct code fails one check with this probability (two-sided; |t| > 4.4 at 44 dof).
P_FALSE = 6e-5

# Regression values (measured with this code, not independent): per-sky sds over 24 skies
# (seeds 1000..1023, this fixture), refine=True catalogues, ~29,400 saddles and ~12,600
# maxima with ν > 0 per sky. Means over the 24 skies (error of the mean): saddles
# A_T = 1.0034 (0.0010), A_Qr = 1.0017 (0.0015), A_Ur = 1.0020 (0.0018), α = +0.005° (0.005°);
# hot spots A_T(r < 1°) = 0.996 (0.005), A_Qr = 1.0034 (0.0019), U_r/Q_r = −0.0002 (0.0002).
# They only check the region-based σ (within MAX_SD_RATIO); the tolerances come from it.
# Hot-spot T is fitted within 1° with a free constant (below); its sd, 0.0062, is over the
# 4 skies of this fixture only.
SD = {("saddle", "T"): 0.0050, ("saddle", "Qr"): 0.0073, ("saddle", "Ur"): 0.0087,
      ("saddle", "alpha"): 0.00043,  # radians (0.025°)
      ("hot", "T"): 0.0062, ("hot", "Qr"): 0.0093, ("hot", "Ur/Qr"): 0.0011}
# Regression values: the +0.2..0.3 % of the saddles is the refined catalogue's
# incompleteness. It misses 0.9 % of the saddles found by refine="exhaustive" (29,390 vs
# 29,660 per sky; Kac–Rice expects 29,646), close pairs whose own stack has A_T ≈ 0.6: on 8
# of these skies A(exhaustive) − A(refined) = −0.0037, −0.0028, −0.0034 (± 0.0002) for T,
# Q_r, U_r, so the refined catalogues are expected at 1 + INCOMPLETE. (Refined maxima with
# ν > 0 sit 0.1 % (T) and 0.4 % (Q_r) above exhaustive ones on 8 skies: small against the
# hot-spot tolerances, so the hot spots are compared with 1.)
INCOMPLETE = {"T": 0.0037, "Qr": 0.0028, "Ur": 0.0034}
# Hot-spot T sits on a plateau that follows the sky's own large-scale power: A_T over the
# whole patch scatters by 7.8 % per sky, within 1° by 2.4 %, and the region scatter
# overstates even that (6 % per sky: regions do not average the largest scales like a
# sky). So T is fitted within 1° as A·model + c with a free constant c, the profile's shape
# (sd 0.6 % per sky, from regions and between skies alike), as compare_stack re-references it.
# The region-based σ above 3x or below 1/3 of the regression sd would mean the error model
# is wrong: with 44 degrees of freedom that happens by chance with probability < 1e-9.
MAX_SD_RATIO = 3.0


# -- helpers -----------------------------------------------------------------------
def binned_model(spectra, x, *, oversample=OVERSAMPLE, **kw):
    """model_stack averaged over each bin of a square grid with bin centres x."""
    return model_stack(spectra, x, x, fields=FIELDS, bin_average=oversample, **kw)


def model_kwargs(sky):
    """The sky's beam, band limit and pixel window, for the model."""
    return dict(fwhm=sky.fwhm, lmax=sky.lmax, pixwin_nside=sky.nside if sky.meta.get("pixwin") else None)


def amplitude(data, model, where=None):
    """Least-squares A in data ≈ A·model (uniform weights), optionally within ``where``."""
    if where is not None:
        data, model = data[where], model[where]
    return float(np.sum(data * model) / np.sum(model * model))


def amplitude_with_offset(data, model, where=None):
    """A of data ≈ A·model + c (least squares with a free constant c), within ``where``."""
    if where is not None:
        data, model = data[where], model[where]
    design = np.stack([model.ravel(), np.ones(model.size)], axis=1)
    return float(np.linalg.lstsq(design, data.ravel(), rcond=None)[0][0])


def rotation_angle(images, model):
    """α (radians) of the complex fit Q_r + iU_r ≈ A e^{2iα} (Q_r + iU_r)_model: a uniform
    rotation of the polarisation (birefringence) changes only α, and α = 0 without it."""
    pd = images["Qr"] + 1j * images["Ur"]
    pm = model["Qr"] + 1j * model["Ur"]
    return 0.5 * float(np.angle(np.sum(pd * np.conj(pm))))


def random_stack(sky, points, **kw):
    """``ss.stack`` with random patch orientations."""
    return ss.stack(sky, points, orientation="random", **kw)


def region_stacks(stacker, sky, points, **kw):
    """Stacks of the points in each base HEALPix pixel, and their hits-weighted sum (the stack
    of all the points): (whole images, [region images])."""
    region = hp.ang2pix(1, points.theta, points.phi)
    parts = [stacker(sky, points[region == r], **kw) for r in range(N_REGIONS)]
    hits = sum(p.hits for p in parts)
    whole = {f: sum(p.hits * p.images[f] for p in parts) / np.maximum(hits, 1) for f in parts[0].fields}
    return whole, [p.images for p in parts], sum(p.n_points for p in parts)


class Measured:
    """Whole-sky values per sky and region values per sky, for one statistic."""

    def __init__(self):
        self.whole, self.regions = [], []

    def add(self, fn, whole, regions):
        self.whole.append(fn(whole))
        self.regions.append([fn(r) for r in regions])

    def sigma_sky(self):
        """(σ of one sky's value from the region scatter, its degrees of freedom)."""
        reg = np.asarray(self.regions, float)
        var = reg.var(axis=1, ddof=1).mean()  # pooled over skies
        return math.sqrt(var / reg.shape[1]), reg.shape[0] * (reg.shape[1] - 1)


def check(values: Measured, expected, reference_sd, label):
    """|mean − expected| < k σ_sky/√n (k: Student t for P_FALSE), and the region-based σ_sky
    consistent with the regression sd (if one was measured)."""
    v = np.asarray(values.whole, float)
    sigma, dof = values.sigma_sky()
    k = float(stats.t.isf(P_FALSE / 2, dof))
    err = sigma / math.sqrt(v.size)
    msg = (f"{label}: mean {v.mean():.5f} vs {expected:.5f}, tolerance {k:.2f} x {err:.5f} "
           f"(σ_sky {sigma:.4f} from regions, regression sd {reference_sd}); per sky {np.round(v, 4)}")
    assert abs(v.mean() - expected) < k * err, msg
    if reference_sd is not None:
        assert 1 / MAX_SD_RATIO < sigma / reference_sd < MAX_SD_RATIO, msg


# -- simulations ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def measured(scalar_spectra):
    """Amplitudes on SEEDS skies, whole and per region: refined saddles (oriented), the same
    sky with birefringence ALPHA (same T, so the same points), refined maxima with ν > 0."""
    out = {}
    models = None
    grid = dict(size=SIZE, npix=NPIX, fields=FIELDS)
    for seed in SEEDS:
        sky = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=seed, lmax=LMAX)
        rotated = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=seed, lmax=LMAX, alpha=ALPHA)
        assert np.array_equal(rotated.maps[0], sky.maps[0])
        points = ss.find_critical_points(sky, refine=True)
        saddles = points.select("saddle")
        maxima = points.select("max")
        hot = maxima[maxima.value > 0]
        hot.meta["selection"] = "max"
        st, st_parts, n_saddle = region_stacks(ss.stack, sky, saddles, **grid)
        # T, hence the catalogue, is identical on the rotated sky: re-label it for that sky
        on_rotated = dataclasses.replace(saddles, meta=dict(saddles.meta, sky=sky_fingerprint(rotated)))
        rot, rot_parts, _ = region_stacks(ss.stack, rotated, on_rotated, **grid)
        hs, hot_parts, n_hot = region_stacks(random_stack, sky, hot, rng=seed, **grid)
        if models is None:
            kw = model_kwargs(sky)
            x = ss.stack(sky, saddles[:1], **grid).x
            models = {"saddle": binned_model(scalar_spectra, x, **kw),
                      "rotated": binned_model(scalar_spectra.rotated(ALPHA), x, **kw),
                      "hot": binned_model(scalar_spectra, x, kind="max", oriented=False,
                                          nu_min=0.0, **kw)}
            disc = np.hypot(x[None, :], x[:, None]) < HOT_RADIUS
            out["expected_n"] = (point_counts(scalar_spectra, FWHM, lmax=LMAX).n_saddle,
                                 point_counts(scalar_spectra, FWHM, lmax=LMAX, nu_min=0.0).n_max)
        m, mr, mh = models["saddle"], models["rotated"], models["hot"]

        def add(key, fn, whole, parts):
            out.setdefault(key, Measured()).add(fn, whole, parts)

        for f in FIELDS:
            add(("saddle", f), lambda im, f=f: amplitude(im[f], m[f]), st, st_parts)
            add(("rotated", f), lambda im, f=f: amplitude(im[f], mr[f]), rot, rot_parts)
        add(("saddle", "alpha"), lambda im: rotation_angle(im, m), st, st_parts)
        add(("rotated", "alpha"), lambda im: rotation_angle(im, m), rot, rot_parts)
        add(("hot", "T"), lambda im: amplitude_with_offset(im["T"], mh["T"], disc), hs, hot_parts)
        add(("hot", "Qr"), lambda im: amplitude(im["Qr"], mh["Qr"]), hs, hot_parts)
        # Un-oriented: U_r = 0 without birefringence; measured in units of the Q_r signal.
        add(("hot", "Ur/Qr"), lambda im: amplitude(im["Ur"], mh["Qr"]), hs, hot_parts)
        out.setdefault(("saddle", "n"), []).append(n_saddle)
        out.setdefault(("hot", "n"), []).append(n_hot)
        if "first" not in out:
            out["first"] = (sky, saddles)
    out["models"] = models
    return out


def test_saddle_stack_normalisation(measured):
    """T, Q_r, U_r stacks of all (refined) saddles have the predicted amplitude.

    U_r of an *oriented* saddle stack is not zero without birefringence: it is the
    u(r) sin 2ψ pattern of the module docstring (profiles: U_r's m = 2 mode), of amplitude
    comparable to Q_r's (model peaks here: |U_r| ≈ 0.29 µK, |Q_r| ≈ 0.19 µK)."""
    # Kac–Rice's expected count; the refined catalogue misses ~1 % (close pairs) and the count
    # of one sky scatters by well under 1 %: 3 % below is a broken catalogue
    assert min(measured["saddle", "n"]) > 0.97 * measured["expected_n"][0]
    for f in FIELDS:
        check(measured["saddle", f], 1.0 + INCOMPLETE[f], SD["saddle", f], f"saddle A_{f}")
    m = measured["models"]["saddle"]
    assert np.abs(m["Ur"]).max() > 0.5 * np.abs(m["Qr"]).max()


def test_saddle_stack_parity_and_birefringence(measured):
    """Without birefringence the parity-odd part of the polarisation stack vanishes (α = 0);
    on the same skies rotated by ALPHA it is α = ALPHA, and Q_r, U_r match the model of
    ``spectra.rotated(ALPHA)``."""
    check(measured["saddle", "alpha"], 0.0, SD["saddle", "alpha"], "saddle α (rad)")
    check(measured["rotated", "alpha"], ALPHA, SD["saddle", "alpha"], "rotated-sky α (rad)")
    for f in ("Qr", "Ur"):
        check(measured["rotated", f], 1.0 + INCOMPLETE[f], SD["saddle", f], f"rotated-sky A_{f}")
    # The model of the rotated spectra is the unrotated one times e^{2iα} (docs/theory.md#radial-modes).
    models = measured["models"]
    assert rotation_angle(models["rotated"], models["saddle"]) == pytest.approx(ALPHA, abs=1e-9)


def test_hot_spot_stack_normalisation(measured):
    """Un-oriented stacks of maxima with ν > 0 (m = 0 profiles): T within 1° (above its
    plateau) and Q_r have the predicted amplitude, U_r is zero."""
    # as for the saddles: Kac–Rice's count of maxima with ν > 0, less a few per cent at most
    assert min(measured["hot", "n"]) > 0.97 * measured["expected_n"][1]
    check(measured["hot", "T"], 1.0, SD["hot", "T"], "hot-spot A_T (r < 1°, free plateau)")
    check(measured["hot", "Qr"], 1.0, SD["hot", "Qr"], "hot-spot A_Qr")
    check(measured["hot", "Ur/Qr"], 0.0, SD["hot", "Ur/Qr"], "hot-spot U_r / Q_r model")


def test_pixel_sampler_measures_bin_averages(scalar_spectra, measured):
    """On one sky and the same points (every third saddle), with coarse 30' bins where the
    bin average lowers the model by 10-20 %: the pixel sampler matches the bin-averaged model
    as the exact sampler (field at the bin centres) matches the bin-centre model."""
    sky, saddles = measured["first"]
    points = saddles[::3]
    grid = dict(size=SIZE, npix=16, fields=FIELDS)
    pixel, pixel_parts, _ = region_stacks(ss.stack, sky, points, **grid)
    exact, exact_parts, _ = region_stacks(ss.stack, sky, points, method="exact", **grid)
    kw = model_kwargs(sky)
    x = ss.stack(sky, points[:1], **grid).x
    binned = binned_model(scalar_spectra, x, **kw)
    centre = model_stack(scalar_spectra, x, x, fields=FIELDS, **kw)
    for f in FIELDS:
        assert amplitude(binned[f], centre[f]) < 0.92, f  # the correction is large here
        # Same sky, same points: only the sampling of the fluctuations differs. Its scatter
        # comes from the regions (σ² ≈ var/12, 11 dof); k: Student t for P_FALSE.
        diff = Measured()
        diff.add(lambda pair: amplitude(pair[0][f], binned[f]) - amplitude(pair[1][f], centre[f]),
                 (pixel, exact), list(zip(pixel_parts, exact_parts)))
        sigma, dof = diff.sigma_sky()
        k = float(stats.t.isf(P_FALSE / 2, dof))
        assert abs(diff.whole[0]) < k * sigma, (f, diff.whole[0], sigma)


# -- the paper's setting -----------------------------------------------------------
# Nside 1024, 10' beam, lmax 3000, 4° patch in 80 bins of 3' (the paper's stacks), refine=True
# (239,500 saddles per sky, 99.7 % of Kac–Rice's 240,165; 93,300 maxima with ν > 0).
# Regression values (measured with this code, not independent): per-sky sds over 10 skies
# (seeds 1..10, benchmarks/check_normalisation.py), with the means (error of the mean):
# saddles A_T = 1.0009 (0.0007), A_Qr = 1.0007 (0.0023), A_Ur = 0.9990 (0.0023),
# α = −0.000° (0.005°); hot spots A_T(r < 1°) = 1.006 (0.006), A_Qr = 1.0017 (0.0021),
# U_r/Q_r = −0.0002 (0.0001). As above they only check the region-based σ of the two skies
# below (22 degrees of freedom), from which the tolerances come.
NSIDE_1024, FWHM_1024, LMAX_1024 = 1024, 10 * ARCMIN, 3000
SIZE_1024, NPIX_1024, OVERSAMPLE_1024 = math.radians(4.0), 80, 5  # 5² leaves < 0.05 % here
SEEDS_1024 = (1, 2)
SD_1024 = {("saddle", "T"): 0.0021, ("saddle", "Qr"): 0.0073, ("saddle", "Ur"): 0.0071,
           ("saddle", "alpha"): 0.00027,  # radians (0.015°)
           ("hot", "T"): None,  # not measured for the free-plateau fit (0.020 without it)
           ("hot", "Qr"): 0.0066, ("hot", "Ur/Qr"): 0.00035}


@pytest.mark.slow
def test_normalisation_at_the_papers_setting(spectra_cache):
    """Saddle (T, Q_r, U_r) and hot-spot (T within 1°, Q_r, U_r) stacks at the paper's
    resolution agree with the model; the grid method's saddle stack is ~9 % low."""
    spectra = ss.camb_spectra("scalar", lmax=LMAX_1024, cache_path=spectra_cache)
    grid = dict(size=SIZE_1024, npix=NPIX_1024, fields=FIELDS)
    values = {}
    models = None
    for seed in SEEDS_1024:
        sky = ss.simulate_sky(spectra, NSIDE_1024, fwhm=FWHM_1024, rng=seed, lmax=LMAX_1024)
        derivs = ss.derivatives(sky)
        points = ss.find_critical_points(sky, refine=True, derivs=derivs)
        saddles = points.select("saddle")
        maxima = points.select("max")
        hot = maxima[maxima.value > 0]
        hot.meta["selection"] = "max"
        st, st_parts, _ = region_stacks(ss.stack, sky, saddles, **grid)
        hs, hot_parts, _ = region_stacks(random_stack, sky, hot, rng=seed, **grid)
        if models is None:
            x = ss.stack(sky, saddles[:1], **grid).x
            kw = dict(model_kwargs(sky), oversample=OVERSAMPLE_1024)
            models = {"saddle": binned_model(spectra, x, **kw),
                      "hot": binned_model(spectra, x, kind="max", oriented=False, nu_min=0.0, **kw)}
            disc = np.hypot(x[None, :], x[:, None]) < HOT_RADIUS
            # The paper's grid method on the first sky: 37 % of its saddles are not zeros of
            # ∇T (no exact root within a pixel) and the stack is ~9 % low (regression value,
            # measured on 4 skies: A_T = 0.913 ± 0.001, A_Qr = 0.910 ± 0.003; ± 0.03 is far
            # outside that scatter and far from the A = 1 of true critical points).
            grid_pts = ss.find_critical_points(sky, derivs=derivs).select("saddle")
            st_grid = ss.stack(sky, grid_pts, size=SIZE_1024, npix=NPIX_1024, fields=("T",))
            a_grid = amplitude(st_grid.images["T"], models["saddle"]["T"])
            assert 0.88 < a_grid < 0.94, a_grid
            assert points.meta["n_grid_not_zeros"] > 0.3 * points.meta["n_grid_candidates"]
        del derivs
        m, mh = models["saddle"], models["hot"]

        def add(key, fn, whole, parts):
            values.setdefault(key, Measured()).add(fn, whole, parts)

        for f in FIELDS:
            add(("saddle", f), lambda im, f=f: amplitude(im[f], m[f]), st, st_parts)
        add(("saddle", "alpha"), lambda im: rotation_angle(im, m), st, st_parts)
        add(("hot", "T"), lambda im: amplitude_with_offset(im["T"], mh["T"], disc), hs, hot_parts)
        add(("hot", "Qr"), lambda im: amplitude(im["Qr"], mh["Qr"]), hs, hot_parts)
        add(("hot", "Ur/Qr"), lambda im: amplitude(im["Ur"], mh["Qr"]), hs, hot_parts)
    for key, expected in ((("saddle", "T"), 1.0), (("saddle", "Qr"), 1.0), (("saddle", "Ur"), 1.0),
                          (("saddle", "alpha"), 0.0), (("hot", "T"), 1.0), (("hot", "Qr"), 1.0),
                          (("hot", "Ur/Qr"), 0.0)):
        check(values[key], expected, SD_1024[key], f"Nside 1024 {key}")
