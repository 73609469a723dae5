"""FigureJobs: figures drawn in worker processes are the files drawn in this one, in order,
and a figure that fails raises in the caller."""
import numpy as np
import pytest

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
