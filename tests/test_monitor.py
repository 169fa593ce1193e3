"""Mismatch monitor (SPEC section 4): Example 2 acceptance, scenario-matrix verdicts, save/load, streaming,
files that are not overwritten, errors that name the argument, windows that are not identifiable."""

import json

import cdmpm
import numpy as np
import pytest
from cdmpm import MismatchMonitor, scenarios
from cdmpm.monitor import OneClassModel
from cdmpm.study import evaluate


def make_monitor(proc, **kw):
    return MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, **kw)


@pytest.fixture(scope="module")
def example2():
    scen = scenarios.paper_example_2()
    sim = scen.run(0)
    a, b = scen.training
    mon = make_monitor(scen.process).fit(sim.y[a:b], sim.u[a:b])
    rep = mon.score(sim.y[b:], sim.u[b:], t0=b)
    return scen, sim, mon, rep


def test_example_2_acceptance(example2):
    _example_2_acceptance(example2[-1])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.xfail(
    strict=True, reason="measured: one 3-window false noise alarm before the noise change (p_noise -0.01 to "
                        "-0.16), a 1 % alarm rate event in 17 windows")), 3])
def test_example_2_acceptance_more_seeds(seed):
    scen = scenarios.paper_example_2()
    sim = scen.run(seed)
    a, b = scen.training
    mon = make_monitor(scen.process).fit(sim.y[a:b], sim.u[a:b])
    _example_2_acceptance(mon.score(sim.y[b:], sim.u[b:], t0=b))


def _example_2_acceptance(rep):
    end, w = rep.end, rep.window
    before_width = end <= 8000  # windows between training and the width change (the noise change inside)
    noise_settled = end - w >= 6300
    width_settled = end - w >= 8300
    assert before_width.sum() >= 30 and width_settled.sum() >= 30
    assert rep.alarm_spatial[before_width].mean() <= 0.05
    assert rep.alarm_temporal[before_width].mean() <= 0.05
    assert rep.alarm_noise[noise_settled].mean() >= 0.8
    assert rep.alarm_spatial[width_settled].mean() >= 0.8
    assert rep.alarm_temporal[width_settled].mean() <= 0.05
    # The baseline index drops with the noise change already, before any process mismatch.
    assert np.all(rep.baseline_index[end <= 6000] > 0.9)
    assert np.median(rep.baseline_index[noise_settled & before_width]) < 0.9
    # Verdicts: normal before 6000, a noise change in between, spatial once the width change settled.
    assert np.mean(rep.verdict[end <= 6000] == "normal") >= 0.9
    assert np.mean(rep.verdict[noise_settled & before_width] == "noise") >= 0.9
    assert np.mean(rep.verdict[width_settled] == "spatial") >= 0.8


def test_report_fields(example2):
    _, _, mon, rep = example2
    for name in ("end", "p_temporal", "p_spatial", "p_noise", "s_temporal", "s_spatial", "s_noise",
                 "alarm_temporal", "alarm_spatial", "alarm_noise", "baseline_index", "verdict"):
        assert getattr(rep, name).shape == (len(rep),)
    assert np.all(np.diff(rep.end) == mon.step) and rep.end[0] == 4000 + mon.window
    assert set(rep.verdict) <= set(cdmpm.report.VERDICTS)
    assert np.all((rep.baseline_index > 0) & (rep.baseline_index <= 1))
    s = rep.summary()
    json.dumps(s)
    assert s["first_alarm"]["noise"] is not None and 6000 < s["first_alarm"]["noise"] <= 7000


def _verdicts_right(scen, rep):
    ev = evaluate(scen, rep)
    for part, d in ev["parts"].items():
        assert d["alarm_pre"] <= 0.1, (scen.name, part, d)
        if not scen.truth:
            continue
        if d["changed"]:
            assert d["alarm_post"] >= 0.8, (scen.name, part, d)
        else:
            assert d["alarm_post"] <= 0.2, (scen.name, part, d)
    assert ev["verdict_pre_ok"] >= 0.9, ev
    if scen.truth:
        assert ev["verdict_post_ok"] >= 0.8, ev


def _run_matrix_case(name, seed):
    scen = scenarios.scenario_matrix()[name]
    sim = scen.run(seed)
    a, b = scen.training
    mon = make_monitor(scen.process).fit(sim.y[a:b], sim.u[a:b])
    return scen, mon.score(sim.y[b:], sim.u[b:], t0=b)


@pytest.mark.parametrize("name", list(scenarios.scenario_matrix()))
def test_scenario_matrix_verdicts(name):
    _verdicts_right(*_run_matrix_case(name, 0))


_GAIN_MISSED = pytest.mark.xfail(strict=True, reason="measured: gain x1.5 found in 0.33 / 0.62 of the settled "
                                                   "windows on seeds 2 / 3 (docs/monitoring.md)")


@pytest.mark.slow
@pytest.mark.parametrize("name, seed", [
    pytest.param(name, seed, marks=_GAIN_MISSED if (name, seed) in {("gain_x1.5", 2), ("gain_x1.5", 3)} else ())
    for name in scenarios.scenario_matrix() for seed in (1, 2, 3)])
