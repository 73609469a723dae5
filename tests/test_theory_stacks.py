"""The mean-stack model (theory.profiles) against stacks of simulated skies: normalisation.

Issue 5: the stack of all saddles (oriented) and of hot spots (un-oriented, ν > 0) must
match ``model_stack`` within the statistical error. Each comparison is an amplitude

    A = Σ d·m / Σ m²    (least squares, uniform weights over the patch bins),

d the stack, m the model with the sky's beam, band limit and (no) pixel window, so A = 1
if the prediction is right; the paper's prefactor 0.513 instead of 1.027 would give A = 2.
Points of one sky are correlated (they share its large-scale modes), so the error of A is
the scatter between independent skies: the per-sky standard deviations below were measured
on 24 skies (seeds 1000..1023) in exactly this configuration, and each test also checks
that the scatter of its own skies agrees with them.

The pixel sampler averages each field over the pixel centres falling in a bin, so the model
is averaged over each bin (OVERSAMPLE² sub-bin centres, midpoint rule; 11² leaves < 0.03 %,
5² would leave 0.1-0.2 %): with the model at bin centres A would be 2.6 % (T) to 5 % (Q_r)
low here (15′ bins, 35′ beam), see ``test_pixel_sampler_measures_bin_averages``.
"""
import dataclasses
import math

import numpy as np
import pytest

import saddlestack as ss
from saddlestack.sky import sky_fingerprint
from saddlestack.stacking import stack
from saddlestack.theory.profiles import model_stack

ARCMIN = math.pi / 180 / 60
FIELDS = ("T", "Qr", "Ur")

# Nside 256 with a 35' beam (2.5 pixels) and an 8° patch in 15' bins: the stacking scale
# spans many pixels and one sky takes a few seconds. lmax = 3 Nside − 1.
NSIDE, FWHM, LMAX = 256, 35 * ARCMIN, 767
SIZE, NPIX, OVERSAMPLE = math.radians(8.0), 32, 11
SEEDS = (1000, 1001, 1002, 1003)
ALPHA = math.radians(10.0)           # birefringence angle of the rotated skies
HOT_RADIUS = math.radians(1.0)       # hot-spot T is fitted within this radius (see below)

# Per-sky standard deviations over 24 skies (seeds 1000..1023, this fixture), refine=True
# catalogues: ~29,400 saddles and ~12,600 maxima with ν > 0 per sky. Means over the 24 skies
# (error of the mean): saddles A_T = 1.0034 (0.0010), A_Qr = 1.0017 (0.0015),
# A_Ur = 1.0020 (0.0018), α = +0.005° (0.005°); hot spots A_T(r < 1°) = 0.996 (0.005),
# A_Qr = 1.0034 (0.0019), U_r/Q_r = −0.0002 (0.0002). The +0.2..0.3 % of the saddles is the
# refined catalogue's incompleteness: it misses 0.9 % of the saddles found by
# refine="exhaustive" (29,390 vs 29,660 per sky; Kac–Rice expects 29,646), close pairs whose
# own stack has A_T ≈ 0.6: on 8 of these skies A(exhaustive) − A(refined) = −0.0037,
# −0.0028, −0.0034 (± 0.0002) for T, Q_r, U_r, so complete catalogues have A = 0.9997,
# 0.9989, 0.9986 (± 0.0010, 0.0015, 0.0018), and the refined ones are expected at
# 1 + INCOMPLETE.
# (Refined maxima with ν > 0 sit 0.1 % (T) and 0.4 % (Q_r) above exhaustive ones on 8 skies:
# small against the hot-spot tolerances, so the hot spots are compared with 1.)
# Hot-spot T over the whole patch scatters by 7.8 % per sky (the ν > 0 plateau follows the
# sky's own large-scale power), hence the 1° disc; within it the sd is 2.4 %.
SD = {("saddle", "T"): 0.0050, ("saddle", "Qr"): 0.0073, ("saddle", "Ur"): 0.0087,
      ("saddle", "alpha"): 0.00043,  # radians (0.025°)
      ("hot", "T"): 0.024, ("hot", "Qr"): 0.0093, ("hot", "Ur/Qr"): 0.0011}
# |mean − expected| < K σ/√n: a correct code fails with probability ~6e-5 per check. With
# n = 4 skies this asserts A_T = 1 to 1.0 %, A_Qr to 1.5 %, A_Ur to 1.7 %, α to 0.05°,
# hot-spot A_Qr to 1.9 % and hot-spot A_T to 4.8 %.
K = 4.0
INCOMPLETE = {"T": 0.0037, "Qr": 0.0028, "Ur": 0.0034}
# Four skies give a sample sd with 3 degrees of freedom: above 3x the reference sd with
# probability 6e-6 if the reference is right (it would mean the errors are underestimated).
MAX_SD_RATIO = 3.0


