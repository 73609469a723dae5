"""Figures of stacks (the only matplotlib importer). Axes in degrees, colour bars in µK.

One function per figure. Each takes ``ax=None`` (an Axes, or for a multi-panel figure an
array of Axes of the figure's shape) and returns the Axes it drew into; with ``ax=None`` it
makes a new figure. Functions that also take a ``path`` (kept for the callers in
:mod:`saddlestack.pipeline` and :mod:`saddlestack.cli`) write the figure atomically to it
(PNG unless the suffix says otherwise), close it and return the path instead.
:func:`save_figure` writes the figure of any returned Axes. The Agg backend is used, so no
display is needed.

House rules: diverging colour maps centred on zero; one colour scale per row for the
polarisation panels (Q, U, Qr, Ur) and one for the scalar field (T or E), so that panels in a
row can be compared by eye; data and model share a scale, residuals have their own;
polarisation rods (headless vectors, length ∝ P, angle ½ atan2(U, Q) from x towards y) over
the scalar panel as in the WMAP and Planck bullseye plots; theory dashed over data; titles
say what was stacked and how many points.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ._atomic import atomic_path

__all__ = ["plot_stack", "plot_stack_grid", "plot_stack_comparison", "plot_profiles", "plot_q0_profiles",
           "plot_fb_power", "plot_fb_spectra", "plot_m4_rotation", "plot_correlation", "plot_alpha_posteriors",
           "plot_alpha_panels",
           "polarization_rods", "rod_angles", "save_figure"]

_LABELS = {"T": "T", "Q": "Q", "U": "U", "Qr": r"$Q_\mathrm{r}$", "Ur": r"$U_\mathrm{r}$", "E": "E", "B": "B"}
POL_FIELDS = ("Q", "U", "Qr", "Ur")
CMAP = "RdBu_r"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _extent(x, y):
    dx, dy = x[1] - x[0], y[1] - y[0]
    return np.degrees([x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2])


def _figure_of(ax):
    first = np.ravel(np.asarray(ax, dtype=object))[0]
    return first.figure


def save_figure(ax, path, *, dpi: int = 110) -> Path:
    """Write the figure holding ``ax`` (an Axes or an array of them) atomically to ``path``
    and close it; return the path."""
    fig = _figure_of(ax)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    _pyplot().close(fig)
    return path


def _axes(ax, shape=None, figsize=(5.5, 3.8)):
    """``ax`` as given, or a new figure's Axes (an array of ``shape`` when given), laid out
    by matplotlib's constrained layout (the image-panel figures place theirs: :func:`_placed_axes`)."""
    if ax is not None:
        return ax if shape is None else np.asarray(ax, dtype=object).reshape(shape)
    plt = _pyplot()
    if shape is None:
        _, ax = plt.subplots(figsize=figsize, layout="constrained")
        return ax
    _, axes = plt.subplots(*shape, figsize=figsize, squeeze=False, layout="constrained")
    return axes


def _finish(ax, path):
    return save_figure(ax, path) if path is not None else ax


def _vmax(*images) -> float:
    vals = [float(np.nanmax(np.abs(im))) for im in images if im is not None and np.size(im)]
    v = max(vals) if vals else 0.0
    return v if v > 0 and np.isfinite(v) else 1.0


def rod_angles(q, u) -> np.ndarray:
    """Polarisation angle χ = ½ atan2(U, Q) (radians, from the patch x axis towards y), so
    that Q + iU = P e^{2iχ}: a radial pattern (Q_r > 0) has χ equal to the azimuth ψ."""
    return 0.5 * np.arctan2(u, q)