def test_scenario_matrix_verdicts_more_seeds(name, seed):
    _verdicts_right(*_run_matrix_case(name, seed))


def test_save_load_scores_identically(example2, tmp_path):
    _, sim, mon, _ = example2
    y, u = sim.y[7600:8800], sim.u[7600:8800]
    before = mon.score(y, u)
    js, nz = mon.save(tmp_path / "mon")
    assert js.suffix == ".json" and nz.suffix == ".npz"
    with np.load(nz, allow_pickle=False) as npz:  # plain arrays only
        assert all(npz[k].dtype != object for k in npz.files)
    back = MismatchMonitor.load(tmp_path / "mon.json")
    after = back.score(y, u)
    for name in after.columns:
        a, b = getattr(before, name), getattr(after, name)
        if a.dtype.kind == "f":
            np.testing.assert_array_equal(a, b)
        else:
            assert list(a) == list(b), name
    assert back.get_params()["alpha"] == tuple(mon.alpha)
    with pytest.raises(FileExistsError):
        mon.save(tmp_path / "mon")


@pytest.mark.parametrize("resampling", ["covariance", "per_coefficient"])
def test_decision_matches_sklearn(resampling):
    from sklearn.svm import OneClassSVM

    X = np.random.default_rng(5).normal(size=(40, 6)) * [1, 2, 3, 4, 5, 6] + 10
    model = OneClassModel.fit(X, 2.0, n_resample=200, nu=0.05, gamma="scale", rng=np.random.default_rng(1),
                              resampling=resampling)
    Z = model.resampled_
    if resampling == "per_coefficient":
        np.testing.assert_array_equal(Z, np.random.default_rng(1).standard_normal((200, 6)) * np.sqrt(2.0))
    ref = OneClassSVM(kernel="rbf", nu=0.05, gamma=model.gamma).fit(Z)
    test = np.random.default_rng(2).normal(size=(50, 6)) * 5 + 10
    np.testing.assert_allclose(model.decision(test), ref.decision_function(model.standardise(test)),
                               rtol=1e-10, atol=1e-12)


def test_streaming_equals_batch(example2):
    _, sim, mon, _ = example2
    y, u = sim.y[5800:7000], sim.u[5800:7000]
    batch = mon.score(y, u, t0=5800)
    mon.reset(t0=5800)
    rows = [r for r in (mon.update(y[t], u[t]) for t in range(y.shape[0])) if r is not None]
    stream = cdmpm.MonitorReport.concat(rows)
    assert len(stream) == len(batch)
    for name in batch.columns:
        a, b = getattr(batch, name), getattr(stream, name)
        if a.dtype.kind == "f":
            np.testing.assert_array_equal(a, b)
        else:
            assert list(a) == list(b), name
    # memory stays flat: the buffer is one window
    assert mon._stream.y.shape == (mon.window, y.shape[1])


def test_files_are_not_overwritten(example2, tmp_path):
    *_, rep = example2
    path = rep.to_csv(tmp_path / "r.csv")
    text = path.read_text().splitlines()
    assert text[0].startswith("end,p_temporal,p_spatial,p_noise") and len(text) == len(rep) + 1
    with pytest.raises(FileExistsError):
        rep.to_csv(path)
    rep.to_csv(path, overwrite=True)


def test_not_identifiable_windows_are_never_mismatch(example2):
    _, sim, mon, _ = example2
    y = sim.y[:900].copy()
    u = np.zeros_like(sim.u[:900])  # no excitation at all
    rep = mon.score(y, u)
    assert len(rep) == 6
    assert set(rep.verdict) == {"not identifiable"}
    assert np.isnan(rep.p_spatial).all()
    assert not (rep.alarm_spatial | rep.alarm_temporal | rep.alarm_noise).any()


@pytest.mark.parametrize("kw, match", [
    ({"window": 0}, "window"),
    ({"step": -1}, "step"),
    ({"threshold": 1.5}, "threshold"),
    ({"alpha": (1.0, 2.0)}, "alpha"),
    ({"alpha_spatial": -1.0}, "alpha_spatial"),
    ({"nu": 0.0}, "nu"),
    ({"gamma": "auto"}, "gamma"),
    ({"temporal_features": "fir"}, "temporal_features"),
    ({"resampling": "isotropic"}, "resampling"),
    ({"variance_kept": 0.0}, "variance_kept"),
    ({"variance_floor": 0.0}, "variance_floor"),
    ({"n_temporal_nonparametric": 1}, "n_temporal_nonparametric"),
    ({"priors": "never"}, "priors"),
    ({"n_temporal": 1}, "n_temporal"),
    ({"detector": "forest"}, "detector"),
    ({"false_alarm_rate": 0.7}, "false_alarm_rate"),
    ({"false_alarm_rate": None}, "false_alarm_rate"),
    ({"shrinkage": 0.0}, "shrinkage"),
    ({"n_folds": 1}, "n_folds"),
    ({"n_average": 0}, "n_average"),
    ({"n_average": 2, "detector": "svm"}, "n_average"),
    ({"spatial_features": "knots"}, "spatial_features"),
])
def test_bad_parameters_name_the_argument(kw, match):
    proc = cdmpm.CDProcess.paper_example()
    y = np.zeros((500, proc.n_bins))
    u = np.zeros((500, proc.centres.size))
    with pytest.raises(cdmpm.CdmpmError, match=match):
        make_monitor(proc, **kw).fit(y, u)


