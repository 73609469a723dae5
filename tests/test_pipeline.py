"""saddlestack run end to end: Planck-layout maps with masks, E points, vector and tensor skies,
the least-squares a_lm of maps without them, and the jackknife profile comparison."""
import json

import healpy as hp
import numpy as np
import pytest

import saddlestack as ss
from saddlestack.cli import main
from saddlestack.io import unit_warning
from saddlestack.theory.compare import compare_profiles, compare_stack, region_of, stack_profiles
from test_io import LMAX, NSIDE, beamed, gauss_alm, write_pr3

ARCMIN = np.radians(1 / 60)


def point_source_mask(nside, n_holes, radius, seed, *, cut_deg=0.0):
    """RING mask (True = usable): ``n_holes`` discs of ``radius`` (rad) at random places and a
    |b| < cut_deg band, like Planck's point-source and Galactic masks."""
    rng = np.random.default_rng(seed)
    usable = np.ones(12 * nside**2, bool)
    vec = rng.normal(size=(n_holes, 3))
    for v in vec / np.linalg.norm(vec, axis=1)[:, None]:
        usable[hp.query_disc(nside, v, radius)] = False
    theta, _ = hp.pix2ang(nside, np.arange(usable.size))
    usable &= np.abs(90 - np.degrees(theta)) >= cut_deg
    return usable


@pytest.fixture(scope="module")
def planck_like(tmp_path_factory):
    """A band-limited (lmax 128) 5'-beam sky in the PR3 layout (K_CMB, NESTED, float32, full
    TMASK/PMASK) at Nside 64, and a point-source + Galactic mask file (RING)."""
    d = tmp_path_factory.mktemp("planck")
    alm = beamed(gauss_alm(np.random.default_rng(11)), ss.io.PLANCK_NATIVE_FWHM)
    maps_uk = hp.alm2map(alm, NSIDE, lmax=LMAX, pol=True)
    ones = np.ones(maps_uk.shape[1], bool)
    path = write_pr3(d / "COM_CMB_IQU-smica_64_R3.00_full.fits",
                     hp.reorder(maps_uk * 1e-6, r2n=True).astype(np.float32), ones, ones)
    usable = point_source_mask(NSIDE, 300, np.radians(1.2), 5, cut_deg=10)
    mask = d / "mask.fits"
    hp.write_map(mask, usable.astype(np.float64), dtype=np.float64)
    return {"path": path, "mask": mask, "usable": usable, "alm": alm, "maps_uk": maps_uk, "dir": d}


