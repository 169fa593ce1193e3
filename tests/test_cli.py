"""Command line: demo end to end (figures and tables), monitor on NPZ files, the older commands, no overwrites."""

import json

import cdmpm
import numpy as np
import pytest
from cdmpm.cli import main
from cdmpm.io import CDData, save_data


def test_demo_writes_figures_and_tables(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quiet"]) == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) >= 3
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["first_alarm"]["noise"] is not None
    assert summary["verdict_timeline"][0]["verdict"] == "normal"
    assert (out / "report.csv").read_text().startswith("end,")
    text = capsys.readouterr().out
    assert "first noise" in text and "wrote" in text
    # A second run refuses to overwrite, before doing any work.
    before = (out / "report.csv").stat().st_mtime_ns
    assert main(["demo", "--out", str(out), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "report.csv").stat().st_mtime_ns == before


@pytest.fixture(scope="module")
def data_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    proc = cdmpm.CDProcess.paper_example()
    sim = cdmpm.simulate(proc, 2400, warmup=200, seed=3)
    for name, sl in (("train", slice(0, 1600)), ("test", slice(1600, 2400))):
        save_data(d / f"{name}.npz", CDData(sim.y[sl], sim.u[sl], sim.ts, sim.centres, sim.bin_width,
                                            np.ones(proc.n_bins, bool)))
    return d


def test_monitor_command(data_files, tmp_path, capsys):
    out = tmp_path / "rep.csv"
    args = ["monitor", "--train", str(data_files / "train.npz"), "--data", str(data_files / "test.npz"),
            "-o", str(out), "--save-monitor", str(tmp_path / "mon"), "--quiet"]
    assert main(args) == 0
    lines = out.read_text().splitlines()
    assert lines[0].startswith("end,p_temporal") and len(lines) == 1 + 5
    assert (tmp_path / "rep_summary.json").exists()
    mon = cdmpm.MismatchMonitor.load(tmp_path / "mon")
    assert mon.n_train_windows_ >= 3
    assert main(args) == 2  # files exist
    assert "exists" in capsys.readouterr().err


def test_monitor_command_with_a_longer_alignment_window(data_files, tmp_path, capsys):
    out = tmp_path / "rep.csv"
    args = ["monitor", "--train", str(data_files / "train.npz"), "--data", str(data_files / "test.npz"),
            "-o", str(out), "--save-monitor", str(tmp_path / "mon"), "--quiet", "--alignment-window", "500"]
    assert main(args) == 0
    header = out.read_text().splitlines()[0].split(",")
    assert "p_alignment" in header  # the part is added
    mon = cdmpm.MismatchMonitor.load(tmp_path / "mon")
    assert mon.identifier_.alignment_window == 500
    short = args[:-1] + ["300"]  # shorter than the window: refused, naming the option
    assert main(short + ["--overwrite"]) == 2
    assert "alignment_window" in capsys.readouterr().err


def test_monitor_command_sets_the_spatial_radius(data_files, tmp_path, capsys):
    base = ["monitor", "--train", str(data_files / "train.npz"), "--data", str(data_files / "test.npz"),
            "-o", str(tmp_path / "rep.csv"), "--quiet", "--overwrite"]
    assert main(base + ["--save-monitor", str(tmp_path / "mon"), "--local-radius", "4.5"]) == 0
    mon = cdmpm.MismatchMonitor.load(tmp_path / "mon")
    assert mon.local_radius == 4.5 and mon.local_radius_ == 4.5
    assert main(base + ["--save-monitor", str(tmp_path / "zones"), "--local-radius", "zones"]) == 0
    assert cdmpm.MismatchMonitor.load(tmp_path / "zones").local_radius_ == 6.0  # twice Example 1's 3-bin spacing
    with pytest.raises(SystemExit):
        main(base + ["--local-radius", "wide"])
    assert "--local-radius" in capsys.readouterr().err
    assert main(base + ["--local-radius", "-1"]) == 2
    assert "local_radius" in capsys.readouterr().err


def test_monitor_command_bad_file(tmp_path, capsys):
    assert main(["monitor", "--train", str(tmp_path / "no.npz"), "--data", str(tmp_path / "no.npz"),
                 "--out", str(tmp_path)]) == 2
    assert "no data file" in capsys.readouterr().err


def test_older_commands_still_work(tmp_path, capsys):
    assert main(["scenarios"]) == 0
    assert "paper_example_2" in capsys.readouterr().out
    data = tmp_path / "ex1.npz"
    assert main(["simulate", "paper_example_1", "-o", str(data), "--quiet"]) == 0
    assert main(["identify", str(data), "--window", "200:600"]) == 0
    assert "width_mm" in capsys.readouterr().out


def test_identify_writes_figures_with_bands(tmp_path, capsys):
    data = tmp_path / "ex1.npz"
    assert main(["simulate", "paper_example_1", "-o", str(data), "--quiet"]) == 0
    out = tmp_path / "fig"
    js = tmp_path / "est.json"
    assert main(["identify", str(data), "--window", "200:600", "--plot", str(out), "--json", str(js)]) == 0
    for name in ("identification.png", "resid.png", "compare.png"):
        assert (out / name).stat().st_size > 10_000
    est = json.loads(js.read_text())
    lo, hi = est["f_ci95"]
    assert lo < est["f"] < hi and len(est["knots_se"]) == len(est["knots"])
    assert main(["identify", str(data), "--window", "200:600", "--plot", str(out)]) == 2  # files kept
    assert "overwrite" in capsys.readouterr().err