def test_bad_data_name_the_argument(example2):
    _, sim, mon, _ = example2
    proc = cdmpm.CDProcess.paper_example()
    with pytest.raises(cdmpm.DimensionError, match="u_train"):
        make_monitor(proc).fit(sim.y[:800], sim.u[:800, :10])
    with pytest.raises(cdmpm.DimensionError, match="y_train and u_train"):
        make_monitor(proc).fit(sim.y[:800], sim.u[:700])
    with pytest.raises(cdmpm.DataError, match="y_train"):
        make_monitor(proc).fit(sim.y[:300], sim.u[:300])
    with pytest.raises(cdmpm.ParameterError, match="y"):
        mon.score(np.full((500, proc.n_bins), np.inf), sim.u[:500])
    with pytest.raises(cdmpm.DimensionError, match="u_t"):
        mon.update(sim.y[0], sim.u[0, :3])
    with pytest.raises(cdmpm.ParameterError, match="not fitted"):
        make_monitor(proc).score(sim.y[:500], sim.u[:500])


def test_load_rejects_other_files(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"format": "something else"}))
    np.savez(tmp_path / "x.npz", a=np.zeros(2))
    with pytest.raises(cdmpm.DataError, match="not a saved MismatchMonitor"):
        MismatchMonitor.load(tmp_path / "x")
    with pytest.raises(FileNotFoundError):
        MismatchMonitor.load(tmp_path / "missing")


def test_operating_point_comes_from_the_training_period(example2):
    scen, sim, mon, _ = example2
    a, b = scen.training
    y_off, u_off = mon.operating_point_
    np.testing.assert_allclose(y_off, sim.y[a:b].mean(axis=0))
    np.testing.assert_allclose(u_off, sim.u[a:b].mean(axis=0))
    proc = scen.process
    window = make_monitor(proc, operating_point="window", n_resample=50).fit(sim.y[a:a + 1500], sim.u[a:a + 1500])
    assert window.operating_point_ is None
    with pytest.raises(cdmpm.ParameterError, match="operating_point"):
        make_monitor(proc, operating_point="median").fit(sim.y[a:b], sim.u[a:b])


def test_calibration_is_reported_on_the_monitor_and_in_the_summary(example2):
    _, _, mon, rep = example2
    assert set(mon.calibration_) == {"temporal", "spatial", "noise"}
    for part, cal in mon.calibration_.items():
        assert cal.alarm_rate == mon.false_alarm_rate
        # The vote over overlapping windows lets each window exceed more often than the alarm rate.
        assert mon.false_alarm_rate < cal.target_rate < 0.1
        # Held-out windows lie further out than the windows the detector was fitted on.
        assert cal.held_out_mean > cal.in_sample_mean, part
        assert cal.threshold > cal.held_out_mean and cal.held_out_rate <= 0.1
    s = rep.summary()
    assert s["calibration"]["spatial"]["alarm_rate"] == 0.01
    json.dumps(s)


def test_training_report_keeps_the_false_alarm_rate(example2):
    # The training windows are scored by the detector fitted on them: no alarm may come from there.
    _, _, mon, _ = example2
    rep = mon.training_report_
    for part in ("temporal", "spatial", "noise"):
        assert getattr(rep, f"alarm_{part}").mean() <= mon.false_alarm_rate


@pytest.mark.parametrize("options", [{"detector": "svm"}, {"detector": "svm", "false_alarm_rate": None},
                                     {"n_average": 3}])
def test_other_detectors_save_load_and_stream_identically(example2, tmp_path, options):
    scen, sim, _, _ = example2
    a, b = scen.training
    mon = make_monitor(scen.process, n_resample=100, **options).fit(sim.y[a:b], sim.u[a:b])
    y, u = sim.y[7600:8900], sim.u[7600:8900]
    before = mon.score(y, u)
    back = MismatchMonitor.load(mon.save(tmp_path / "mon")[0])
    after = back.score(y, u)
    for name in ("p_temporal", "p_spatial", "p_noise", "s_spatial"):
        np.testing.assert_array_equal(getattr(before, name), getattr(after, name))
    back.reset()
    rows = [r for r in (back.update(y[t], u[t]) for t in range(y.shape[0])) if r is not None]
    np.testing.assert_array_equal(cdmpm.MonitorReport.concat(rows).p_spatial, before.p_spatial)
    if options.get("n_average", 1) > 1:
        # Windows before n_average are in do not vote.
        assert np.isnan(before.p_spatial[: options["n_average"] - 1]).all()
        assert np.isfinite(before.p_spatial[options["n_average"] - 1:]).all()