def test_run_on_a_planck_map_with_a_mask(planck_like, tmp_path, capsys):
    out = tmp_path / "job"
    assert main(["-q", "run", "--map", str(planck_like["path"]), "--mask", str(planck_like["mask"]),
                 "--size-deg", "4", "--npix", "16", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    usable = planck_like["usable"]
    assert summary["sky"]["usable_fraction"] == pytest.approx(usable.mean())
    # no a_lm in the file: analysed by least squares to 2.5 nside; the sky is band-limited at
    # 128 < 160, so only the float32 rounding of the file (2e-8 rms) is left
    analysis = summary["provenance"]["analysis"]
    assert analysis["lmax"] == 160 and analysis["converged"] and max(analysis["residual"].values()) < 1e-6
    assert "a_lm from the maps: T only (the search is in T" in text and "unit" not in summary["provenance"]
    assert f"sky: map file {planck_like['path']}, mask {planck_like['mask']}, nside 64" in text
    # a search in T analyses T alone (one transform), to RUN_ANALYSIS_EPSILON
    assert analysis["fields"].startswith("T only") and len(analysis["iterations"]) == 1
    assert analysis["epsilon"] == ss.pipeline.RUN_ANALYSIS_EPSILON
    # the report says where the sky came from and how its a_lm were made (it once called every
    # sky without --sky "simulated scalar sky, seed 42")
    page = (out / "report.html").read_text(encoding="utf-8")
    assert f"map file {planck_like['path']}, mask {planck_like['mask']}" in page and "seed 42" not in page
    assert "a_ℓm from the maps" in page and "T only (the search is in T" in page
    # the mask rule: every kept point sits in a usable pixel with no masked pixel centre within
    # the margin (half the 5' beam), checked by brute force with query_disc
    points = ss.CriticalPoints.load(out / "points.fits")
    margin = summary["points"]["mask"]["margin_arcmin"] * ARCMIN
    assert margin == pytest.approx(2.5 * ARCMIN)
    assert usable[points.pix].all()
    for v in hp.ang2vec(points.theta, points.phi):
        assert usable[hp.query_disc(NSIDE, v, margin)].all()
    kept = summary["points"]["mask"]["points"]
    assert kept["kept"] == len(points) < kept["before_mask"]
    # the stacks skip masked samples: the same points stacked on the masked sky, and fewer hits
    # than on the full sky
    sky = ss.read_planck(planck_like["path"], mask=planck_like["mask"])
    saddles = points.select("saddle")
    on_disk = ss.Stack.load(out / "stack-saddle.fits")
    ref = ss.stack(sky, saddles, size=np.radians(4), npix=16)
    np.testing.assert_array_equal(on_disk.hits, ref.hits)
    assert on_disk.hits.sum() < ss.stack(sky.with_mask(None), saddles, size=np.radians(4), npix=16).hits.sum()
    assert "profiles" in summary["theory"]["saddle"]["profiles"]
    # and the catalogue is the one of the true a_lm, filtered by the same mask rule: the analysis
    # and the file's float32 rounding (6e-8 relative) move the points by at most 4.2e-6 pixel
    # (measured on the full sky); an analysis to 1e-4 instead of 1e-7 moves them 1.4e-3 pixel
    from scipy.spatial import cKDTree

    from saddlestack.pipeline import _mask_rule

    truth = ss.Sky(maps=planck_like["maps_uk"], fwhm=ss.io.PLANCK_NATIVE_FWHM, alm=planck_like["alm"])
    expected, _ = _mask_rule(ss.find_critical_points(truth, refine=True), usable, margin, 1.0, NSIDE)
    dist, j = cKDTree(hp.ang2vec(expected.theta, expected.phi)).query(hp.ang2vec(points.theta, points.phi))
    assert len(points) == len(expected) and len(set(j)) == len(j), (len(points), len(expected))
    np.testing.assert_array_equal(points.kind, expected.kind[j])
    assert dist.max() < 1e-3 * hp.nside2resol(NSIDE), dist.max() / hp.nside2resol(NSIDE)


def test_run_re_smooths_a_map_to_the_beam_asked(planck_like, tmp_path):
    """--map with --fwhm-arcmin: the maps are analysed (all three, to RUN_ANALYSIS_EPSILON) and
    re-beamed from 5' to 30'; the catalogue is the one of the true a_lm at 30' (the file holds them
    to its float32 rounding). Measured: the same 9,172 points, moved by at most 4.9e-6 pixel; 1e-3
    pixel is about what an analysis to 1e-4 moved them in the test above (1.4e-3)."""
    from scipy.spatial import cKDTree

    out = tmp_path / "job"
    assert main(["-q", "run", "--map", str(planck_like["path"]), "--fwhm-arcmin", "30", "--size-deg", "4",
                 "--npix", "16", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    analysis = summary["provenance"]["analysis"]
    assert analysis["epsilon"] == ss.pipeline.RUN_ANALYSIS_EPSILON and len(analysis["iterations"]) == 2
    assert summary["sky"]["fwhm_arcmin"] == pytest.approx(30)
    target = beamed(gauss_alm(np.random.default_rng(11)), 30 * ARCMIN)  # the fixture's a_lm at 30'
    truth = ss.Sky(maps=hp.alm2map(target, NSIDE, lmax=128, pol=True), fwhm=30 * ARCMIN,
                   alm=hp.resize_alm(target, 128, 128, summary["band_limit"]["lmax"], summary["band_limit"]["lmax"]))
    expected = ss.find_critical_points(truth, refine=True)
    points = ss.CriticalPoints.load(out / "points.fits")
    dist, j = cKDTree(hp.ang2vec(expected.theta, expected.phi)).query(hp.ang2vec(points.theta, points.phi))
    assert len(points) == len(expected) and len(set(j)) == len(j), (len(points), len(expected))
    np.testing.assert_array_equal(points.kind, expected.kind[j])
    assert dist.max() < 1e-3 * hp.nside2resol(NSIDE), dist.max() / hp.nside2resol(NSIDE)


def test_mask_rule_keeps_what_the_neighbour_rule_drops(planck_like):
    """The cost of find_critical_points' own rule (pixel and its 8 neighbours usable) on a mask of
    point-source holes, against the run's (pixel usable, no masked pixel within half the beam)."""
    from saddlestack.pipeline import _mask_rule

    holes = point_source_mask(NSIDE, 3000, np.radians(0.6), 5)  # 8% of the sky in 1-2 pixel holes
    sky = ss.read_planck(planck_like["path"], mask=holes)
    # the a_lm of the whole map, as the run attaches them (without, a masked sky is re-analysed
    # with its masked pixels zeroed: another field)
    sky = sky.with_mask(None).with_mask(sky.mask)
    import dataclasses

    sky = dataclasses.replace(sky, alm=ss.sims.analyse(sky.maps)[0])
    full = ss.find_critical_points(sky.with_mask(None), refine=True)
    neighbour_rule = ss.find_critical_points(sky, refine=True)
    kept, stats = _mask_rule(full, sky.mask, 2.5 * ARCMIN, 1.0, NSIDE)
    in_usable = int(sky.mask[full.pix].sum())
    # measured: the run's rule keeps all 8406 points in usable pixels (a 2.5' margin is below half
    # a 55' pixel), the neighbour rule 0.68 of them; at a 55' margin the run's rule keeps 0.87
    assert stats["kept"] == len(kept) == in_usable
    assert len(neighbour_rule) < 0.75 * in_usable
    wide, _ = _mask_rule(full, sky.mask, hp.nside2resol(NSIDE), 1.0, NSIDE)
    assert 0.8 * in_usable < len(wide) < 0.95 * in_usable
    assert set(map(tuple, np.c_[neighbour_rule.theta, neighbour_rule.phi].round(9))) <= \
        set(map(tuple, np.c_[kept.theta, kept.phi].round(9)))  # the same points, fewer of them


def test_unit_warning_says_which_unit(planck_like, tmp_path, capsys, monkeypatch):
    assert unit_warning(0.2) is not None and "looks like mK_CMB" in unit_warning(0.2)
    assert "looks like K_CMB" in unit_warning(1e-4)
    assert unit_warning(110.0) is None and unit_warning(0.0) is None
    mk = write_pr3(tmp_path / "mk.fits", hp.reorder(planck_like["maps_uk"] * 1e-3, r2n=True).astype(np.float32),
                   planck_like["usable"], planck_like["usable"], unit="uK_CMB")  # mK values labelled µK
    sky = ss.read_planck(mk)
    assert "looks like mK_CMB" in sky.meta["unit_warning"] and "read as uK_CMB" in sky.meta["unit_warning"]
    assert "unit_warning" not in ss.read_planck(planck_like["path"]).meta
    # the run says it on stdout (the pipeline's steps after reading are stubbed: only the report)
    from saddlestack import pipeline

    def stub(config):
        return {"config": {"map": str(mk)}, "sky": pipeline.sky_summary(sky),
                "provenance": {"unit_warning": sky.meta["unit_warning"]},
                "points": {"method": "gradient", "saddle": 0, "max": 0, "min": 0, "euler": 0,
                           "neighbour": {"max": 0, "min": 0}, "mask": {}},
                "band_limit": {"lmax": 1, "why": ""}, "stacks": {}, "theory": {}, "timings_s": {}, "outputs": []}

    monkeypatch.setattr(pipeline, "run_pipeline", stub)
    assert main(["-q", "run", "--map", str(mk), "--size-deg", "4", "--out", str(tmp_path / "job")]) == 0
    text = capsys.readouterr().out
    assert "WARNING: the T map has rms" in text and "looks like mK_CMB" in text


def test_sky_file_without_alm_gives_the_points_of_its_alm(tmp_path, scalar_spectra, capsys):
    """E points (paper Figure 7) of a sky written without a_lm: the least-squares a_lm give the
    catalogue of the stored ones (band-limited at 2 nside, so the analysis is exact to 1e-10)."""
    nside, lmax = 64, 128
    sky = ss.simulate_sky(scalar_spectra, nside, fwhm=np.radians(1.5), rng=4, lmax=lmax)
    without = tmp_path / "b.fits"
    ss.write_sky(ss.Sky(maps=sky.maps, fwhm=sky.fwhm, meta=sky.meta), without)
    assert main(["-q", "run", "--sky", str(without), "--field", "E", "--size-deg", "4", "--npix", "16",
                 "--out", str(tmp_path / "B")]) == 0
    a = ss.find_critical_points(sky, field="E", refine=True)
    b = ss.CriticalPoints.load(tmp_path / "B" / "points.fits")
    assert a.counts() == b.counts() and b.meta["field"] == "E"
    # positions agree to far below a pixel (0.9 deg): 1e-6 rad allows the analysis' 1e-10
    # relative error through the Newton refinement
    np.testing.assert_allclose(np.c_[a.theta, a.phi], np.c_[b.theta, b.phi], atol=1e-6)
    summary = json.loads((tmp_path / "B" / "summary.json").read_text())
    assert summary["band_limit"]["lmax"] == 160 and summary["provenance"]["analysis"]["converged"]
    # Q, U alone were analysed (a search in E needs no T a_lm), and the E stack is the stack of
    # the E map of the true a_lm, to the analysis' stopping tolerance (pipeline
    # RUN_ANALYSIS_EPSILON, 1e-7 of the a_lm's norm; measured 2.4e-10 of the stack's maximum)
    assert summary["provenance"]["analysis"]["fields"].startswith("E, B only")
    assert set(summary["provenance"]["analysis"]["residual"]) == {"Q", "U"}
    n = summary["provenance"]["analysis"]["iterations"][0]
    assert "E, B only, from Q, U" in capsys.readouterr().out  # the printed summary says so
    assert f"{n} (Q, U) iterations" in (tmp_path / "B" / "report.html").read_text(encoding="utf-8")
    got = ss.Stack.load(tmp_path / "B" / "stack-saddle.fits")
    ref = ss.stack(sky, b.select("saddle"), size=np.radians(4), npix=16, fields=("E",))
    np.testing.assert_allclose(got["E"], ref["E"], rtol=0, atol=1e-7 * np.abs(ref["E"]).max())
    prof = summary["theory"]["saddle"]["profiles"]["profiles"]
    assert {"E_m0", "E_m2c", "Qr_m2c"} <= set(prof)
    assert ss.Stack.load(tmp_path / "B" / "stack-saddle.fits").meta["catalogue_field"] == "E"


@pytest.mark.parametrize("mode, argv", [("vector", ["--nside", "64", "--fwhm-arcmin", "90", "--size-deg", "4"]),
                                        ("tensor", ["--nside", "32", "--fwhm-arcmin", "180"])])
def test_vector_and_tensor_runs(tmp_path, mode, argv):
    """Figure 2's skies end to end: tensor patches default to 20° with the curved-sky model."""
    out = tmp_path / mode
    assert main(["-q", "run", "--mode", mode, *argv, "--npix", "16", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sky"]["meta"]["mode"] == mode
    saddle = summary["theory"]["saddle"]
    assert saddle["images_diagonal"]["model"] == ("curved" if mode == "tensor" else "flat")
    if mode == "tensor":
        assert summary["config"]["size"] is None and ss.Stack.load(out / "stack-saddle.fits").size == \
            pytest.approx(np.radians(20))
    assert np.isfinite(saddle["profiles"]["profiles"]["Qr_m2c"]["chi2"])


def test_jackknife_covariance_matches_delete_one_stacks(scalar_spectra):
    """compare_profiles' delete-one stacks (sums minus one region) against stacking the
    complement of each region directly."""
    sky = ss.simulate_sky(scalar_spectra, 32, fwhm=np.radians(3.0), rng=9, lmax=64)
    pts = ss.find_critical_points(sky, refine=True).select("saddle")
    kw = dict(size=np.radians(20), npix=16)
    full = ss.stack(sky, pts, **kw)
    reg = region_of(pts)
    regions = np.unique(reg)
    comp = compare_profiles(full, compare_stack(full, scalar_spectra, sky).model,
                            [ss.stack(sky, pts[reg == r], **kw) for r in regions], nbins=6)
    vectors = []
    for r in regions:
        rest = ss.stack(sky, pts[reg != r], **kw)
        prof = stack_profiles(rest.images, rest.x, rest.y, kind="saddle", nbins=6)
        vectors.append(np.concatenate(list(prof.values())))
    vectors = np.array(vectors)
    k = len(regions)
    cov = (k - 1) * np.cov(vectors, rowvar=False, ddof=0)  # (K - 1)/K Σ (v_k - v̄)(v_k - v̄)ᵀ
    # the same sums in another order: 1e-9 of the largest variance
    np.testing.assert_allclose(comp.covariance, cov, rtol=0, atol=1e-9 * np.abs(cov).max())
    assert comp.n_regions == k


def test_simulated_covariance_of_the_profiles(scalar_spectra, tmp_path):
    """``covariance_sims``: the profiles' covariance is the sample covariance of the same data
    vector on simulated skies stacked the same way (stacked again here, independently of the
    ensemble runner), and a second run reuses the simulations."""
    from saddlestack import ensemble
    from saddlestack.pipeline import RunConfig, run_pipeline

    kw = dict(nside=32, fwhm=np.radians(3.0), lmax=64, size=np.radians(20), npix=16, nbins=4, seed=5)
    config = RunConfig(out=str(tmp_path / "run"), covariance_sims=8, **kw)
    summary = run_pipeline(config)
    prof = summary["theory"]["saddle"]["profiles"]
    assert prof["n_sims"] == 8 and "simulated" in prof["covariance"]
    assert "n_regions" in summary["theory"]["saddle"]["profiles_jackknife"]
    # the simulations' saddle profiles, by hand: each seed's sky, refined saddles, one stack
    rows = []
    spec = ss.camb_spectra("scalar", lmax=64)  # the simulations' own (CAMB's lensed C_ℓ move ~1e-3 with lmax)
    for seed in ensemble.spawn_seeds(5, 8):
        sky_seed = np.random.SeedSequence(seed.entropy, spawn_key=tuple(seed.spawn_key) + (0,))  # its first child
        sky = ss.simulate_sky(spec, 32, fwhm=np.radians(3.0), rng=np.random.default_rng(sky_seed), lmax=64)
        pts = ss.find_critical_points(sky, refine=True).select("saddle")
        st = ss.stack(sky, pts, size=np.radians(20), npix=16)
        rows.append(np.concatenate(list(stack_profiles(st.images, st.x, st.y, kind="saddle", nbins=4).values())))
    cov = np.cov(np.array(rows), rowvar=False)
    data = summary["theory"]["saddle"]["profiles"]
    name = "T_m2c"
    i = list(data["data_uK"]).index(name)
    sl = slice(4 * i, 4 * i + 4)
    r = np.array(data["data_uK"][name]) - np.array(data["model_uK"][name])
    chi2 = (8 - 4 - 2) / (8 - 1) * r @ np.linalg.solve(cov[sl, sl], r)
    # the same numbers through another route: 1e-8 relative
    assert data["profiles"][name]["chi2"] == pytest.approx(chi2, rel=1e-8)
    # a second run's simulations step reuses the files (the step alone: a whole run costs ~6 s more)
    from saddlestack.pipeline import STACK_FIELDS, _simulated_profiles

    again, info = _simulated_profiles(config, STACK_FIELDS)
    assert info["reused"] == 8 and info["computed"] == 0
    np.testing.assert_array_equal(again["saddle"], ensemble.collect(tmp_path / "run" / "sims", 8,
                                                                    prefix="profile/saddle/"))
    with pytest.raises(ss.InputError, match="covariance_sims"):
        RunConfig(out=str(tmp_path / "x"), covariance_sims=6, **kw)  # 4 bins need more than 6


def test_hartlap_corrected_chi2_has_mean_dof():
    """With the Hartlap factor, the χ² of a vector drawn independently of N simulations has
    expectation p: 2000 trials, N = 20, p = 6 (the factor alone moves the mean by 40%)."""
    from saddlestack.theory.compare import _compare_with

    rng = np.random.default_rng(3)
    p, n, trials = 6, 20, 2000
    a = rng.normal(size=(p, p))
    true = a @ a.T + p * np.eye(p)
    chol = np.linalg.cholesky(true)

    class _St:
        size = 0.1

    chi2 = []
    for _ in range(trials):
        sims = rng.normal(size=(n, p)) @ chol.T
        d = rng.normal(size=p) @ chol.T
        res = _compare_with({"x": d}, {"x": np.zeros(p)}, (np.cov(sims, rowvar=False), n), _St, p, {})
        chi2.append(res.chi2["x"])
    # E = p; the scatter of the mean over 2000 trials is ~ sqrt(2p)·1.5/√2000 ≈ 0.12
    assert abs(np.mean(chi2) - p) < 0.4


def test_run_synthesises_q_u_beside_the_search(tmp_path, monkeypatch):
    """A simulated run searches T while Q, U are synthesised in a background thread, and builds the
    theory's kernels while it waits for them. Its sky
    file must be the direct simulation of its seed bit for bit, its catalogues must name that
    sky (their fingerprint was first taken while Q, U were still zero: the synthesis is held
    back here until the search is done), and its stacks must be those of its catalogue
    on that sky (same hits exactly; images to rounding: the run sums its 48 regions' chunks in
    another order)."""
    import threading

    from saddlestack import pipeline
    from saddlestack.pipeline import RunConfig, run_pipeline
    from saddlestack.sky import sky_fingerprint
    from saddlestack.spectra import camb_spectra

    # The synthesis is held back until the run, done with the search, has built the theory's
    # radial kernels while waiting for it (at most 60 s: a run that skips them fails below). They
    # must be all those the theory step then needs: no kernel is built after that (an empty
    # cache first: other tests fill it).
    released = threading.Event()
    real = pipeline._idle_priority
    monkeypatch.setattr(pipeline, "_idle_priority", lambda fn, *args: (released.wait(60), real(fn, *args)))
    import importlib
    from collections import OrderedDict

    compare = importlib.import_module("saddlestack.theory.compare")  # (the package's `compare` is a function)
    profiles = importlib.import_module("saddlestack.theory.profiles")

    monkeypatch.setattr(profiles, "_kernel_cache", OrderedDict())
    phase, builds = ["search"], []
    real_build, real_prepare = profiles._Kernels._build, compare.prepare_models
    monkeypatch.setattr(profiles._Kernels, "_build",
                        lambda self, *a: (builds.append(phase[0]), real_build(self, *a))[1])

    def prepare(*args, **kwargs):
        phase[0] = "prepare"
        real_prepare(*args, **kwargs)
        phase[0] = "after"
        released.set()

    monkeypatch.setattr(compare, "prepare_models", prepare)

    config = RunConfig(out=str(tmp_path / "run"), nside=64, fwhm=np.radians(1.5), lmax=128, size=np.radians(6),
                       npix=16, seed=3)
    summary = run_pipeline(config)
    assert "polarization_background" in summary["timings_s"]
    assert "theory_kernels" in summary["timings_s"]
    assert "prepare" in builds and "after" not in builds and "search" not in builds
    sky = ss.read_sky(tmp_path / "run" / "sky.fits")
    direct = ss.simulate_sky(camb_spectra("scalar", lmax=128), 64, fwhm=np.radians(1.5), rng=3, lmax=128)
    np.testing.assert_array_equal(sky.maps, direct.maps)
    assert sky.maps[1:].any()
    for name in ("points.fits", "points-neighbour.fits"):
        assert ss.CriticalPoints.load(tmp_path / "run" / name).meta["sky"] == sky_fingerprint(direct)
    points = ss.CriticalPoints.load(tmp_path / "run" / "points.fits")
    on_disk = ss.Stack.load(tmp_path / "run" / "stack-saddle.fits")
    ref = ss.stack(sky, points.select("saddle"), size=np.radians(6), npix=16)
    np.testing.assert_array_equal(on_disk.hits, ref.hits)
    for f in ref.images:
        np.testing.assert_allclose(on_disk.images[f], ref.images[f], rtol=0, atol=1e-12 * np.abs(ref.images[f]).max())


@pytest.mark.parametrize("overlap", [True, False])
def test_neighbour_stacks_beside_the_refinement_are_the_direct_ones(tmp_path, monkeypatch, overlap):
    """The run stacks the neighbour-method hot and cold spots in a second thread while the
    refinement runs (when numba's threading layer allows it), else after the other stacks.
    Either way they are the stacks of those points by a direct call: the same hits exactly, the
    images to 1e-12 of their maximum (one thread instead of two sums the same pixels in other
    chunks: rounding only)."""
    from saddlestack.pipeline import RunConfig, run_pipeline
    from saddlestack.theory import select_spots

    monkeypatch.setattr(ss.threads, "can_overlap", lambda: overlap)
    config = RunConfig(out=str(tmp_path / "run"), nside=64, fwhm=np.radians(1.5), lmax=128, size=np.radians(6),
                       npix=16, seed=3, neighbour_stacks=True)
    summary = run_pipeline(config)
    assert ("stacks_neighbour_background" in summary["timings_s"]) == overlap
    sky = ss.read_sky(tmp_path / "run" / "sky.fits")
    hot_cold = ss.CriticalPoints.load(tmp_path / "run" / "points-neighbour.fits")
    for kind in ("max", "min"):
        on_disk = ss.Stack.load(tmp_path / "run" / f"stack-{kind}-neighbour.fits")
        ref = ss.stack(sky, select_spots(hot_cold, kind), size=np.radians(6), npix=16, orientation="random", rng=3)
        np.testing.assert_array_equal(on_disk.hits, ref.hits)
        for f in ref.images:
            np.testing.assert_allclose(on_disk.images[f], ref.images[f], rtol=0,
                                       atol=1e-12 * np.abs(ref.images[f]).max())
