"""The command line: main([...]) in-process, and one real subprocess run."""
import json
import subprocess
import sys

import healpy as hp
import numpy as np
import pytest

import saddlestack as ss
from saddlestack.cli import main


def test_simulate_and_info(tmp_path, capsys):
    out = tmp_path / "sky.fits"
    assert main(["-q", "simulate", "--nside", "32", "--fwhm-arcmin", "60", "--seed", "7", "--lmax", "64",
                 "--out", str(out)]) == 0
    sky = ss.read_sky(out)
    assert sky.nside == 32 and sky.meta["seed"] == 7
    assert sky.fwhm == pytest.approx(np.radians(1.0))
    # healpy reads what we wrote.
    np.testing.assert_allclose(hp.read_map(out, field=0), sky.maps[0])
    # The same command through the API gives the same sky (the CLI only converts units).
    spec = ss.camb_spectra("scalar", lmax=64)
    direct = ss.simulate_sky(spec, 32, fwhm=np.radians(1.0), rng=7, lmax=64)
    np.testing.assert_array_equal(direct.maps, sky.maps)
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "nside 32" in text and "fwhm 60.00 arcmin" in text


def test_run_writes_outputs(tmp_path, capsys):
    out = tmp_path / "job"
    assert main(["-q", "run", "--nside", "64", "--lmax", "128", "--fwhm-arcmin", "90", "--size-deg", "16",
                 "--npix", "16", "--neighbour-stacks", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sky"]["nside"] == 64
    for name in ("sky.fits", "points.fits", "points-neighbour.fits", "stack-saddle.fits", "stack-max.fits",
                 "stack-min.fits", "stack-saddle.png", "stack-saddle-model.png", "profile-saddle-Q-m0.png",
                 "fb-power-saddle.png"):
        assert (out / name).exists(), name
    text = capsys.readouterr().out
    assert "saddlestack run" in text and "stack on saddle" in text
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left
    # what was written is what was summarised: the catalogue and the stacks
    points = ss.CriticalPoints.load(out / "points.fits")
    assert summary["points"]["saddle"] == points.counts()["saddle"]
    saddle = ss.Stack.load(out / "stack-saddle.fits")
    assert saddle.n_points == summary["stacks"]["saddle"]["n_points"] == points.counts()["saddle"]
    assert set(summary["theory"]["saddle"]["images_diagonal"]) >= {"T", "Qr", "Ur", "covariance"}
    assert np.isfinite(summary["theory"]["saddle"]["images_diagonal"]["T"]["amplitude"])
    # exact extrema are compared through their profiles; neighbour-method spots are not compared
    assert "jackknife" in summary["theory"]["max"]["profiles"]["covariance"]
    assert "not_compared" in summary["theory"]["max-neighbour"]
    assert summary["config"]["neighbour_stacks"] and (out / "stack-min-neighbour.fits").exists()


def test_stack_command(tmp_path, capsys):
    sky_path, pts, out = tmp_path / "sky.fits", tmp_path / "points.fits", tmp_path / "stack.fits"
    assert main(["-q", "simulate", "--nside", "64", "--fwhm-arcmin", "90", "--seed", "3", "--lmax", "128",
                 "--out", str(sky_path)]) == 0
    assert main(["-q", "points", str(sky_path), "--out", str(pts)]) == 0
    capsys.readouterr()
    assert main(["-q", "stack", str(sky_path), str(pts), "--kind", "saddle", "--size-deg", "12", "--npix", "12",
                 "--fields", "T,Qr", "--out", str(out), "--png", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").exists()
    got = ss.Stack.load(out)
    # the same stack through the API
    sky, points = ss.read_sky(sky_path), ss.CriticalPoints.load(pts).select("saddle")
    ref = ss.stack(sky, points, size=np.radians(12), npix=12, fields=("T", "Qr"))
    assert got.n_points == ref.n_points == points.counts()["saddle"]
    np.testing.assert_array_equal(got["T"], ref["T"])
    np.testing.assert_array_equal(got.hits, ref.hits)
    # the tangential-positive convention flips Qr and nothing else
    flip = tmp_path / "flip.fits"
    assert main(["-q", "stack", str(sky_path), str(pts), "--size-deg", "12", "--npix", "12", "--fields", "T,Qr",
                 "--tangential-positive", "--out", str(flip)]) == 0
    flipped = ss.Stack.load(flip)
    np.testing.assert_array_equal(flipped["Qr"], -got["Qr"])
    np.testing.assert_array_equal(flipped["T"], got["T"])
    # a catalogue from another sky is refused with a named error, and nothing is written
    other = tmp_path / "other.fits"
    assert main(["-q", "simulate", "--nside", "64", "--fwhm-arcmin", "90", "--seed", "4", "--lmax", "128",
                 "--out", str(other)]) == 0
    capsys.readouterr()
    assert main(["-q", "stack", str(other), str(pts), "--out", str(tmp_path / "bad.fits")]) == 2
    assert "another sky" in capsys.readouterr().err
    assert not (tmp_path / "bad.fits").exists()


def test_bad_input_exit_code(tmp_path, capsys):
    assert main(["-q", "simulate", "--nside", "33", "--out", str(tmp_path / "x.fits")]) == 2
    assert "power of two" in capsys.readouterr().err
    assert not (tmp_path / "x.fits").exists()


def test_subprocess_simulate(tmp_path):
    out = tmp_path / "sky.fits"
    proc = subprocess.run([sys.executable, "-m", "saddlestack", "-q", "simulate", "--nside", "16", "--lmax", "32",
                           "--fwhm-arcmin", "120", "--seed", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert out.exists() and "wrote" in proc.stdout


def test_points_command(tmp_path, capsys):
    sky_path, out = tmp_path / "sky.fits", tmp_path / "points.fits"
    assert main(["-q", "simulate", "--nside", "32", "--fwhm-arcmin", "180", "--seed", "2", "--lmax", "64",
                 "--out", str(sky_path)]) == 0
    capsys.readouterr()
    assert main(["-q", "points", str(sky_path), "--refine", "--exhaustive", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    points = ss.CriticalPoints.load(out)
    rows = {line.split()[0]: line.split()[1:] for line in text.splitlines() if line.strip().startswith(("saddle", "max", "min"))}
    for kind, n in points.counts().items():
        assert int(rows[kind][0]) == n  # the printed count is the catalogue's
    # A complete catalogue of a full sky: Morse's Euler characteristic.
    assert "Euler characteristic N_max + N_min - N_saddle = 2" in text
    assert points.euler == 2
    assert main(["-q", "points", str(sky_path), "--exhaustive", "--out", str(out)]) == 2
    assert "--exhaustive only applies with --refine" in capsys.readouterr().err


def _parses(path):
    """Open an output as what its name says it is."""
    if path.suffix == ".fits":
        from astropy.io import fits

        with fits.open(path) as hdul:
            hdul.verify("exception")
            for hdu in hdul:
                _ = hdu.data
    elif path.suffix == ".json":
        json.loads(path.read_text())
    elif path.suffix == ".png":
        import matplotlib.image

        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert matplotlib.image.imread(path).ndim == 3
    elif path.suffix == ".html":  # the run's self-contained report
        text = path.read_text()
        assert text.lstrip().lower().startswith("<!doctype html") and "</html>" in text
    else:
        raise AssertionError(f"unexpected output {path.name}")


def test_subprocess_run_nside_128(tmp_path):
    """The main job as a user runs it: a real process, every listed output parses, and the
    summary's counts are the catalogue's and the stacks'."""
    out = tmp_path / "tmp"
    proc = subprocess.run([sys.executable, "-m", "saddlestack", "-q", "run", "--nside", "128", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    listed = summary["outputs"]
    assert set(listed) == {p.name for p in out.iterdir()} and set(summary["figures"]) <= set(listed)
    for name in listed:
        _parses(out / name)
    points = ss.CriticalPoints.load(out / "points.fits")
    neighbour = ss.CriticalPoints.load(out / "points-neighbour.fits")
    for kind, n in points.counts().items():
        assert summary["points"][kind] == n
    assert summary["points"]["neighbour"] == neighbour.counts()
    # the neighbour-method stacks (paper App. A) only with --neighbour-stacks
    assert not [n for n in listed if n.startswith("stack-") and "neighbour" in n]
    assert ss.Stack.load(out / "stack-saddle.fits").n_points == points.counts()["saddle"]
    for kind in ("max", "min"):
        cut = points.select(kind)
        n = int(np.count_nonzero(cut.nu >= 0 if kind == "max" else cut.nu <= 0))
        assert ss.Stack.load(out / f"stack-{kind}.fits").n_points == summary["stacks"][kind]["n_points"] == n
    assert "stack on saddle" in proc.stdout and "profiles/theory on max" in proc.stdout


def test_command_exit_keeps_threads_atexit_and_output(tmp_path):
    """The command exits without Python's finalisation (cli._exit_now: 0.7-0.9 s of freeing
    numba's kernels after a run), but only once its non-daemon threads have finished and its
    atexit handlers have run, with the status it was given and its buffered output written."""
    code = ("import atexit, pathlib, sys, threading, time\n"
            "from saddlestack import cli\n"
            f"d = pathlib.Path({str(tmp_path)!r})\n"
            "atexit.register(lambda: (d / 'atexit').write_text('ran'))\n"
            "threading.Thread(target=lambda: (time.sleep(0.5), (d / 'thread').write_text('done'))).start()\n"
            "sys.stdout.write('no newline, still buffered')\n"
            "cli._exit_now(3)\n"
            "(d / 'after').write_text('must not run')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == "no newline, still buffered"
    assert (tmp_path / "atexit").read_text() == "ran" and (tmp_path / "thread").read_text() == "done"
    assert not (tmp_path / "after").exists()


def test_import_and_help_load_no_heavy_dependency():
    """``import saddlestack`` and ``saddlestack --help`` import healpy, scipy, astropy,
    matplotlib, numba and camb only when a name needs them (PEP 562 attributes): the help
    of a CLI and every spawned worker used to pay 2 s for them. Every public name resolves."""
    heavy = ("healpy", "scipy", "astropy", "matplotlib", "numba", "camb", "ducc0")
    code = ("import sys, saddlestack, saddlestack.cli\n"
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]", proc.stdout
    for name in ss.__all__:
        assert getattr(ss, name) is not None, name
    assert set(ss.__all__) <= set(dir(ss))
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        ss.no_such_name