# -- helpers -----------------------------------------------------------------------
def binned_model(spectra, x, *, oversample=OVERSAMPLE, **kw):
    """model_stack averaged over each bin of a square grid with bin centres x."""
    d = x[1] - x[0]
    sub = (np.arange(oversample) + 0.5) / oversample * d - 0.5 * d
    xs = (x[:, None] + sub[None, :]).ravel()
    fine = model_stack(spectra, xs, xs, fields=FIELDS, **kw)
    n = x.size
    return {f: fine[f].reshape(n, oversample, n, oversample).mean(axis=(1, 3)) for f in FIELDS}


def model_kwargs(sky):
    """The sky's beam, band limit and pixel window, for the model."""
    return dict(fwhm=sky.fwhm, lmax=sky.lmax, pixwin_nside=sky.nside if sky.meta.get("pixwin") else None)


def amplitude(data, model, where=None):
    """Least-squares A in data ≈ A·model (uniform weights), optionally within ``where``."""
    if where is not None:
        data, model = data[where], model[where]
    return float(np.sum(data * model) / np.sum(model * model))


def rotation_angle(images, model):
    """α (radians) of the complex fit Q_r + iU_r ≈ A e^{2iα} (Q_r + iU_r)_model: a uniform
    rotation of the polarisation (birefringence) changes only α, and α = 0 without it."""
    pd = images["Qr"] + 1j * images["Ur"]
    pm = model["Qr"] + 1j * model["Ur"]
    return 0.5 * float(np.angle(np.sum(pd * np.conj(pm))))


def check(values, expected, key, label):
    """|mean − expected| < K σ_mean with σ from SD, and the sample scatter consistent with SD."""
    v = np.asarray(values, float)
    sd = SD[key]
    err = sd / math.sqrt(v.size)
    msg = (f"{label}: mean {v.mean():.5f} vs {expected:.5f}, σ_mean {err:.5f} (per-sky sd {sd:.4f}, "
           f"sample sd {v.std(ddof=1):.4f}); per sky {np.round(v, 4)}")
    assert abs(v.mean() - expected) < K * err, msg
    assert v.std(ddof=1) < MAX_SD_RATIO * sd, msg


# -- simulations ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def measured(scalar_spectra):
    """Amplitudes on SEEDS skies: refined saddles (oriented), the same sky with
    birefringence ALPHA (same T, so the same points), refined maxima with ν > 0."""
    out = {}
    models = None
    for seed in SEEDS:
        sky = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=seed, lmax=LMAX)
        rotated = ss.simulate_sky(scalar_spectra, NSIDE, fwhm=FWHM, rng=seed, lmax=LMAX, alpha=ALPHA)
        assert np.array_equal(rotated.maps[0], sky.maps[0])
        points = ss.find_critical_points(sky, refine=True)
        saddles = points.select("saddle")
        maxima = points.select("max")
        hot = maxima[maxima.value > 0]
        hot.meta["selection"] = "max"
        st = stack(sky, saddles, size=SIZE, npix=NPIX, fields=FIELDS)
        # T, hence the catalogue, is identical on the rotated sky: re-label it for that sky
        on_rotated = dataclasses.replace(saddles, meta=dict(saddles.meta, sky=sky_fingerprint(rotated)))
        st_rot = stack(rotated, on_rotated, size=SIZE, npix=NPIX, fields=FIELDS)
        st_hot = stack(sky, hot, size=SIZE, npix=NPIX, fields=FIELDS, oriented=False,
                       orientation="random", rng=seed)
        if models is None:
            kw = model_kwargs(sky)
            models = {"saddle": binned_model(scalar_spectra, st.x, **kw),
                      "rotated": binned_model(scalar_spectra.rotated(ALPHA), st.x, **kw),
                      "hot": binned_model(scalar_spectra, st.x, kind="max", oriented=False,
                                          nu_min=0.0, **kw)}
            disc = st.radius() < HOT_RADIUS
        m = models["saddle"]
        for f in FIELDS:
            out.setdefault(("saddle", f), []).append(amplitude(st.images[f], m[f]))
            out.setdefault(("rotated", f), []).append(amplitude(st_rot.images[f], models["rotated"][f]))
        out.setdefault(("saddle", "alpha"), []).append(rotation_angle(st.images, m))
        out.setdefault(("rotated", "alpha"), []).append(rotation_angle(st_rot.images, m))
        out.setdefault(("saddle", "n"), []).append(st.n_points)
        m = models["hot"]
        out.setdefault(("hot", "T"), []).append(amplitude(st_hot.images["T"], m["T"], disc))
        out.setdefault(("hot", "Qr"), []).append(amplitude(st_hot.images["Qr"], m["Qr"]))
        # Un-oriented: U_r = 0 without birefringence; measured in units of the Q_r signal.
        out.setdefault(("hot", "Ur/Qr"), []).append(amplitude(st_hot.images["Ur"], m["Qr"]))
        out.setdefault(("hot", "n"), []).append(st_hot.n_points)
        if "first" not in out:
            out["first"] = (sky, saddles)
    out["models"] = models
    return out


