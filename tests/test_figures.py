"""FigureJobs: figures drawn in worker processes are the files drawn in this one, in order,
and a figure that fails raises in the caller."""
import numpy as np
import pytest

from saddlestack import plots
from saddlestack._figures import FigureJobs


@pytest.mark.parametrize("workers", [1, 2])
def test_jobs_write_the_figures_in_submission_order(tmp_path, workers):
    r = np.linspace(0, 0.03, 10)
    jobs = FigureJobs(workers)
    try:
        for k in range(3):
            jobs.submit("plot_profiles", r, {"stack": np.sin(r * (k + 1))}, tmp_path / f"p{k}.png", title=f"p{k}")
        names = jobs.names()
    finally:
        jobs.close()
    assert names == ["p0.png", "p1.png", "p2.png"]
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_failing_figure_raises_in_the_caller(tmp_path):
    jobs = FigureJobs(2)
    try:
        jobs.submit("plot_profiles", np.zeros(3), {"stack": np.zeros(4)}, tmp_path / "bad.png")  # length mismatch
        with pytest.raises(ValueError):
            jobs.names()
    finally:
        jobs.close()


def test_figures_whose_workers_died_are_drawn_here(tmp_path, caplog):
    """A worker killed mid-run (or a script that starts a run at import time, which breaks
    the spawned workers) must not fail the run: the figure is drawn in this process, with a
    warning that says why, and later figures too."""
    import os
    import signal

    r = np.linspace(0, 0.03, 10)
    jobs = FigureJobs(2)
    try:
        jobs.submit("plot_profiles", r, {"stack": np.sin(r)}, tmp_path / "a.png")
        jobs.names()  # the workers are up
        for pid in list(jobs.pool._processes):
            os.kill(pid, signal.SIGKILL)
        jobs.submit("plot_profiles", r, {"stack": np.cos(r)}, tmp_path / "b.png")
        jobs.submit("plot_profiles", r, {"stack": np.sin(2 * r)}, tmp_path / "c.png")
        with caplog.at_level("WARNING", logger="saddlestack._figures"):
            names = jobs.names()
    finally:
        jobs.close()
    assert names == ["b.png", "c.png"]
    assert jobs.pool is None and "__main__" in caplog.text
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_prestarted_workers_are_taken_by_the_run_or_stopped():
    """The command line starts the figure workers before it imports the pipeline
    (:func:`prestart`): the run takes those (:func:`figure_jobs`), one of another size gets
    its own, and workers no run took stop without waiting for their imports. The workers sit
    below this process's priority (they should take only the CPU the run leaves)."""
    import os
    import signal

    from saddlestack import _figures

    _figures.prestart(2)
    first = _figures._prestarted
    try:
        assert _figures.figure_jobs(2) is first and _figures._prestarted is None
        r = np.linspace(0, 0.03, 10)
        first.submit("plot_profiles", r, {"stack": np.sin(r)}, os.devnull)
        first.names()  # a worker ran it, so both have started
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert [os.getpriority(os.PRIO_PROCESS, pid) for pid in first.pool._processes] == [own + _figures._NICE] * 2
    finally:
        first.close()
    _figures.prestart(2)
    other = _figures._prestarted
    one = _figures.figure_jobs(1)  # another size: a new FigureJobs, and the prestarted ones closed
    assert one is not other and one.pool is None and other.pool is None
    _figures.prestart(2)
    procs = list(_figures._prestarted.pool._processes.values())
    _figures.discard_prestarted()
    # stopped, not left to finish their imports first (a bad option's error would wait for them)
    assert _figures._prestarted is None and [p.exitcode for p in procs] == [-signal.SIGTERM] * 2


def _stack(nbin=40, fields=("T", "Q", "U", "Qr", "Ur")):
    import saddlestack as ss

    x = np.radians(np.linspace(-2, 2, nbin))
    rr = np.hypot(x[None, :], x[:, None])
    images = {f: (k + 1) * 10.0 ** (1 - 2 * (f != "T")) * np.cos(8 * rr + k) for k, f in enumerate(fields)}
    return ss.Stack(images=images, hits=np.ones((nbin, nbin)), n_points=123456, x=x, y=x,
                    meta={"kind": "saddle", "orientation": "hessian"})