def polarization_rods(ax, q, u, x, y, *, n_rods: int = 15, color="k", scale=None):
    """Draw headless rods of length ∝ P = |Q + iU| at angle :func:`rod_angles` over ``ax``.

    ``q``, ``u`` are ``[iy, ix]`` images on bin centres ``x``, ``y`` (radians); about
    ``n_rods`` rods per side are drawn (bin averages over blocks of bins), the longest as long
    as the spacing between rods. Returns the quiver artist.
    """
    q, u = np.asarray(q, float), np.asarray(u, float)
    step = max(1, int(round(len(x) / n_rods)))
    ny, nx = (q.shape[0] // step) * step, (q.shape[1] // step) * step
    if ny == 0 or nx == 0:
        return None

    def blocks(a):
        return a[:ny, :nx].reshape(ny // step, step, nx // step, step).mean(axis=(1, 3))

    qb, ub = blocks(q), blocks(u)
    xb = np.degrees(np.asarray(x)[:nx].reshape(-1, step).mean(axis=1))
    yb = np.degrees(np.asarray(y)[:ny].reshape(-1, step).mean(axis=1))
    p = np.hypot(qb, ub)
    chi = rod_angles(qb, ub)
    spacing = abs(xb[1] - xb[0]) if xb.size > 1 else 1.0
    pmax = scale if scale is not None else (float(p.max()) or 1.0)
    length = 0.9 * spacing * p / pmax
    xx, yy = np.meshgrid(xb, yb)
    return ax.quiver(xx, yy, length * np.cos(chi), length * np.sin(chi), angles="xy", scale_units="xy",
                     scale=1.0, headwidth=0, headlength=0, headaxislength=0, pivot="middle", color=color,
                     width=0.006)


def _panel(ax, image, x, y, title, vmax=None, *, colorbar=True, unit="µK", xlabel=True, ylabel=False):
    """One image panel. ``xlabel``/``ylabel`` False: the axis has no label and no ticks (the
    outer panels of a grid, which share its axes, carry them; ticks and their text are most of a
    figure's drawing cost: 10-15% off a five-panel stack figure)."""
    vmax = vmax if vmax is not None else _vmax(image)
    im = ax.imshow(image, origin="lower", extent=_extent(x, y), cmap=CMAP, vmin=-vmax, vmax=vmax,
                   interpolation="nearest")
    ax.set_title(title, fontsize=10, y=1.0)
    if xlabel:
        ax.set_xlabel("x [deg]")
    else:
        ax.set_xticks([])
    if ylabel:
        ax.set_ylabel("y [deg]")
    else:
        ax.set_yticks([])
    if colorbar:
        cb = ax.figure.colorbar(im, ax=ax, shrink=0.85)
        cb.set_label(unit)
    return im


def _off_centre(image, name, x, y, bins=2.0):
    """``image`` with the bins within ``bins`` bin widths of the centre blanked for Qr, Ur
    (undefined at r = 0, their centre bins are noise), for choosing a colour scale."""
    if name not in ("Qr", "Ur") or x is None:
        return image
    r = np.hypot(np.asarray(x)[None, :], np.asarray(y)[:, None])
    return np.where(r > bins * abs(x[1] - x[0]), image, 0.0)


def _row_scales(images: dict, x=None, y=None) -> dict:
    """One colour scale for the polarisation fields of a row, one for each other field."""
    pol = [_off_centre(im, name, x, y) for name, im in images.items() if name in POL_FIELDS]
    vpol = _vmax(*pol) if pol else None
    return {name: (vpol if name in POL_FIELDS else _vmax(im)) for name, im in images.items()}


def _bars_after(fields) -> list:
    """Where a row of :func:`_row_scales` panels needs a colour bar: after each field with its
    own scale, and after the last of each run of polarisation fields (they share one)."""
    pol = [f in POL_FIELDS for f in fields]
    return [not p or j == len(fields) - 1 or not pol[j + 1] for j, p in enumerate(pol)]


def _stack_row(axes, st, fields, *, row_label=None, rods=True, xlabel=True, bars=None):
    """One row of stack panels; ``bars`` (column -> colour-bar Axes, :func:`_placed_axes`) in
    place of a bar on every panel."""
    images = {f: st.images[f] for f in fields}
    scales = _row_scales(images, st.x, st.y)
    for j, (a, name) in enumerate(zip(axes, fields)):
        im = _panel(a, images[name], st.x, st.y, _LABELS.get(name, name), scales[name], xlabel=xlabel,
                    ylabel=j == 0, colorbar=bars is None)
        if bars is not None and j in bars:
            a.figure.colorbar(im, cax=bars[j]).set_label("µK")
        if rods and name not in POL_FIELDS and "Q" in st.images and "U" in st.images:
            polarization_rods(a, st.images["Q"], st.images["U"], st.x, st.y)
    if row_label:
        axes[0].set_ylabel(f"{row_label}\ny [deg]")


def _describe(st) -> str:
    kind = {"saddle": "saddles", "max": "maxima", "min": "minima"}.get(st.meta.get("kind"), "points")
    field = st.meta.get("catalogue_field") or "T"
    how = "oriented" if st.meta.get("orientation", "hessian" if st.meta.get("oriented") else "none") == "hessian" \
        else "un-oriented"
    return f"{how} stack on {st.n_points:,} {field} {kind}"


def plot_stack(stack, path=None, *, fields=None, title=None, ax=None, rods: bool = True):
    """Panels of one stack's fields (default all), µK, rods over the scalar panel.

    Returns ``path`` when given (the figure is written and closed), else the Axes (1-D array).
    """
    fields = list(fields or stack.images)
    if ax is None:  # one bar for the polarisation panels, which share a scale (STACK_LAYOUT)
        axes, placed = _placed_axes(1, _bars_after(fields), STACK_LAYOUT)
        bars = {j: b for (_, j), b in placed.items()}
    else:
        axes, bars = _axes(ax, (1, len(fields))), None
    _stack_row(axes[0], stack, fields, rods=rods, bars=bars)
    _figure_of(axes).suptitle(title or _describe(stack))
    return _finish(axes, path)


def plot_stack_grid(stacks: dict, path=None, *, fields=("T", "Q", "U", "Qr", "Ur"), title=None, ax=None,
                    rods: bool = True):
    """Rows of stacks (``stacks`` maps a row label to a Stack), columns of ``fields``: paper
    Figures 2, 6, 7 and Appendix A. Each row has its own colour scales (T or E; polarisation).

    A row label may be a string or (label, fields) to give that row other fields (e.g. E in
    place of T). Returns ``path`` when given, else the (rows, columns) array of Axes.
    """
    rows = list(stacks.items())
    ncol = len(fields)
    axes = _axes(ax, (len(rows), ncol), figsize=(3.3 * ncol, 2.95 * len(rows) + 0.5))
    for i, (label, st) in enumerate(rows):
        row_fields = [f for f in fields if f in st.images]
        _stack_row(axes[i][:len(row_fields)], st, row_fields, row_label=f"{label}\n{st.n_points:,} pts",
                   rods=rods, xlabel=i == len(rows) - 1)
        for a in axes[i][len(row_fields):]:
            a.set_axis_off()
    if title:
        _figure_of(axes).suptitle(title)
    return _finish(axes, path)


#: Placed layouts (:func:`_placed_axes`), inches: left margin, image side, gap between panels,
#: bar pad, bar width, room for a bar's tick labels and unit, gap after that room, right margin
#: beyond the last bar's room; top, row gap, bottom. ``STACK_LAYOUT`` for :func:`plot_stack`,
#: ``COMPARISON_LAYOUT`` for :func:`plot_stack_comparison`.
STACK_LAYOUT = dict(left=0.62, side=2.16, gap=0.3, pad=0.08, bar=0.11, bar_room=0.74, gap_after_bar=0.32,
                    right=0.06, top=0.72, row_gap=0.42, bottom=0.52)
COMPARISON_LAYOUT = dict(STACK_LAYOUT, side=1.8)


def _placed_axes(nrows: int, bar_after, layout: dict):
    """A new figure's (nrows, ncols) image Axes and its colour-bar Axes, placed directly (no
    layout engine): ``bar_after[j]`` True puts a bar right of column j. Returns the Axes array
    and a dict (row, column) -> bar Axes."""
    plt = _pyplot()
    L = layout
    xs, xbar, x = [], {}, L["left"]
    for j, bar in enumerate(bar_after):
        xs.append(x)
        x += L["side"]
        if bar:
            xbar[j] = x + L["pad"]
            x += L["pad"] + L["bar"] + L["bar_room"] + (L["gap_after_bar"] if j < len(bar_after) - 1 else 0.0)
        elif j < len(bar_after) - 1:
            x += L["gap"]
    width = x + L["right"]
    height = L["top"] + nrows * L["side"] + (nrows - 1) * L["row_gap"] + L["bottom"]
    fig = plt.figure(figsize=(width, height))
    axes = np.empty((nrows, len(xs)), dtype=object)
    bars = {}
    for i in range(nrows):
        y = (height - L["top"] - (i + 1) * L["side"] - i * L["row_gap"]) / height
        for j, x in enumerate(xs):
            axes[i, j] = fig.add_axes([x / width, y, L["side"] / width, L["side"] / height])
            if j in xbar:
                bars[i, j] = fig.add_axes([xbar[j] / width, y, L["bar"] / width, L["side"] / height])
    return axes, bars


def plot_stack_comparison(stack, model, path=None, *, fields=("T", "Qr", "Ur"), title=None, ax=None):
    """Data, model and residual for each field (the paper's Figure 8). Data and model share a
    colour scale and one colour bar; the residual has its own (it is much fainter). Returns
    ``path`` or the Axes (``ax``, given: an array (fields, 3), each panel then gets its own bar).

    Ticks only on the outer panels (:func:`_panel`) and the stack's bar shared with the model:
    the figure draws in ~0.6 of the time of nine panels with nine bars and all their ticks
    (0.47-0.54 s against 0.62-1.05 s, the default run's saddle stack, one process).
    """
    fields = list(fields)
    bars = None
    if ax is None:
        axes, bars = _placed_axes(len(fields), [False, True, True], COMPARISON_LAYOUT)
    else:
        axes = _axes(ax, (len(fields), 3))
    for k, (row, name) in enumerate(zip(axes, fields)):
        data, theory = stack.images[name], model[name]
        vmax = _vmax(_off_centre(data, name, stack.x, stack.y), _off_centre(theory, name, stack.x, stack.y))
        label = _LABELS.get(name, name)
        bottom = k == len(fields) - 1
        own = bars is None
        _panel(row[0], data, stack.x, stack.y, f"{label} stack", vmax, ylabel=True, xlabel=bottom, colorbar=own)
        im = _panel(row[1], theory, stack.x, stack.y, f"{label} model", vmax, xlabel=bottom, colorbar=own)
        res = _panel(row[2], data - theory, stack.x, stack.y, f"{label} residual (own scale)", xlabel=bottom,
                     colorbar=own)
        if own:
            continue
        for image, cax in zip((im, res), (bars[k, 1], bars[k, 2])):
            axes[k, 0].figure.colorbar(image, cax=cax).set_label("µK")
    _figure_of(axes).suptitle(title or f"{_describe(stack)}: stack, model, residual")
    return _finish(axes, path)


def plot_profiles(r, curves: dict, path=None, *, ylabel="µK", title=None, ax=None):
    """Radial profiles (r in radians, plotted in degrees): ``curves`` maps label -> values or
    (values, errors); labels containing "theory" are drawn dashed, the others solid black
    first. Returns ``path`` when given, else the Axes."""
    ax = _axes(ax)
    rd = np.degrees(r)
    for label, values in curves.items():
        if isinstance(values, tuple):
            ax.errorbar(rd, values[0], yerr=values[1], fmt="k.-", ms=3, lw=1, label=label)
        elif "theory" in label:
            ax.plot(rd, values, "--", color="tab:blue", lw=1.6, label=label)
        else:
            ax.plot(rd, values, "k.-", ms=3, lw=1, label=label)
    ax.axhline(0, color="0.7", lw=0.8)
    ax.set_xlabel("r [deg]")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return _finish(ax, path)


def plot_q0_profiles(profiles: dict, path=None, *, ax=None, title=None):
    """Paper Figure 5: Q m = 0 profiles against theory, one panel per entry of ``profiles``
    (label -> dict with ``r`` (radians), ``stack``, ``theory`` (µK) and ``n_points``)."""
    axes = _axes(ax, (1, len(profiles)), figsize=(4.3 * len(profiles), 3.5))
    for a, (label, p) in zip(axes[0], profiles.items()):
        plot_profiles(p["r"], {"stack": p["stack"], "theory (dashed)": p["theory"]}, ax=a,
                      ylabel=r"$Q_{m=0}$ [µK]", title=f"{label}: {p['n_points']:,} saddles")
    if title:
        _figure_of(axes).suptitle(title)
    return _finish(axes, path)


def plot_fb_power(spectra: dict, path=None, *, axis="m", title=None, n_points=None, ax=None):
    """⟨|P_nm|²⟩ against m (or n) for several fields: ``spectra`` maps label -> (index, power)
    in µK² rad². Returns ``path`` when given, else the Axes."""
    ax = _axes(ax)
    for label, (index, power) in spectra.items():
        ax.semilogy(index, np.maximum(power, 1e-30), "o-", ms=4, label=label)
    ax.set_xlabel(axis)
    ax.set_ylabel(r"$\langle|P_{nm}|^2\rangle_%s$ [µK$^2$ rad$^2$]" % ("n" if axis == "m" else "m"))
    if axis == "m":
        index = np.concatenate([np.asarray(i) for i, _ in spectra.values()]) if spectra else np.arange(1)
        ax.set_xticks(np.arange(int(index.min()), int(index.max()) + 1, 2 if index.max() - index.min() > 10 else 1))
    lo, hi = ax.get_ylim()
    if hi > 1e4 * lo:
        # over more than four decades the minor ticks are too dense to read (and their ~70 Ticks
        # took 40% of the figure's time: 0.41-0.53 s against 0.78-0.87 s, the default run's)
        from matplotlib.ticker import NullLocator

        ax.yaxis.set_minor_locator(NullLocator())
    how_many = f" on {n_points:,} saddles" if n_points is not None else ""
    ax.set_title(title or f"Fourier–Bessel power by {axis} of the stacks{how_many}", fontsize=10)
    ax.legend(fontsize=8)
    return _finish(ax, path)


def plot_fb_spectra(coefficients: dict, path=None, *, n_points=None, ax=None, title=None):
    """Paper Figure 3: ⟨|P_nm|²⟩_n against m and ⟨|P_nm|²⟩_m against n, one curve per entry of
    ``coefficients`` (label -> :class:`~saddlestack.fourier_bessel.FBCoefficients`)."""
    axes = _axes(ax, (1, 2), figsize=(10.5, 3.8))
    by_m = {k: (c.m, c.power_by_m()) for k, c in coefficients.items()}
    by_n = {k: (c.n, c.power_by_n()) for k, c in coefficients.items()}
    how_many = f", {n_points:,} saddles" if n_points is not None else ""
    plot_fb_power(by_m, axis="m", ax=axes[0][0], title=r"$\langle|P_{nm}|^2\rangle_n$ by m" + how_many)
    plot_fb_power(by_n, axis="n", ax=axes[0][1], title=r"$\langle|P_{nm}|^2\rangle_m$ by n" + how_many)
    if title:
        _figure_of(axes).suptitle(title)
    return _finish(axes, path)


def plot_m4_rotation(q_m4, u, u_rotated, x, y, path=None, *, angle_deg=22.5, n_points=None, ax=None,
                     title=None):
    """Paper Figure 4: the m ≠ 0 part of Q, the full U, U rotated by ``angle_deg`` and
    Q_{m=4} − U_rotated, on one colour scale (µK)."""
    axes = _axes(ax, (1, 4), figsize=(14.0, 3.5))
    vmax = _vmax(q_m4, u, u_rotated)
    _panel(axes[0][0], q_m4, x, y, r"$Q$, $m=0$ removed", vmax, ylabel=True)
    _panel(axes[0][1], u, x, y, r"$U$", vmax)
    turn = f"{abs(angle_deg):g}° {'clockwise' if angle_deg < 0 else 'anticlockwise'}"
    _panel(axes[0][2], u_rotated, x, y, f"U turned {turn}", vmax)
    _panel(axes[0][3], q_m4 - u_rotated, x, y, "difference (same scale)", vmax)
    how_many = f" ({n_points:,} saddles)" if n_points is not None else ""
    _figure_of(axes).suptitle(title or f"Q without its monopole against U turned {turn}{how_many}")
    return _finish(axes, path)


# -- ensembles -----------------------------------------------------------------------------------
def plot_correlation(correlation, path=None, *, labels=None, title=None, ax=None):
    """Correlation matrix of an ensemble's data vector (−1..1), with lines between the blocks
    of ``labels`` (a sequence of (name, slice) of the vector, e.g. one per profile).
    Returns ``path`` when given, else the Axes."""
    corr = np.asarray(correlation, float)
    ax = _axes(ax, figsize=(6.4, 5.6))
    im = ax.imshow(corr, origin="upper", cmap=CMAP, vmin=-1, vmax=1, interpolation="nearest")
    if labels:
        ticks = []
        for name, sl in labels:
            if sl.start:
                ax.axhline(sl.start - 0.5, color="k", lw=0.4)
                ax.axvline(sl.start - 0.5, color="k", lw=0.4)
            ticks.append((0.5 * (sl.start + sl.stop - 1), name))
        ax.set_xticks([t for t, _ in ticks], [n for _, n in ticks], rotation=90, fontsize=6)
        ax.set_yticks([t for t, _ in ticks], [n for _, n in ticks], fontsize=6)
    ax.figure.colorbar(im, ax=ax, shrink=0.85).set_label("correlation")
    ax.set_title(title or f"correlation of the data vector ({corr.shape[0]} entries)")
    return _finish(ax, path)


def plot_alpha_posteriors(posteriors: dict, path=None, *, true_alpha=None, gaussians: dict | None = None,
                          title=None, ax=None):
    """Posteriors of the birefringence angle (radians in, degrees on the axis), one panel.

    ``posteriors`` maps label -> :class:`~saddlestack.birefringence.AlphaPosterior`;
    ``gaussians`` maps label -> (mean, σ) in radians (e.g. the Fisher bounds, drawn dashed);
    ``true_alpha`` (radians) is marked by a vertical line. Densities are per degree.
    Returns ``path`` when given, else the Axes.
    """
    ax = _axes(ax, figsize=(6.5, 4.2))
    centres, widths = [], []
    for label, post in posteriors.items():
        if post is None:
            continue
        ax.plot(np.degrees(post.grid), post.density() * np.pi / 180,
                label=f"{label} ({post.n_points:,} pts)")
        centres.append(post.mean)
        widths.append(post.std)
    for label, (mean, sigma) in (gaussians or {}).items():
        grid = np.linspace(mean - 5 * sigma, mean + 5 * sigma, 400)
        dens = np.exp(-0.5 * ((grid - mean) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
        ax.plot(np.degrees(grid), dens * np.pi / 180, "--", label=label)
        centres.append(mean)
        widths.append(sigma)
    if true_alpha is not None:
        ax.axvline(np.degrees(true_alpha), color="k", lw=1.2, label=f"true α = {np.degrees(true_alpha):.3g}°")
        centres.append(true_alpha)
    if widths:
        span = 5 * max(widths)
        ax.set_xlim(np.degrees(min(centres) - span), np.degrees(max(centres) + span))
    ax.set_xlabel("α [deg]")
    ax.set_ylabel("posterior density [1/deg]")
    ax.set_title(title or "birefringence angle", fontsize=10)
    ax.legend(fontsize=7)
    return _finish(ax, path)


def plot_alpha_panels(panels: dict, path=None, *, ax=None, title=None):
    """Posteriors of α at several true angles, one panel each (the paper's §5 example):
    ``panels`` maps a panel title -> (posteriors, true α, σ of the TB Fisher bound), radians."""
    axes = _axes(ax, (1, len(panels)), figsize=(6.2 * len(panels), 4.2))
    for a, (label, (posteriors, alpha, sigma)) in zip(axes[0], panels.items()):
        plot_alpha_posteriors(posteriors, true_alpha=alpha, gaussians={"Fisher TB bound": (alpha, sigma)},
                              title=label, ax=a)
    if title:
        _figure_of(axes).suptitle(title)
    return _finish(axes, path)
