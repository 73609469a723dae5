"""report.html: one self-contained page (embedded PNG, no network), for reproduce and for one run."""
import base64
import math

import numpy as np
import pytest

from saddlestack import InputError
from saddlestack.pipeline import RunConfig, run_pipeline
from saddlestack.plots import plot_profiles, polarization_rods, rod_angles
from saddlestack.report import Figure, Section, Table, fmt, render_page, verdict_class, write_page, write_run_report


@pytest.fixture
def png(tmp_path):
    r = np.linspace(0, 0.03, 10)
    return plot_profiles(r, {"stack": np.sin(r * 100), "theory": np.sin(r * 100)}, tmp_path / "p.png", title="t")


def test_page_embeds_images_and_escapes_text(tmp_path, png):
    sections = [Section("A <b> & c", paragraphs=("x < y",), tables=(Table(("q", "v"), [["<i>", 1234567]]),),
                        figures=(Figure("fig", png, paper="paper says", ours="we find"),))]
    path = write_page(tmp_path / "r.html", "T & T", sections, intro=("hello",))
    page = path.read_text(encoding="utf-8")
    assert base64.b64encode(png.read_bytes()).decode() in page
    assert "<b>" not in page.split("<body>")[1].split("<h3>")[0].replace("<b>The paper", "")  # user text escaped
    assert "A &lt;b&gt; &amp; c" in page and "&lt;i&gt;" in page and "1,234,567" in page
    assert "http" not in page  # nothing to fetch


def test_non_png_is_refused(tmp_path):
    bad = tmp_path / "x.png"
    bad.write_bytes(b"GIF89a")
    with pytest.raises(InputError, match="not a PNG"):
        render_page("t", [Section("s", figures=(Figure("f", bad),))])


def test_verdict_classes_and_numbers():
    assert verdict_class("reproduced: fine") == "ok"
    assert verdict_class("not reproduced (reason)") == "bad"
    assert verdict_class("the paper is wrong") == "wrong"
    assert fmt(None) == fmt(math.nan) == "–" and fmt(274000) == "274,000" and fmt(1.02698) == "1.027"


def test_rods_follow_the_polarisation_angle():
    """A radial pattern (Q_r > 0 everywhere): Q + iU = P e^{2iψ}, so the rods point along the
    azimuth ψ (radial), an exact identity of the COSMO patch frame."""
    x = y = np.linspace(-0.02, 0.02, 21)
    psi = np.arctan2(y[:, None], x[None, :])
    q, u = np.cos(2 * psi), np.sin(2 * psi)
    chi = rod_angles(q, u)
    diff = np.angle(np.exp(2j * (chi - psi)))  # rods are headless: angles modulo π
    assert np.max(np.abs(diff)) < 1e-12
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    quiver = polarization_rods(ax, q, u, x, y, n_rods=7)
    assert quiver.U.size == 49  # 7 x 7 block means of the 21 x 21 grid
    plt.close(fig)


def test_run_report_from_a_real_run(tmp_path):
    """write_run_report on the summary of run_pipeline (small sky): every figure embedded."""
    out = tmp_path / "job"
    summary = run_pipeline(RunConfig(out=str(out), nside=64, lmax=128, fwhm=math.radians(1.5), size=math.radians(16),
                                     npix=16))
    path = write_run_report(summary, out)
    page = path.read_text(encoding="utf-8")
    assert path == out / "report.html"
    for name in summary["figures"]:
        assert base64.b64encode((out / name).read_bytes()).decode() in page, name
    assert f"{summary['points']['saddle']:,}" in page and "Stacks against theory" in page
    assert page.count("<figure") == len(summary["figures"])


def test_run_report_names_missing_figures(tmp_path):
    summary = {"config": {"field": "T", "mode": "scalar", "seed": 1}, "figures": ["gone.png"], "points": {},
               "stacks": {}, "theory": {}, "sky": {}, "band_limit": {}}
    page = write_run_report(summary, tmp_path).read_text(encoding="utf-8")
    assert "Not found in the folder: gone.png" in page
    with pytest.raises(InputError, match="does not exist"):
        write_run_report(summary, tmp_path / "nope")
