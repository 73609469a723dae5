"""Fail fast: every argument is checked before any expensive step, errors speak the units the
user typed, nothing is left on disk by a refused run, and a run that fails later leaves only
complete files and a FAILED marker."""
import importlib
import json
import math
import signal
import subprocess
import sys

import healpy as hp
import numpy as np
import pytest

import saddlestack as ss
from saddlestack import critical, io, pipeline, sims, spectra
from saddlestack.cli import main
from saddlestack.pipeline import ConfigError, RunConfig
from saddlestack.spectra import BEAM_POWER_FLOOR, default_lmax


@pytest.fixture
def no_work(monkeypatch):
    """Replace every expensive step by a trap; the list records any that was reached."""
    reached = []

    def trap(name):
        def f(*args, **kwargs):
            reached.append(name)
            raise AssertionError(f"{name} was called before validation finished")
        return f

    for module, name in ((spectra, "camb_spectra"), (sims, "simulate_sky"), (io, "read_sky"), (io, "read_planck"),
                         (sims, "analyse"),
                         (critical, "find_critical_points"), (pipeline, "run_pipeline")):
        monkeypatch.setattr(module, name, trap(name))
    return reached


@pytest.fixture
def small_sky(tmp_path_factory):
    path = tmp_path_factory.mktemp("sky") / "sky.fits"
    spec = ss.camb_spectra("scalar", lmax=64)
    ss.write_sky(ss.simulate_sky(spec, 32, fwhm=np.radians(1.0), rng=5, lmax=64), path)
    return path