@pytest.mark.parametrize("which", ["stack", "comparison"])
def test_fixed_panel_layout_keeps_every_label_on_the_canvas(tmp_path, which):
    """The image-panel figures place their panels (plots.STACK_LAYOUT, plots.COMPARISON_LAYOUT)
    instead of using the constrained layout: every axes' and colour bar's ticks, labels and titles
    must stay inside the figure, and no two panels (each with its colour bar) may overlap. A layout
    too tight fails here (checked: a 0.02 in gap between panels overlaps their tick labels, a right
    margin of −0.3 in cuts the last colour bar's label)."""
    from saddlestack import plots

    st = _stack()
    if which == "stack":
        axes = plots.plot_stack(st)
    else:
        axes = plots.plot_stack_comparison(st, {f: 0.9 * st.images[f] for f in ("T", "Qr", "Ur")})
    fig = np.ravel(axes)[0].figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    boxes = []
    for ax in fig.axes:
        # 1 display pixel of slack: tight boxes are rounded outwards to whole pixels
        box = ax.get_tightbbox(renderer)
        assert canvas.x0 - 1 <= box.x0 and box.x1 <= canvas.x1 + 1, (ax.get_title(), box, canvas)
        assert canvas.y0 - 1 <= box.y0 and box.y1 <= canvas.y1 + 1, (ax.get_title(), box, canvas)
        boxes.append(box)
    titles = [t for t in (fig._suptitle,) if t is not None]
    for t in titles:
        box = t.get_window_extent(renderer)
        assert box.x0 >= canvas.x0 and box.x1 <= canvas.x1 and box.y1 <= canvas.y1
    # panels with their colour bars: each bar belongs to the nearest image on its left in its
    # row (in plot_stack, T has one and Q, U, Qr, Ur share one; in the comparison the stack
    # shares the model's)
    images = [ax for ax in fig.axes if ax.get_images()]
    cbars = [ax for ax in fig.axes if ax not in images]
    assert len(cbars) == (2 if which == "stack" else 2 * len(images) // 3)
    tight = {ax: ax.get_tightbbox(renderer) for ax in fig.axes}
    groups = {a: tight[a] for a in images}
    for c in cbars:
        pc = c.get_position()
        left = [a for a in images if a.get_position().x1 <= pc.x0 + 1e-9
                and a.get_position().y0 < pc.y1 and pc.y0 < a.get_position().y1]
        owner = max(left, key=lambda a: a.get_position().x1)
        groups[owner] = groups[owner].union([groups[owner], tight[c]])
    groups = list(groups.values())
    for i in range(len(groups)):
        for j in range(i + 1, len(groups)):
            a, b = groups[i], groups[j]
            overlap_x = min(a.x1, b.x1) - max(a.x0, b.x0)
            overlap_y = min(a.y1, b.y1) - max(a.y0, b.y0)
            assert overlap_x <= 1 or overlap_y <= 1, (i, j, a, b)
    plots._pyplot().close(fig)


def test_figure_workers_start_without_healpy_or_scipy_stats():
    """A figure worker imports the modules of its arguments' classes (Stack, the model stacks)
    while the simulation and the derivatives run on the same cores; those modules import
    healpy and scipy.integrate only inside the functions that need them, and scipy.stats not
    at all (together 2.5 s of the 3.3 s a worker spent). A fresh interpreter shows what the
    worker's start imports."""
    import subprocess
    import sys

    code = ("import sys; from saddlestack import _figures; _figures._init(); "
            "print(sorted(m for m in ('healpy', 'scipy.stats', 'scipy.integrate', 'numba', 'ducc0', 'camb') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_fb_power_drops_minor_ticks_only_over_many_decades():
    # minor log ticks over eight decades are unreadable (and cost 40% of the figure); over two
    # they help reading the values, and stay
    m = np.arange(-8, 9)
    wide = plots.plot_fb_power({"T": (m, 10.0 ** -np.abs(m))}, n_points=10)
    narrow = plots.plot_fb_power({"T": (m, 1.0 + np.abs(m) * 10.0)}, n_points=10)
    wide.figure.canvas.draw()
    narrow.figure.canvas.draw()
    assert len(wide.yaxis.get_minorticklocs()) == 0
    assert len(narrow.yaxis.get_minorticklocs()) > 0
    for ax in (wide, narrow):
        plots._pyplot().close(ax.figure)
