"""Figures of stacks (the only matplotlib importer). Axes in degrees, colour bars in µK.

Every function draws into a new figure, writes it atomically to ``path`` (PNG unless the
suffix says otherwise) and returns the figure path. The Agg backend is used, so no display
is needed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ._atomic import atomic_path

__all__ = ["plot_stack", "plot_stack_comparison", "plot_profiles", "plot_fb_power", "plot_correlation",
           "plot_alpha_posteriors"]

_LABELS = {"T": "T", "Q": "Q", "U": "U", "Qr": r"$Q_\mathrm{r}$", "Ur": r"$U_\mathrm{r}$", "E": "E", "B": "B"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _extent(x, y):
    dx, dy = x[1] - x[0], y[1] - y[0]
    return np.degrees([x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2])


def _save(fig, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".") or "png")
    _pyplot().close(fig)
    return path


def _panel(ax, fig, image, x, y, title, vmax=None):
    vmax = vmax if vmax is not None else float(np.nanmax(np.abs(image))) or 1.0
    im = ax.imshow(image, origin="lower", extent=_extent(x, y), cmap="RdBu_r", vmin=-vmax, vmax=vmax,
                   interpolation="nearest")
    ax.set_title(title)
    ax.set_xlabel("x [deg]")
    cb = fig.colorbar(im, ax=ax, shrink=0.9)
    cb.set_label("µK")
    return im


def plot_stack(stack, path, *, fields=None, title=None) -> Path:
    """Panels of a stack's fields (default all of them), diverging colour map centred on zero."""
    plt = _pyplot()
    fields = list(fields or stack.images)
    fig, axes = plt.subplots(1, len(fields), figsize=(3.9 * len(fields), 3.6), squeeze=False,
                             layout="constrained")
    for ax, name in zip(axes[0], fields):
        _panel(ax, fig, stack.images[name], stack.x, stack.y, _LABELS.get(name, name))
    axes[0][0].set_ylabel("y [deg]")
    kind = stack.meta.get("kind") or "points"
    fig.suptitle(title or f"{'oriented' if stack.meta.get('oriented') else 'un-oriented'} stack on "
                 f"{stack.n_points} {kind}")
    return _save(fig, path)


def plot_stack_comparison(stack, model, path, *, fields=("T", "Qr", "Ur")) -> Path:
    """Data, model and residual for each field (the paper's Figure 8); residual has its own scale."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(fields), 3, figsize=(11.5, 3.5 * len(fields)), squeeze=False,
                             layout="constrained")
    for row, name in zip(axes, fields):
        data, theory = stack.images[name], model[name]
        vmax = float(max(np.abs(data).max(), np.abs(theory).max())) or 1.0
        _panel(row[0], fig, data, stack.x, stack.y, f"{_LABELS.get(name, name)} stack", vmax)
        _panel(row[1], fig, theory, stack.x, stack.y, f"{_LABELS.get(name, name)} model", vmax)
        _panel(row[2], fig, data - theory, stack.x, stack.y, "residual")
        row[0].set_ylabel("y [deg]")
    return _save(fig, path)


def plot_profiles(r, curves: dict, path, *, ylabel="µK", title=None) -> Path:
    """Radial profiles (r in radians, plotted in degrees): ``curves`` maps label -> values or
    (values, errors); labels containing "theory" are drawn dashed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.8), layout="constrained")
    for label, values in curves.items():
        if isinstance(values, tuple):
            ax.errorbar(np.degrees(r), values[0], yerr=values[1], fmt="k.", ms=3, label=label)
        else:
            ax.plot(np.degrees(r), values, "--" if "theory" in label else "-", label=label)
    ax.axhline(0, color="0.7", lw=0.8)
    ax.set_xlabel("r [deg]")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend()
    return _save(fig, path)


def plot_fb_power(spectra: dict, path, *, axis="m") -> Path:
    """⟨|P_nm|²⟩ against m (or n) for several fields: ``spectra`` maps label -> (index, power)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.8), layout="constrained")
    for label, (index, power) in spectra.items():
        ax.semilogy(index, np.maximum(power, 1e-30), "o-", ms=4, label=label)
    ax.set_xlabel(axis)
    ax.set_ylabel(r"$\langle|P_{nm}|^2\rangle_%s$" % ("n" if axis == "m" else "m"))
    ax.legend()
    return _save(fig, path)


# -- ensembles -----------------------------------------------------------------------------------
def plot_correlation(correlation, path, *, labels=None, title=None) -> Path:
    """Correlation matrix of an ensemble's data vector (−1..1), with lines between the blocks
    of ``labels`` (a sequence of (name, slice) of the vector, e.g. one per profile)."""
    plt = _pyplot()
    corr = np.asarray(correlation, float)
    fig, ax = plt.subplots(figsize=(6.4, 5.6), layout="constrained")
    im = ax.imshow(corr, origin="upper", cmap="RdBu_r", vmin=-1, vmax=1, interpolation="nearest")
    if labels:
        ticks = []
        for name, sl in labels:
            if sl.start:
                ax.axhline(sl.start - 0.5, color="k", lw=0.4)
                ax.axvline(sl.start - 0.5, color="k", lw=0.4)
            ticks.append((0.5 * (sl.start + sl.stop - 1), name))
        ax.set_xticks([t for t, _ in ticks], [n for _, n in ticks], rotation=90, fontsize=6)
        ax.set_yticks([t for t, _ in ticks], [n for _, n in ticks], fontsize=6)
    fig.colorbar(im, ax=ax, shrink=0.85).set_label("correlation")
    if title:
        ax.set_title(title)


def plot_alpha_posteriors(posteriors: dict, path, *, true_alpha=None, gaussians: dict | None = None,
                          title=None) -> Path:
    """Posteriors of the birefringence angle (radians in, degrees on the axis), one panel.

    ``posteriors`` maps label -> :class:`~saddlestack.birefringence.AlphaPosterior`;
    ``gaussians`` maps label -> (mean, σ) in radians (e.g. the Fisher bounds, drawn dotted);
    ``true_alpha`` (radians) is marked by a vertical line. Densities are per degree.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2), layout="constrained")
    centres, widths = [], []
    for label, post in posteriors.items():
        if post is None:
            continue
        ax.plot(np.degrees(post.grid), post.density() * np.pi / 180, label=label)
        centres.append(post.mean)
        widths.append(post.std)
    for label, (mean, sigma) in (gaussians or {}).items():
        grid = np.linspace(mean - 5 * sigma, mean + 5 * sigma, 400)
        dens = np.exp(-0.5 * ((grid - mean) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi))
        ax.plot(np.degrees(grid), dens * np.pi / 180, ":", label=label)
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
    ax.set_title(title or "birefringence angle")
    ax.legend(fontsize=8)
    return _save(fig, path)
