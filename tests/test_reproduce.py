"""``saddlestack reproduce --quick`` as a real subprocess, with a synthetic Planck PR3 map.

One run (about a minute of CPU at Nside 256) serves every test of this module.
"""
import json
import math
import subprocess
import sys

import healpy as hp
import numpy as np
import pytest
from astropy.io import fits

import saddlestack as ss
from saddlestack.cli import main
from saddlestack.report import verdict_class

#: Files the quick run must write besides those named in reproduce.json.
FIGURES = ("fig2-saddle-stacks.png", "fig3-fourier-bessel.png", "fig4-q-m4-vs-u.png", "fig5-q-m0-profiles.png",
           "fig6-map-saddle-stacks.png", "fig7-E-saddle-stacks.png", "fig8-stack-model-residual.png",
           "figA-hot-cold-spots.png", "fig-birefringence.png")


def write_pr3(path, sky, tmask):
    """A sky in the Planck PR3 COM_CMB_IQU layout: K_CMB, NESTED, float32, TMASK/PMASK."""
    maps = hp.reorder(np.asarray(sky.maps) * 1e-6, r2n=True).astype(np.float32)
    mask = hp.reorder(tmask.astype(float), r2n=True).astype(np.float32)
    cols = [fits.Column(name=n, format="E", unit="K_CMB", array=m) for n, m in
            zip(("I_STOKES", "Q_STOKES", "U_STOKES"), maps)]
    cols += [fits.Column(name="TMASK", format="E", array=mask),
             fits.Column(name="PMASK", format="E", array=np.ones_like(mask))]
    hdr = fits.Header([("EXTNAME", "COMP-MAP"), ("PIXTYPE", "HEALPIX"), ("POLCCONV", "COSMO"),
                       ("ORDERING", "NESTED"), ("NSIDE", sky.nside), ("INDXSCHM", "IMPLICIT")])
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(cols, header=hdr)]).writeto(path)
    return path


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, spectra_cache):
    """The real command, as a user runs it, on a synthetic SMICA-like file (Nside 128, 5′)."""
    base = tmp_path_factory.mktemp("reproduce")
    spec = ss.camb_spectra("scalar", lmax=383, cache_path=spectra_cache)
    sky = ss.simulate_sky(spec, 128, fwhm=math.radians(5 / 60), rng=7)
    theta, _ = hp.pix2ang(128, np.arange(hp.nside2npix(128)))
    planck = write_pr3(base / "COM_CMB_IQU-smica_128_R3.00_full.fits", sky, np.abs(np.degrees(theta) - 90) > 20)
    out = base / "out"
    proc = subprocess.run([sys.executable, "-m", "saddlestack", "reproduce", "--quick", "--planck", str(planck),
                           "--out", str(out)], capture_output=True, text=True, timeout=900)
    return {"proc": proc, "out": out}


def test_exit_status_and_summary_line(quick_run):
    proc = quick_run["proc"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "report.html" in proc.stdout and "numbers of the paper" in proc.stdout
    assert "\r" not in proc.stderr  # not a terminal: no progress-bar updates in a log


def test_every_listed_file_exists_and_parses(quick_run):
    out = quick_run["out"]
    res = json.loads((out / "reproduce.json").read_text())
    listed = set(res["outputs"])
    assert set(FIGURES) <= listed
    for name in listed:
        path = out / name
        assert path.is_file(), name
        if name.endswith(".fits"):
            with fits.open(path) as hdul:  # astropy parses every extension
                assert len(hdul) > 1 and all(h.data is not None for h in hdul[1:])
            st = ss.Stack.load(path)
            assert st.n_points > 0 and all(np.isfinite(im).all() for im in st.images.values())
        elif name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            import matplotlib.image as mpimg

            assert mpimg.imread(path).ndim == 3
        elif name.endswith(".json"):
            json.loads(path.read_text())


def test_report_embeds_every_figure_and_the_numbers_table(quick_run):
    import base64

    out = quick_run["out"]
    page = (out / "report.html").read_text(encoding="utf-8")
    for name in FIGURES:  # each image is in the page, byte for byte
        assert base64.b64encode((out / name).read_bytes()).decode() in page, name
    assert "Numbers the paper states" in page
    for text in ("274,000", "0.513", "1.027", "1/√3", "the paper is wrong", "reproduced"):
        assert text in page, text
    # self-contained: nothing is fetched (the only src= are data: URIs, the only links anchors)
    assert "http://" not in page and "https://" not in page
    assert page.count('src="data:image/png;base64,') == page.count("src=")


def test_numbers_table_has_a_verdict_for_every_row(quick_run):
    res = json.loads((quick_run["out"] / "reproduce.json").read_text())
    rows = {r["quantity"]: r for r in res["numbers"]}
    assert len(rows) >= 15
    assert all(verdict_class(r["verdict"]) for r in rows.values())
    wrong = {q for q, r in rows.items() if verdict_class(r["verdict"]) == "wrong"}
    assert any("prefactor" in q for q in wrong) and any("eigenvalues" in q for q in wrong)
    assert any("sign of B" in q for q in wrong)
    # The prefactor verdict rests on a measured amplitude: independent of the paper, the
    # simulated T stack has amplitude 1 against the package's model (1.027), not 2 (0.513).
    # 0.05 is ~20x the diagonal error at this Nside and still far from 2.
    amp = res["modes"]["scalar"]["fit"]["T"]["amplitude"]
    assert abs(amp - 1) < 0.05
    # measured mean eigenvalues of the saddles, in σκ/√8: the flat Kac-Rice 2.054 within 2 %
    # (the refined catalogue misses ~2 % of the points at Nside 256, 30′, mostly close pairs)
    assert "+2.0" in rows["mean saddle eigenvalues ⟨λ±⟩ [σ/a² of eq. XX]"]["package"]


def test_summary_counts_match_the_stacks(quick_run):
    out = quick_run["out"]
    res = json.loads((out / "reproduce.json").read_text())
    for mode in ("scalar", "vector", "tensor"):
        st = ss.Stack.load(out / f"stack-saddle-{mode}.fits")
        assert st.n_points == res["modes"][mode]["counts"]["saddle"]
    assert ss.Stack.load(out / "stack-saddle-map.fits").n_points == res["map"]["counts"]["saddle"]
    assert res["map"]["usable_fraction"] < 0.8  # the file's TMASK was applied


def test_figure4_best_turn_is_22_5_degrees(quick_run):
    """Independent of the paper's argument: the model's Q without m = 0 is its U turned by
    22.5° (0.25° grid), and so is the stack's within 1°."""
    m4 = json.loads((quick_run["out"] / "reproduce.json").read_text())["m4_rotation"]
    assert m4["best_turn_model_deg"] == pytest.approx(-22.5, abs=0.25)
    assert m4["best_turn_stack_deg"] == pytest.approx(-22.5, abs=1.0)


def test_reproduce_argument_errors(tmp_path, capsys):
    assert main(["reproduce", "--quick", "--planck", str(tmp_path / "missing.fits"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--planck" in err and "no such file" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["reproduce", "--quick", "--out", str(afile)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["reproduce", "--bogus", "--out", str(tmp_path / "o")]) == 2