def test_saddle_stack_normalisation(measured):
    """T, Q_r, U_r stacks of all (refined) saddles have the predicted amplitude.

    U_r of an *oriented* saddle stack is not zero without birefringence: it is the
    u(r) sin 2ψ pattern of the module docstring (profiles: U_r's m = 2 mode), of amplitude
    comparable to Q_r's (model peaks here: |U_r| ≈ 0.29 µK, |Q_r| ≈ 0.19 µK)."""
    assert min(measured["saddle", "n"]) > 25_000
    for f in FIELDS:
        check(measured["saddle", f], 1.0 + INCOMPLETE[f], ("saddle", f), f"saddle A_{f}")
    m = measured["models"]["saddle"]
    assert np.abs(m["Ur"]).max() > 0.5 * np.abs(m["Qr"]).max()


def test_saddle_stack_parity_and_birefringence(measured):
    """Without birefringence the parity-odd part of the polarisation stack vanishes (α = 0);
    on the same skies rotated by ALPHA it is α = ALPHA, and Q_r, U_r match the model of
    ``spectra.rotated(ALPHA)``."""
    check(measured["saddle", "alpha"], 0.0, ("saddle", "alpha"), "saddle α (rad)")
    check(measured["rotated", "alpha"], ALPHA, ("saddle", "alpha"), "rotated-sky α (rad)")
    for f in ("Qr", "Ur"):
        check(measured["rotated", f], 1.0 + INCOMPLETE[f], ("saddle", f), f"rotated-sky A_{f}")
    # The model of the rotated spectra is the unrotated one times e^{2iα} (profiles docstring).
    models = measured["models"]
    assert rotation_angle(models["rotated"], models["saddle"]) == pytest.approx(ALPHA, abs=1e-9)


def test_hot_spot_stack_normalisation(measured):
    """Un-oriented stacks of maxima with ν > 0 (m = 0 profiles): T within 1° and Q_r have
    the predicted amplitude, U_r is zero."""
    assert min(measured["hot", "n"]) > 10_000
    check(measured["hot", "T"], 1.0, ("hot", "T"), "hot-spot A_T (r < 1°)")
    check(measured["hot", "Qr"], 1.0, ("hot", "Qr"), "hot-spot A_Qr")
    check(measured["hot", "Ur/Qr"], 0.0, ("hot", "Ur/Qr"), "hot-spot U_r / Q_r model")


def test_pixel_sampler_measures_bin_averages(scalar_spectra, measured):
    """On one sky and the same points (every third saddle), with coarse 30' bins where the
    bin average lowers the model by 10-20 %: the pixel sampler matches the bin-averaged model
    as the exact sampler (field at the bin centres) matches the bin-centre model."""
    sky, saddles = measured["first"]
    points = saddles[::3]
    npix = 16
    pixel = stack(sky, points, size=SIZE, npix=npix, fields=FIELDS)
    exact = stack(sky, points, size=SIZE, npix=npix, fields=FIELDS, method="exact")
    kw = model_kwargs(sky)
    binned = binned_model(scalar_spectra, pixel.x, **kw)
    centre = model_stack(scalar_spectra, pixel.x, pixel.y, fields=FIELDS, **kw)
    # Same sky, same points: only the sampling of the fluctuations differs. Over 8 skies
    # a_pixel − a_exact had sd 0.05 % (T), 0.65 % (Q_r), 0.46 % (U_r); tolerances ~5 sd.
    tol = {"T": 0.003, "Qr": 0.03, "Ur": 0.025}
    for f in FIELDS:
        a_pixel = amplitude(pixel.images[f], binned[f])
        a_exact = amplitude(exact.images[f], centre[f])
        assert amplitude(binned[f], centre[f]) < 0.92, f  # the correction is large here
        assert abs(a_pixel - a_exact) < tol[f], (f, a_pixel, a_exact)