BAD_RUNS = [
    (["--nside", "64", "--size-deg", "50"], "--size-deg 50: the patch side must be ≤ 20 deg"),
    (["--nside", "64", "--size-deg", "2"], "--size-deg 2: the patch side must be ≥ 3.665 deg (at least 4 pixels"),
    (["--nside", "1000"], "--nside 1000: the HEALPix Nside must be a power of two"),
    (["--fwhm-arcmin", "-3"], "--fwhm-arcmin -3: the beam FWHM must be ≥ 0 arcmin"),
    (["--fwhm-arcmin", "nan"], "--fwhm-arcmin nan: the beam FWHM must be a finite number"),
    (["--alpha-deg", "100"], "--alpha-deg 100: the birefringence angle must be ≤ 90 deg"),
    (["--pol-noise", "-1"], "--pol-noise -1: the polarisation noise must be ≥ 0 µK·arcmin"),
    (["--npix", "3"], "--npix 3: the bins per side must be ≥ 8"),
    (["--nside", "64", "--lmax", "500"], "--lmax 500: the band limit must be ≤ 191 (3·nside − 1 for nside 64)"),
    (["--seed", "-4"], "--seed -4: the seed must be ≥ 0"),
    (["--sky", "missing.fits"], "sky file missing.fits does not exist"),
    (["--map", "missing.fits"], "map file missing.fits does not exist"),
    (["--unit", "mK_CMB"], "--unit only applies to a map (--map)"),
    (["--mask", "m.fits"], "--mask m.fits: a mask needs a sky file or a map to apply to"),
    (["--nside", "64", "--mask-margin-arcmin", "-1"], "--mask-margin-arcmin -1: the mask margin must be ≥ 0 arcmin"),
    (["--nside", "64", "--nbins", "2"], "--nbins 2: the radial bins of the profiles must be ≥ 3"),
    (["--nside", "64", "--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["--nside", "64", "--field", "X"], "argument --field: invalid choice: 'X'"),
]


@pytest.mark.parametrize("argv, message", BAD_RUNS, ids=[" ".join(a) for a, _ in BAD_RUNS])
def test_bad_run_fails_before_any_work(tmp_path, capsys, no_work, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "D"
    assert main(["-q", "run", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err  # one line, in the units typed
    assert no_work == []
    assert not out.exists()


def test_sky_file_checked_from_its_header(tmp_path, capsys, no_work, small_sky):
    not_fits = tmp_path / "notes.fits"
    not_fits.write_text("not a FITS file")
    assert main(["-q", "run", "--sky", str(not_fits), "--out", str(tmp_path / "D")]) == 2
    assert "not a readable FITS file" in capsys.readouterr().err
    # simulation settings cannot be mixed with a sky file (they would be silently ignored)
    assert main(["-q", "run", "--sky", str(small_sky), "--nside", "64", "--out", str(tmp_path / "D")]) == 2
    assert "--nside describes a simulation" in capsys.readouterr().err
    # the patch is checked against the file's own Nside (32: pixel 110', 4 pixels = 7.3 deg)
    assert main(["-q", "run", "--sky", str(small_sky), "--size-deg", "4", "--out", str(tmp_path / "D")]) == 2
    assert "--size-deg 4: the patch side must be ≥ 7.329 deg" in capsys.readouterr().err
    # a temperature-only file cannot give E critical points
    t_only = tmp_path / "t.fits"
    hp.write_map(t_only, np.zeros((3, 12 * 32 * 32)), column_names=["I_STOKES", "Q_STOKES", "U_STOKES"])
    from astropy.io import fits

    with fits.open(t_only, mode="update") as hdul:
        hdul[1].header["SS_META"] = json.dumps({"has_pol": False})
    assert main(["-q", "run", "--sky", str(t_only), "--field", "E", "--size-deg", "10",
                 "--out", str(tmp_path / "D")]) == 2
    assert "temperature-only" in capsys.readouterr().err
    assert no_work == [] and not (tmp_path / "D").exists()


def test_map_and_mask_checked_from_their_headers(tmp_path, capsys, no_work):
    """--map/--mask: the Planck file and the mask are read as headers only before any work."""
    from test_io import write_pr3

    nside = 16
    npix = 12 * nside**2
    ones = np.ones(npix, bool)
    path = write_pr3(tmp_path / "COM_CMB_IQU-smica_16_R3.00_full.fits", np.zeros((3, npix), np.float32), ones, ones,
                     nside=nside)
    other = tmp_path / "mask32.fits"
    hp.write_map(other, np.ones(12 * 32**2), nest=False, dtype=np.float64)
    runs = [(["--mask", str(other)], f"mask file {other} has Nside 32 but {path} has Nside 16"),
            (["--fwhm-arcmin", "3"], "--fwhm-arcmin 3: the target beam FWHM must be ≥ 5 arcmin (the native beam"),
            (["--native-fwhm-arcmin", "0"], "--native-fwhm-arcmin 0: the native beam FWHM must be > 0"),
            (["--nside", "64"], "--nside describes a simulation"),
            (["--sky", str(path)], "give a sky file or a map, not both")]
    for extra, message in runs:
        assert main(["-q", "run", "--map", str(path), "--size-deg", "20", *extra, "--out", str(tmp_path / "D")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (extra, err)
    rj = write_pr3(tmp_path / "rj.fits", np.zeros((3, npix), np.float32), ones, ones, nside=nside, unit="K_RJ")
    assert main(["-q", "run", "--map", str(rj), "--size-deg", "20", "--out", str(tmp_path / "D")]) == 2
    assert "unknown unit 'K_RJ' for column I_STOKES" in capsys.readouterr().err
    assert no_work == [] and not (tmp_path / "D").exists()


def test_usage_errors_are_one_line_in_a_real_process(tmp_path):
    """An unknown option, a missing file and a mask of another Nside: exit 2, one stderr line."""
    from test_io import write_pr3

    nside = 16
    ones = np.ones(12 * nside**2, bool)
    path = write_pr3(tmp_path / "map.fits", np.zeros((3, 12 * nside**2), np.float32), ones, ones, nside=nside)
    other = tmp_path / "mask8.fits"
    hp.write_map(other, np.ones(12 * 8**2), dtype=np.float64)
    for argv, message in ((["--bogus"], "unrecognized arguments: --bogus"),
                          (["--map", str(tmp_path / "nope.fits")], "nope.fits does not exist"),
                          (["--map", str(path), "--mask", str(other)], "has Nside 8 but")):
        proc = subprocess.run([sys.executable, "-m", "saddlestack", "run", *argv, "--out", str(tmp_path / "D")],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr and not (tmp_path / "D").exists()


def test_other_commands_validate_first(tmp_path, capsys, no_work, small_sky):
    assert main(["-q", "simulate", "--nside", "1000", "--out", str(tmp_path / "x.fits")]) == 2
    assert "--nside 1000: the HEALPix Nside must be a power of two" in capsys.readouterr().err
    assert main(["-q", "simulate", "--fwhm-arcmin", "-1", "--out", str(tmp_path / "x.fits")]) == 2
    assert "--fwhm-arcmin -1: the beam FWHM must be ≥ 0 arcmin" in capsys.readouterr().err
    assert main(["-q", "stack", str(small_sky), str(tmp_path / "p.fits"), "--size-deg", "30",
                 "--out", str(tmp_path / "s.fits")]) == 2
    assert "--size-deg 30: the patch side must be ≤ 20 deg" in capsys.readouterr().err
    assert main(["-q", "points", str(small_sky), "--nu-min", "1", "--nu-max", "0", "--out",
                 str(tmp_path / "p.fits")]) == 2
    assert "--nu-min 1.0 is above --nu-max 0.0" in capsys.readouterr().err
    assert no_work == [] and not list(tmp_path.glob("*.fits"))


def test_api_errors_stay_in_radians():
    with pytest.raises(ConfigError, match=r"fwhm -0\.001: the beam FWHM must be ≥ 0 rad") as info:
        RunConfig(fwhm=-0.001)
    assert info.value.param == "fwhm" and isinstance(info.value, ss.InputError)
    with pytest.raises(ConfigError, match="size 0.5: the patch side must be ≤ 0.3491 rad"):
        RunConfig(size=0.5)


def test_usage_conventions(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"saddlestack {ss.__version__}"
    assert main(["run", "--help"]) == 0
    text = capsys.readouterr().out
    assert "0  success" in text and "1  failure during the run" in text and "2  bad input" in text
    assert main(["run", "--no-such-option"]) == 2  # argparse's usage error, not a traceback


@pytest.mark.parametrize("fwhm_arcmin, nside", [(6.0, 2048), (10.0, 1024), (30.0, 512)])
def test_default_lmax_follows_the_beam(fwhm_arcmin, nside):
    fwhm = math.radians(fwhm_arcmin / 60)
    lmax, why = default_lmax(fwhm, nside)
    b2 = hp.gauss_beam(fwhm, lmax=3 * nside - 1) ** 2  # healpy's Gaussian beam, the independent reference
    assert b2[lmax] < BEAM_POWER_FLOOR <= b2[lmax - 1]  # the first ℓ below the stated floor
    assert lmax <= 3 * nside - 1 and "b_ℓ²" in why


def test_default_lmax_bounded_by_the_spectra():
    # a 5' beam keeps b_ℓ² = 1.2e-6 at ℓ = 6000, the highest ℓ camb_spectra computes: the run
    # must not ask for more (it would fail after validation)
    lmax, why = default_lmax(math.radians(5 / 60), 2048)
    assert lmax == spectra.MAX_LMAX == 6000 and "CAMB" in why
    assert RunConfig(nside=2048, fwhm=math.radians(5 / 60)).band_limit()[0] == 6000
    with pytest.raises(ConfigError, match="the CAMB spectra's highest ℓ"):
        RunConfig(nside=4096, lmax=7000)


def test_default_lmax_bounded_by_the_pixel():
    # a 90' beam at nside 64 keeps b_ℓ² = 0.011 at ℓ = 191: the pixel sets the band limit
    lmax, why = default_lmax(math.radians(1.5), 64)
    assert lmax == 191 and "3·nside − 1" in why
    assert RunConfig(nside=64, fwhm=math.radians(1.5), size=math.radians(10)).band_limit()[0] == 191
    assert RunConfig(nside=64, lmax=100, size=math.radians(10)).band_limit() == (100, "set explicitly")


def test_not_fitted_amplitudes_are_null_with_a_reason():
    summary = {"theory": {"max": {"T": {"amplitude": 1.0, "amplitude_error": 0.1},
                                  "Ur": {"amplitude": math.nan, "amplitude_error": math.nan, "chi2": 3.0}}}}
    clean = pipeline._readable(summary)
    assert clean["theory"]["max"]["Ur"] == {"amplitude": None, "amplitude_error": None, "chi2": 3.0,
                                            "not_fitted": "the model is zero"}
    assert clean["theory"]["max"]["T"]["amplitude"] == 1.0
    json.dumps(clean, allow_nan=False)


def test_failure_during_the_run_leaves_complete_files_and_a_marker(tmp_path, capsys, monkeypatch):
    stacking_module = importlib.import_module("saddlestack.stacking")

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(stacking_module, "stack", broken)
    out = tmp_path / "job"
    assert main(["-q", "run", "--nside", "32", "--fwhm-arcmin", "120", "--size-deg", "16", "--npix", "8",
                 "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "failed during step 'stacks': RuntimeError: disk on fire" in err
    marker = json.loads((out / "FAILED").read_text())
    assert marker["step"] == "stacks" and marker["message"] == "disk on fire"
    assert {"sky.fits", "points.fits", "points-neighbour.fits"} <= set(marker["completed"])
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no half-written file
    ss.read_sky(out / "sky.fits")  # what is there is complete
    ss.CriticalPoints.load(out / "points.fits")


def test_failure_before_any_file_leaves_no_folder(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no spectra today")

    monkeypatch.setattr(spectra, "camb_spectra", broken)
    out = tmp_path / "a" / "job"
    assert main(["-q", "run", "--nside", "32", "--fwhm-arcmin", "120", "--size-deg", "16", "--out", str(out)]) == 1
    assert "failed during step 'spectra'" in capsys.readouterr().err
    assert not out.exists()


def test_sigterm_during_stacking(tmp_path):
    """A real process, sent SIGTERM while it stacks, keeps only complete files and the marker."""
    out = tmp_path / "job"
    with subprocess.Popen([sys.executable, "-m", "saddlestack", "run", "--nside", "256", "--fwhm-arcmin", "30",
                           "--npix", "80", "--out", str(out)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) as proc:
        try:
            for line in proc.stderr:  # INFO log lines: "step stacks ..." opens the stacking step
                if "step stacks" in line:
                    proc.send_signal(signal.SIGTERM)
                    break
            rest = proc.stderr.read()
            assert proc.wait(timeout=120) == 1
        finally:
            proc.kill()
    assert "failed during step 'stacks': Terminated: terminated by SIGTERM" in rest
    marker = json.loads((out / "FAILED").read_text())
    assert marker["step"] == "stacks" and marker["error"] == "Terminated"
    names = {p.name for p in out.iterdir()}
    assert names == {"FAILED", "sky.fits", "points.fits", "points-neighbour.fits"}, names
    ss.CriticalPoints.load(out / "points-neighbour.fits")
