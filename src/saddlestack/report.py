"""``report.html``: one self-contained page a person reads in a browser (no server, no network).

Figures are embedded as base64 PNG ``data:`` URIs, the style sheet is inline, and nothing is
fetched: the file can be mailed or opened from disk. The same layout serves
``saddlestack reproduce`` (the paper's figures and numbers) and ``saddlestack run`` (one sky,
:func:`write_run_report`).

A page is a title, an introduction and a list of :class:`Section`; a section holds
paragraphs, tables and :class:`Figure` entries (the package's image beside a sentence on what
the paper shows and one on what the package finds).
"""
from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass
from pathlib import Path

from ._atomic import atomic_path
from .errors import InputError

__all__ = ["Figure", "Table", "Section", "render_page", "write_page", "write_run_report", "sky_source", "analysis_text",
           "VERDICTS"]

#: Verdict classes of the numbers table: the CSS class of each verdict's first word.
VERDICTS = {"reproduced": "ok", "not reproduced": "bad", "the paper is wrong": "wrong", "not tested": "na"}

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; max-width: 1180px;
       margin: 1.5em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.8em; }
h3 { font-size: 1.05em; margin: 0.2em 0 0.4em; }
p.meta { color: #555; font-size: 0.92em; }
nav { font-size: 0.92em; } nav a { margin-right: 0.9em; }
figure { display: flex; gap: 1.2em; align-items: flex-start; margin: 1.2em 0; padding: 0.8em;
         border: 1px solid #e2e2e2; border-radius: 6px; background: #fcfcfc; }
figure img { max-width: 72%; height: auto; border: 1px solid #eee; background: white; }
figure figcaption { flex: 1; font-size: 0.93em; }
figure figcaption .paper { color: #444; } figure figcaption .ours { margin-top: 0.6em; }
figure.wide { flex-direction: column; } figure.wide img { max-width: 100%; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; width: 100%; }
th, td { border: 1px solid #d6d6d6; padding: 0.3em 0.5em; text-align: left; vertical-align: top; }
th { background: #f1f1f1; } td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.ok { background: #e7f6e7; } td.bad { background: #fdecea; } td.wrong { background: #fff4d6; }
td.na { background: #f1f1f1; }
caption { caption-side: top; text-align: left; font-weight: 600; padding-bottom: 0.3em; }
small.note { color: #666; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""


@dataclass(frozen=True)
class Figure:
    """One figure of the page: a PNG (embedded), what the paper shows, what we find."""

    title: str
    png: Path
    paper: str = ""
    ours: str = ""
    wide: bool = False  # image above the text instead of beside it (multi-panel grids)


@dataclass(frozen=True)
class Table:
    """A table: ``header`` (column names) and ``rows`` (sequences of cells). A cell is a
    string, a number, or a dict ``{"text": ..., "class": ..., "note": ...}`` (class ``num``
    right-aligns; a verdict class colours it; a note is set small below the text)."""

    header: tuple
    rows: list
    caption: str = ""


@dataclass(frozen=True)
class Section:
    heading: str
    paragraphs: tuple = ()
    tables: tuple = ()
    figures: tuple = ()
    anchor: str = ""


def _esc(text) -> str:
    return html.escape(str(text), quote=True)


def _embed(png: Path) -> str:
    png = Path(png)
    data = png.read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise InputError(f"{png}: not a PNG file (the report embeds PNG images only)")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def verdict_class(verdict: str) -> str:
    """CSS class of a verdict string (by its leading words, see :data:`VERDICTS`)."""
    low = verdict.lower()
    for key in sorted(VERDICTS, key=len, reverse=True):
        if low.startswith(key):
            return VERDICTS[key]
    return ""


def _cell(cell, tag="td") -> str:
    if isinstance(cell, dict):
        cls = cell.get("class", "")
        note = f'<br><small class="note">{_esc(cell["note"])}</small>' if cell.get("note") else ""
        return f'<{tag}{f" class={chr(34)}{cls}{chr(34)}" if cls else ""}>{_esc(cell["text"])}{note}</{tag}>'
    if isinstance(cell, (int, float)) and not isinstance(cell, bool):
        return f'<{tag} class="num">{_esc(fmt(cell))}</{tag}>'
    return f"<{tag}>{_esc(cell)}</{tag}>"


def fmt(value, digits: int = 4) -> str:
    """A number for a table: integers with thousands separators, floats to ``digits``
    significant figures, None/NaN as a dash."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        if value != 0 and abs(value) >= 10 ** digits:
            return f"{value:,.0f}"
        return f"{value:.{digits}g}"
    return str(value)


def _table(table: Table) -> str:
    out = ["<table>"]
    if table.caption:
        out.append(f"<caption>{_esc(table.caption)}</caption>")
    out.append("<tr>" + "".join(_cell(h, "th") for h in table.header) + "</tr>")
    for row in table.rows:
        out.append("<tr>" + "".join(_cell(c) for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _figure(fig: Figure) -> str:
    cls = ' class="wide"' if fig.wide else ""
    text = [f"<h3>{_esc(fig.title)}</h3>"]
    if fig.paper:
        text.append(f'<div class="paper"><b>The paper:</b> {_esc(fig.paper)}</div>')
    if fig.ours:
        text.append(f'<div class="ours"><b>Here:</b> {_esc(fig.ours)}</div>')
    return (f"<figure{cls}><img alt=\"{_esc(fig.title)}\" src=\"{_embed(fig.png)}\">"
            f"<figcaption>{''.join(text)}</figcaption></figure>")


def render_page(title: str, sections, *, intro=(), meta: str = "") -> str:
    """The whole HTML document as a string (every image embedded)."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{_esc(title)}</h1>"]
    if meta:
        parts.append(f'<p class="meta">{_esc(meta)}</p>')
    for para in intro:
        parts.append(f"<p>{_esc(para)}</p>")
    anchors = [(s.anchor or f"s{i}", s.heading) for i, s in enumerate(sections)]
    parts.append("<nav>" + "".join(f'<a href="#{a}">{_esc(h)}</a>' for a, h in anchors) + "</nav>")
    for (anchor, _), sec in zip(anchors, sections):
        parts.append(f'<h2 id="{anchor}">{_esc(sec.heading)}</h2>')
        parts += [f"<p>{_esc(p)}</p>" for p in sec.paragraphs]
        parts += [_table(t) for t in sec.tables]
        parts += [_figure(f) for f in sec.figures]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_page(path, title: str, sections, *, intro=(), meta: str = "") -> Path:
    """Write :func:`render_page` atomically to ``path``; return the path."""
    path = Path(path)
    text = render_page(title, sections, intro=intro, meta=meta)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


# -- saddlestack run -------------------------------------------------------------------------------
#: What the paper shows for each figure file of ``saddlestack run`` (by file-name prefix).
RUN_FIGURES = {
    "stack-saddle-model": ("Stack, model and residual on saddles",
                           "Figure 8: T, Qr and Ur stacks on temperature saddles of a simulated scalar map, the "
                           "flat-sky model (eq. TEBk) and residuals on their own, fainter scale."),
    "stack-max-model": ("Stack, model and residual on hot spots",
                        "Appendix A shows the stacks only; the package adds the Marcos-Caballero model."),
    "stack-min-model": ("Stack, model and residual on cold spots",
                        "Appendix A shows the stacks only; the package adds the Marcos-Caballero model."),
    "stack-saddle": ("Oriented stack on saddles",
                     "Figure 2 (one column): oriented T, Q, U, Qr, Ur stacks on temperature saddles; T is a pure "
                     "quadrupole, Qr and Ur quadrupolar."),
    "stack-max": ("Un-oriented stack on hot spots",
                  "Appendix A / Figure 1: un-oriented stacks on maxima above ν = 0, the WMAP/Planck bullseye: "
                  "a hot centre ringed by radial then tangential polarisation."),
    "stack-min": ("Un-oriented stack on cold spots", "Appendix A: the same on minima below ν = 0, signs reversed."),
    "profile-saddle-Q-m0": ("Q m = 0 profile on saddles",
                            "Figure 5: the azimuthal average of Q on saddles (black) against theory (dashed)."),
    "fb-power-saddle": ("Fourier–Bessel power on saddles",
                        "Figure 3: T and Qr + iUr have only m = ±2; Q + iU has m = 0 and 4."),
}


def _run_caption(name: str):
    stem = Path(name).stem
    for prefix in sorted(RUN_FIGURES, key=len, reverse=True):
        if stem == prefix or stem.startswith(prefix + "-") or stem.startswith(prefix):
            return RUN_FIGURES[prefix]
    return stem, ""


def _fit_row(kind, model, name, r, covariance):
    if r.get("amplitude") is None:
        amp = {"text": f"not fitted: {r.get('not_fitted', '')}"}
    else:
        amp = {"text": f"{r['amplitude']:.3f} ± {r['amplitude_error']:.3f}", "class": "num"}
    chi = r.get("chi2_per_dof")
    spread = r.get("chi2_per_dof_scatter")
    chi_text = "–" if chi is None else fmt(chi, 3) + (f" ± {fmt(spread, 2)}" if spread is not None else "")
    return [kind, model, name, covariance, amp, {"text": chi_text, "class": "num"}]


def _theory_rows(theory: dict) -> list:
    """One row per compared quantity: the radial profiles of the azimuthal modes (simulated
    covariance when the run made one, and the jackknife) first, then the images with the
    diagonal covariance; stacks that are not compared (neighbour-method spots) say why."""
    rows = []
    for kind, res in theory.items():
        if "not_compared" in res:
            rows.append([kind, "", "", "", {"text": f"not compared: {res['not_compared']}"}, {"text": "–"}])
            continue
        images = res.get("images_diagonal", {})
        model = images.get("model", res.get("model", ""))
        for key in ("profiles", "profiles_jackknife"):
            prof = res.get(key, {})
            how = (f"{prof['n_sims']} simulations" if "n_sims" in prof
                   else f"jackknife ({prof.get('n_regions', '?')} regions)")
            for name, r in prof.get("profiles", {}).items():
                if isinstance(r, dict) and "amplitude" in r:
                    rows.append(_fit_row(kind, model, name, r, how))
        for name, r in images.items():
            if isinstance(r, dict) and "amplitude" in r:
                rows.append(_fit_row(kind, model, name, r, "diagonal σ²/hits"))
    return rows


def sky_source(config: dict) -> str:
    """Where the run's sky came from, in words: a map file or a sky file (and the mask given with
    it), or a seed."""
    mask = f", mask {config['mask']}" if isinstance(config.get("mask"), str) else ""
    if config.get("map"):
        return f"map file {config['map']}{mask}"
    if config.get("sky"):
        return f"sky file {config['sky']}{mask}"
    return f"simulated {config.get('mode', 'scalar')} sky, seed {config.get('seed')}"


def analysis_text(a: dict) -> str:
    """The analysis record of ``sims.analyse`` as the run summary keeps it, in one line (the
    report's row and the run's printed summary)."""
    fields = f"{a['fields']}; " if a.get("fields") else ""
    residual = a.get("residual", {})
    resid = ", ".join(f"{k} {v:.1e}" for k, v in residual.items())
    # one count per transform: T's (spin 0), then Q and U's (spin 2)
    its = a.get("iterations")
    labels = (["T"] if "T" in residual else []) + (["Q, U"] if "Q" in residual else [])
    if isinstance(its, list) and len(its) == len(labels):
        its = ", ".join(f"{n} ({name})" for n, name in zip(its, labels))
    return (f"{fields}{a.get('method', '')}, tolerance {fmt(a.get('epsilon'))}, {its} "
            f"iterations; residual |map − synthesis|/|map| {resid}")


def write_run_report(summary: dict, out_dir) -> Path:
    """Write ``out_dir/report.html`` for one ``saddlestack run`` from the summary dict that
    :func:`saddlestack.pipeline.run_pipeline` returns (config, band_limit, sky, points,
    stacks, theory, figures — PNG names in ``out_dir`` — and timings_s); return its path.

    Figures listed in the summary but missing from ``out_dir`` are named in the page
    instead of embedded, so a partial run still gets a report.
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError(f"{out_dir}: the run's output folder does not exist")
    config = summary.get("config", {})
    sky = summary.get("sky", {})
    band = summary.get("band_limit", {})
    pts = summary.get("points", {})
    field_name = config.get("field", "T")
    source = sky_source(config)
    rms = sky.get("rms_uK", {})
    sky_rows = [["sky", source], ["Nside", fmt(sky.get("nside"))],
                ["beam FWHM", f"{fmt(sky.get('fwhm_arcmin'), 3)} arcmin"],
                ["band limit", f"ℓ ≤ {band.get('lmax')} ({band.get('why', '')})"],
                ["usable fraction", fmt(sky.get("usable_fraction"), 3)],
                ["rms T, Q, U", ", ".join(f"{k} {fmt(v, 3)} µK" for k, v in rms.items())]]
    analysis = summary.get("provenance", {}).get("analysis")
    if analysis:  # the maps came without a_lm
        sky_rows.append(["a_ℓm from the maps", analysis_text(analysis)])
    nb = pts.get("neighbour", {})
    point_rows = [[f"{field_name} critical points ({pts.get('method', '')})", fmt(pts.get("saddle")),
                   fmt(pts.get("max")), fmt(pts.get("min")), fmt(pts.get("euler"))],
                  ["neighbour method (hot/cold spots)", "–", fmt(nb.get("max")), fmt(nb.get("min")), "–"]]
    stack_rows = [[kind, fmt(st.get("n_points")),
                   ", ".join(f"{f} {fmt(v, 3)}" for f, v in st.get("peak_abs_uK", {}).items())]
                  for kind, st in summary.get("stacks", {}).items()]
    sections = [Section("The sky and its points", anchor="sky", tables=(
        Table(("setting", "value"), sky_rows, "Sky"),
        Table(("catalogue", "saddles", "maxima", "minima", "Euler (2 if complete)"), point_rows, "Points"),
        Table(("stack", "points", "peak |value| [µK]"), stack_rows, "Stacks")))]
    theory_rows = _theory_rows(summary.get("theory", {}))
    if theory_rows:
        sims = summary.get("provenance", {}).get("covariance_sims")
        how = (f"a covariance over {sims['n_sims']} simulated skies of the same settings (and, below them, "
               "a jackknife over sky regions)" if sims else "a jackknife covariance over sky regions")
        sections.append(Section("Stacks against theory", anchor="theory", paragraphs=(
            "Amplitude A of each stack against its model (stack = A × model) and χ²/dof. The radial "
            f"profiles of the azimuthal modes that carry the signal use {how} (Hartlap-corrected), which "
            "knows that neighbouring bins are correlated: their χ²/dof should be 1 within the stated scatter. "
            "The whole images use the paper's diagonal covariance σ²/hits, which treats the beam-correlated bins as independent: those χ²/dof are indicative.",),
            tables=(Table(("points", "model", "quantity", "covariance", "amplitude", "χ²/dof"), theory_rows),)))
    figures, missing = [], []
    for name in summary.get("figures", []):
        png = out_dir / name
        if not png.is_file():
            missing.append(name)
            continue
        title, paper = _run_caption(name)
        figures.append(Figure(title=title, png=png, paper=paper, ours=f"File {name}.",
                              wide="model" in name or name.startswith("stack-")))
    para = (f"Not found in the folder: {', '.join(missing)}.",) if missing else ()
    sections.append(Section("Figures", anchor="figures", figures=tuple(figures), paragraphs=para))
    timings = summary.get("timings_s", {})
    if timings:
        sections.append(Section("Timings", anchor="timings", tables=(
            Table(("step", "wall time [s]"), [[k, {"text": f"{v:.1f}", "class": "num"}] for k, v in timings.items()]),)))
    meta = f"saddlestack run · {source} · Nside {sky.get('nside')} · {field_name} points"
    return write_page(out_dir / "report.html", "saddlestack run", sections, meta=meta, intro=(
        "One sky: its critical points, the stacks around them, and the theory over them. Figures follow the "
        "layout of the paper (Jow, Contreras, Scott & Bunn, 'Taller in the saddle'); `saddlestack reproduce` "
        "makes all of its figures and numbers.",))