# -- the paper's setting -----------------------------------------------------------
# Nside 1024, 10' beam, lmax 3000, 4° patch in 80 bins of 3' (the paper's stacks), refine=True
# (239,500 saddles per sky, 99.7 % of Kac–Rice's 240,165; 93,300 maxima with ν > 0).
# Per-sky sd over 10 skies (seeds 1..10, benchmarks/check_normalisation.py), with the means
# (error of the mean): saddles A_T = 1.0009 (0.0007), A_Qr = 1.0007 (0.0023),
# A_Ur = 0.9990 (0.0023), α = −0.000° (0.005°); hot spots A_T(r < 1°) = 1.006 (0.006),
# A_Qr = 1.0017 (0.0021), U_r/Q_r = −0.0002 (0.0001). With the two skies below and K = 4 the
# test asserts A_T = 1 to 0.6 %, A_Qr and A_Ur to 2.1 %, hot-spot A_Qr to 1.9 %, A_T to 5.7 %.
NSIDE_1024, FWHM_1024, LMAX_1024 = 1024, 10 * ARCMIN, 3000
SIZE_1024, NPIX_1024, OVERSAMPLE_1024 = math.radians(4.0), 80, 5  # 5² leaves < 0.05 % here
SEEDS_1024 = (1, 2)
SD_1024 = {("saddle", "T"): 0.0021, ("saddle", "Qr"): 0.0073, ("saddle", "Ur"): 0.0071,
           ("saddle", "alpha"): 0.00027,  # radians (0.015°)
           ("hot", "T"): 0.020, ("hot", "Qr"): 0.0066, ("hot", "Ur/Qr"): 0.00035}


@pytest.mark.slow
def test_normalisation_at_the_papers_setting(spectra_cache):
    """Saddle (T, Q_r, U_r) and hot-spot (T within 1°, Q_r, U_r) stacks at the paper's
    resolution agree with the model; the grid method's saddle stack is ~9 % low."""
    spectra = ss.camb_spectra("scalar", lmax=LMAX_1024, cache_path=spectra_cache)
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
        st = stack(sky, saddles, size=SIZE_1024, npix=NPIX_1024, fields=FIELDS)
        st_hot = stack(sky, hot, size=SIZE_1024, npix=NPIX_1024, fields=FIELDS, oriented=False,
                       orientation="random", rng=seed)
        if models is None:
            kw = dict(model_kwargs(sky), oversample=OVERSAMPLE_1024)
            models = {"saddle": binned_model(spectra, st.x, **kw),
                      "hot": binned_model(spectra, st.x, kind="max", oriented=False, nu_min=0.0, **kw)}
            disc = st.radius() < HOT_RADIUS
            # The paper's grid method on the first sky: 37 % of its saddles are not zeros of
            # ∇T (no exact root within a pixel) and the stack is ~9 % low (measured on 4 skies:
            # A_T = 0.913 ± 0.001, A_Qr = 0.910 ± 0.003).
            grid = ss.find_critical_points(sky, derivs=derivs).select("saddle")
            st_grid = stack(sky, grid, size=SIZE_1024, npix=NPIX_1024, fields=("T",))
            a_grid = amplitude(st_grid.images["T"], models["saddle"]["T"])
            assert 0.88 < a_grid < 0.94, a_grid
            assert points.meta["n_grid_not_zeros"] > 0.3 * points.meta["n_grid_candidates"]
        del derivs
        for f in FIELDS:
            values.setdefault(("saddle", f), []).append(amplitude(st.images[f], models["saddle"][f]))
        values.setdefault(("saddle", "alpha"), []).append(rotation_angle(st.images, models["saddle"]))
        values.setdefault(("hot", "T"), []).append(amplitude(st_hot.images["T"], models["hot"]["T"], disc))
        values.setdefault(("hot", "Qr"), []).append(amplitude(st_hot.images["Qr"], models["hot"]["Qr"]))
        values.setdefault(("hot", "Ur/Qr"), []).append(amplitude(st_hot.images["Ur"], models["hot"]["Qr"]))
    for key, expected in ((("saddle", "T"), 1.0), (("saddle", "Qr"), 1.0), (("saddle", "Ur"), 1.0),
                          (("saddle", "alpha"), 0.0), (("hot", "T"), 1.0), (("hot", "Qr"), 1.0),
                          (("hot", "Ur/Qr"), 0.0)):
        v = np.asarray(values[key])
        err = SD_1024[key] / math.sqrt(v.size)
        assert abs(v.mean() - expected) < K * err, (key, v, err)
