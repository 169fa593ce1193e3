"""Figures: each plot function writes a PNG and keeps an existing file unless told to overwrite."""

import cdmpm
import numpy as np
import pytest
from cdmpm import plots


@pytest.fixture(scope="module")
def run():
    proc = cdmpm.CDProcess.paper_example(noise=cdmpm.scenarios.EXAMPLE_2_NOISE)
    sim = cdmpm.simulate(proc, 1600, warmup=200, seed=1)
    mon = cdmpm.MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    mon.fit(sim.y[:1200], sim.u[:1200])
    rep = mon.score(sim.y[1200:], sim.u[1200:], t0=1200)
    res = cdmpm.identify(sim.y[800:1200], sim.u[800:1200], centres=proc.centres, bin_width=proc.bin_width,
                         delay=proc.delay)
    return proc, sim, mon, rep, res


def _is_png(path):
    return path.read_bytes()[:4] == b"\x89PNG"


def test_plots_write_pngs(run, tmp_path):
    proc, sim, mon, rep, res = run
    paths = [
        plots.plot_identification(res, proc, tmp_path / "a.png"),
        plots.plot_colormaps(sim.y, sim.u, tmp_path / "b.png", events=[(800, "event")]),
        plots.plot_detection(rep, tmp_path / "c.png", truth={"width": sim.plant.width},
                             training=mon.training_report_, events=[(800, "event")]),
    ]
    assert all(_is_png(p) for p in paths)


def test_plots_refuse_overwrite(run, tmp_path):
    proc, sim, *_ = run
    path = tmp_path / "b.png"
    path.write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        plots.plot_colormaps(sim.y, sim.u, path)
    assert path.read_bytes() == b"keep"
    plots.plot_colormaps(np.asarray(sim.y), sim.u, path, overwrite=True)
    assert _is_png(path)
