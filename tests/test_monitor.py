"""Mismatch monitor (SPEC section 4): Example 2 acceptance, scenario-matrix verdicts, save/load, streaming,
files that are not overwritten, errors that name the argument, windows that are not identifiable."""

import json
import pathlib

import cdmpm
import numpy as np
import pytest
from cdmpm import (
    MismatchMonitor,
    PartDetector,
    SpatialFeatures,
    TemporalFeatures,
    VoteRule,
    WindowIdentifier,
    scenarios,
)
from cdmpm.detectors import OneClassModel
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


# The mapping cases need the alignment part, which the default monitor does not have (tests/test_alignment.py,
# docs/alignment.md).
_THREE_PART_CASES = [name for name in scenarios.scenario_matrix() if name not in scenarios.ALIGNMENT_CASES]


@pytest.mark.parametrize("name", _THREE_PART_CASES)
def test_scenario_matrix_verdicts(name):
    _verdicts_right(*_run_matrix_case(name, 0))


_GAIN_MISSED = pytest.mark.xfail(strict=True, reason="measured: gain x1.5 found in 0.33 / 0.62 of the settled "
                                                   "windows on seeds 2 / 3 (docs/monitoring.md)")


@pytest.mark.slow
@pytest.mark.parametrize("name, seed", [
    pytest.param(name, seed, marks=_GAIN_MISSED if (name, seed) in {("gain_x1.5", 2), ("gain_x1.5", 3)} else ())
    for name in _THREE_PART_CASES for seed in (1, 2, 3)])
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
    assert back.get_params()["votes__n_recent"] == mon.get_params()["votes__n_recent"] == 5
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


def _assert_same_rows(a, b):
    assert len(a) == len(b)
    for name in a.columns:
        x, y = getattr(a, name), getattr(b, name)
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert list(x) == list(y), name


def test_threads_give_the_serial_report_bit_for_bit(example2):
    scen, sim, serial, rep = example2
    a, b = scen.training
    threaded = make_monitor(scen.process, n_jobs=2).fit(sim.y[a:b], sim.u[a:b])
    _assert_same_rows(serial.training_report_, threaded.training_report_)
    _assert_same_rows(rep, threaded.score(sim.y[b:], sim.u[b:], t0=b))
    # a block given to update is identified on the same threads
    threaded.reset(t0=b)
    _assert_same_rows(rep, cdmpm.MonitorReport.concat([threaded.update(sim.y[b:b + 3000], sim.u[b:b + 3000]),
                                                       threaded.update(sim.y[b + 3000:], sim.u[b + 3000:])]))


def test_streaming_equals_batch(example2):
    _, sim, mon, _ = example2
    y, u = sim.y[5800:7000], sim.u[5800:7000]
    batch = mon.score(y, u, t0=5800)
    mon.reset(t0=5800)
    rows = [mon.update(y[t], u[t]) for t in range(y.shape[0])]
    assert sum(len(r) > 0 for r in rows) == len(batch)
    _assert_same_rows(batch, cdmpm.MonitorReport.concat(rows))
    # memory stays flat: the buffer holds what a later window can still use
    assert mon.state_.y.shape == (mon.window - 1, y.shape[1]) and mon.state_.count == y.shape[0]


def test_chunks_of_any_size_equal_batch_and_votes_carry_over(example2):
    _, sim, mon, _ = example2
    y, u = sim.y[4000:8800], sim.u[4000:8800]
    ts = 12.0 * np.arange(4000, 8800)
    batch = mon.score(y, u, t0=4000, ts=ts)
    rng = np.random.default_rng(7)
    mon.reset(t0=4000)
    reports, t = [], 0
    while t < y.shape[0]:
        k = int(rng.integers(1, 1001))
        reports.append(mon.update(y[t:t + k], u[t:t + k], ts=ts[t:t + k]))
        t += k
    _assert_same_rows(batch, cdmpm.MonitorReport.concat(reports))
    np.testing.assert_array_equal(batch.ts, ts[batch.end - 4000 - 1])


def test_save_load_mid_stream_resumes_bit_for_bit(example2, tmp_path):
    _, sim, mon, _ = example2
    y, u = sim.y[5000:7300], sim.u[5000:7300]
    whole = mon.score(y, u, t0=5000)
    cut = int(np.random.default_rng(3).integers(450, 1700))
    mon.reset(t0=5000)
    first = mon.update(y[:cut], u[:cut])
    mon.save(tmp_path / "live")
    back = MismatchMonitor.load(tmp_path / "live")
    assert back.state_.count == cut
    rest = back.update(y[cut:], u[cut:])
    _assert_same_rows(whole, cdmpm.MonitorReport.concat([first, rest]))


def test_bad_scans_are_rejected_and_leave_the_stream_as_it_was(example2):
    _, sim, mon, _ = example2
    y, u = sim.y[6000:6900], sim.u[6000:6900]
    clean = mon.score(y, u, t0=6000)
    mon.reset(t0=6000)
    with pytest.raises(cdmpm.DimensionError, match="y"):
        mon.update(y[0, :100], u[0])  # a wrong-width first scan
    reports = []
    for t in range(y.shape[0]):
        if t == 450:
            with pytest.raises(cdmpm.DimensionError, match="y"):
                mon.update(y[t, :-1], u[t])  # a wrong width mid-stream
            with pytest.raises(TypeError, match="y"):
                mon.update("scan", u[t])
            with pytest.raises(cdmpm.DimensionError, match="u"):
                mon.update(y[t], u[t, :3])
            with pytest.raises(cdmpm.DimensionError, match="ts"):
                mon.update(y[t:t + 2], u[t:t + 2], ts=[1.0])
        reports.append(mon.update(y[t], u[t]))
    _assert_same_rows(clean, cdmpm.MonitorReport.concat(reports))


def test_a_missing_scan_streams_as_in_batch(example2):
    _, sim, mon, _ = example2
    y, u = sim.y[6000:6700].copy(), sim.u[6000:6700]
    y[420] = np.nan
    batch = mon.score(y, u)
    mon.reset()
    _assert_same_rows(batch, cdmpm.MonitorReport.concat([mon.update(y[:421], u[:421]), mon.update(y[421:], u[421:])]))


def test_an_interrupted_save_leaves_a_loadable_monitor(example2, tmp_path, monkeypatch):
    import os

    _, sim, mon, _ = example2
    mon.reset()
    mon.update(sim.y[6000:6300], sim.u[6000:6300])
    mon.save(tmp_path / "m")
    mon.update(sim.y[6300:6500], sim.u[6300:6500])
    real_replace = os.replace
    for crash_after in (0, 1):  # before any file is replaced, and between the NPZ and the JSON
        calls = []

        def replace(src, dst, calls=calls, crash_after=crash_after):
            if len(calls) == crash_after:
                raise KeyboardInterrupt("killed")
            calls.append(dst)
            real_replace(src, dst)

        monkeypatch.setattr(os, "replace", replace)
        with pytest.raises(KeyboardInterrupt):
            mon.save(tmp_path / "m", overwrite=True)
        monkeypatch.setattr(os, "replace", real_replace)
        back = MismatchMonitor.load(tmp_path / "m")
        # The previous save, or (once its NPZ was in place) the new one: never a mix.
        assert back.state_.count == (300 if crash_after == 0 else 500)
    mon.save(tmp_path / "m", overwrite=True)
    assert MismatchMonitor.load(tmp_path / "m").state_.count == 500


def test_parts_compose_and_deep_params_reach_them(example2):
    scen, _, mon, _ = example2
    p = mon.get_params(deep=True)
    assert p["identifier__na"] == 20 and p["votes__threshold"] == 0.6 and p["detector__false_alarm_rate"] == 0.01
    proc = scen.process
    other = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    other.set_params(votes__n_recent=3, identifier__nb=40, detector__shrinkage=0.5,
                     features__temporal__kind="pole")
    assert other.votes.n_recent == 3 and other.identifier.nb == 40 and other.detector.shrinkage == 0.5
    assert other.features["temporal"].kind == "pole"
    with pytest.raises(cdmpm.ParameterError, match="bogus"):
        other.set_params(votes__bogus=1)
    with pytest.raises(cdmpm.ParameterError, match="features__"):
        other.set_params(features__alignment__kind="x")


def test_flat_arguments_of_the_first_release_are_deprecated_aliases():
    proc = cdmpm.CDProcess.paper_example()
    kw = dict(centres=proc.centres, bin_width=proc.bin_width)
    with pytest.warns(DeprecationWarning, match="n_recent"):
        old = MismatchMonitor(**kw, n_recent=3, na=10, alpha=(2.0, 1.0, 2.0), gamma=0.5, temporal_features="pole",
                              detector="svm", detrend=False)
    assert old.votes.n_recent == 3 and old.identifier.na == 10 and old.identifier.operating_point == "none"
    assert old.features["temporal"].kind == "pole"
    assert {p: d.inflation for p, d in old.detector.items()} == {"temporal": 2.0, "spatial": 1.0, "noise": 2.0}
    assert all(d.kind == "svm" and d.rbf_gamma == 0.5 for d in old.detector.values())
    with pytest.raises(TypeError, match="bogus"):
        MismatchMonitor(**kw, bogus=1)


def test_a_format_2_summary_monitor_loads_with_the_features_it_was_fitted_on(example2, tmp_path):
    """Format 2 saved the nonparametric lag ratio as kind "summary"; it loads as "lag_ratio", not as the
    first-lag share that "summary" means now (a detector fitted on one must not score the other)."""
    _, _, mon, _ = example2
    assert mon._setup().features["temporal"].kind == "summary"  # the default
    js, _ = mon.save(tmp_path / "m")
    doc = json.loads(js.read_text())
    assert doc["version"] == cdmpm.persist.FORMAT_VERSION
    doc["version"] = 2
    js.write_text(json.dumps(doc))
    back = MismatchMonitor.load(tmp_path / "m")
    assert back.features["temporal"].kind == "lag_ratio" and back.features["spatial"].kind == "summary"
    assert back.identifier.recentre is False and back.identifier_.recentre is False  # as format 2 identified


def test_a_format_4_monitor_loads_with_the_hold_off_it_was_saved_with(example2, tmp_path):
    """Format 4's noise-onset hold-off held a part one vote short of its alarm; it loads with
    ``holdoff_started=True``, and a monitor saved now keeps the default it was saved with."""
    _, _, mon, _ = example2
    assert mon._setup().votes.holdoff_started is False  # the default since format 5
    js, _ = mon.save(tmp_path / "m")
    assert MismatchMonitor.load(tmp_path / "m")._setup().votes.holdoff_started is False
    doc = json.loads(js.read_text())
    del doc["params"]["votes"]["holdoff_started"]
    doc["version"] = 4
    js.write_text(json.dumps(doc))
    back = MismatchMonitor.load(tmp_path / "m")
    rule = back._setup().votes
    assert rule.holdoff_started is True and rule.holdoff_raised is False


def test_the_spatial_part_is_tested_given_the_temporal_summary(example2):
    """By default the spatial features end with the temporal summary, which the spatial model conditions on; the
    SVM tests the spatial features alone; the temporal part can be given the spatial summary the same way."""
    scen, sim, mon, _ = example2
    setup = mon._setup()
    assert setup.sizes()["spatial"] == 4 and setup.features["spatial"].n_covariates(setup.nominal) == 2
    model = mon.detectors_["spatial"].model_
    assert model.n_covariates == 2 and model.precision.shape == (2, 2)
    # The gains share the pole's estimation error over normal windows: conditioning explains part of their spread.
    assert model.explained[0, 0] > 0.3, np.diag(model.explained)  # log g_near: about half of its variance
    both = make_monitor(scen.process, features={"temporal": TemporalFeatures(given_spatial=True)})._setup()
    assert both.sizes() == {"temporal": 4, "spatial": 4, "noise": 5}
    with pytest.raises(cdmpm.errors.ParameterError, match="given_temporal must be True or False"):
        make_monitor(scen.process, features={"spatial": SpatialFeatures(given_temporal="yes")})._setup()
    a, b = scen.training
    svm = make_monitor(scen.process, detector=PartDetector(kind="svm")).fit(sim.y[a:b], sim.u[a:b])
    assert svm.detectors_["spatial"].model_.mean.size == 2


def test_a_format_3_monitor_loads_without_covariates_and_scores_as_it_did(example2, tmp_path):
    """Format 3's spatial part was fitted on the spatial summary alone; it loads as
    ``SpatialFeatures(given_temporal=False)`` and scores the same bits."""
    scen, sim, fitted, _ = example2
    mon = make_monitor(scen.process, features={"spatial": SpatialFeatures(given_temporal=False)})
    mon.fit(sim.y[:1600], sim.u[:1600])
    want = mon.score(sim.y[5600:6800], sim.u[5600:6800])
    js, _ = mon.save(tmp_path / "old")
    doc = json.loads(js.read_text())
    spatial = next(f for f in doc["params"]["features"] if f["part"] == "spatial")
    del spatial["params"]["given_temporal"]
    doc["version"] = 3
    js.write_text(json.dumps(doc))
    back = MismatchMonitor.load(tmp_path / "old")
    assert back.features["spatial"].given_temporal is False
    got = back.score(sim.y[5600:6800], sim.u[5600:6800])
    for name in ("p_spatial", "alarm_spatial", "verdict"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    # A spatial model fitted with covariates under settings that have none is refused, not misread.
    js, _ = fitted.save(tmp_path / "new")
    doc = json.loads(js.read_text())
    next(f for f in doc["params"]["features"] if f["part"] == "spatial")["params"]["given_temporal"] = False
    js.write_text(json.dumps(doc))
    with pytest.raises(cdmpm.errors.DataError, match="spatial model has 4 features but the settings"):
        MismatchMonitor.load(tmp_path / "new")


def test_a_monitor_saved_by_the_first_release_loads_and_scores_as_it_did(example2):
    _, sim, _, _ = example2
    here = pathlib.Path(__file__).parent / "data"  # written by cdmpm 0.1.0 (format version 1)
    back = MismatchMonitor.load(here / "monitor_v1")
    assert back.features["temporal"].kind == "lag_ratio"  # what 0.1 called "summary"
    assert back.identifier_.recentre is False
    rep = back.score(sim.y[7600:8800], sim.u[7600:8800])
    with np.load(here / "monitor_v1_expected.npz") as want:
        for name in want.files:
            got = getattr(rep, name)
            if name.startswith("p_"):
                # Since 0.3 the priors' tuning runs in the Rust core with its own optimiser. In one of these
                # windows scipy's L-BFGS-B had stopped near its start (-2 log p(Y) -6116.5 against -6229.7), so
                # that window's decisions move (by at most 0.033); elsewhere they agree to about 1e-4.
                np.testing.assert_allclose(got, want[name], rtol=0, atol=0.05, err_msg=name)
            else:  # the votes and every other column as 0.1 wrote them
                np.testing.assert_array_equal(got, want[name], err_msg=name)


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
    ({"votes": VoteRule(threshold=1.5)}, "threshold"),
    ({"votes": VoteRule(n_average=0)}, "n_average"),
    ({"votes": VoteRule(parts={"spatial": {"n_recent": 0}})}, "n_recent"),
    ({"votes": VoteRule(parts={"spatial": {"threshold": 0.0}})}, "threshold"),
    ({"votes": VoteRule(parts={"spatial": {"window": 10}})}, "parts"),
    ({"votes": VoteRule(parts={"alignment": {"n_recent": 10}})}, "votes.parts"),
    ({"votes": VoteRule(n_average=2), "detector": PartDetector(kind="svm")}, "n_average"),
    ({"votes": "3 of 5"}, "votes"),
    ({"detector": PartDetector(inflation=-1.0)}, "inflation"),
    ({"detector": PartDetector(nu=0.0)}, "nu"),
    ({"detector": PartDetector(rbf_gamma="auto")}, "rbf_gamma"),
    ({"detector": PartDetector(resampling="isotropic")}, "resampling"),
    ({"detector": PartDetector(variance_kept=0.0)}, "variance_kept"),
    ({"detector": PartDetector(variance_floor=0.0)}, "variance_floor"),
    ({"detector": PartDetector(kind="forest")}, "kind"),
    ({"detector": PartDetector(false_alarm_rate=0.7)}, "false_alarm_rate"),
    ({"detector": PartDetector(false_alarm_rate=None)}, "false_alarm_rate"),
    ({"detector": PartDetector(shrinkage=0.0)}, "shrinkage"),
    ({"detector": PartDetector(n_folds=1)}, "n_folds"),
    ({"detector": {"alignment": PartDetector()}}, "detector"),
    ({"features": {"temporal": TemporalFeatures(kind="fir")}}, "kind"),
    ({"features": {"temporal": TemporalFeatures(n_nonparametric=1)}}, "n_nonparametric"),
    ({"features": {"temporal": TemporalFeatures(n_lags=1)}}, "n_lags"),
    ({"features": {"spatial": TemporalFeatures()}}, "features"),
    ({"features": {"spatial": cdmpm.SpatialFeatures(kind="knots")}}, "kind"),
    ({"identifier": WindowIdentifier(priors="never")}, "priors"),
    ({"identifier": WindowIdentifier(operating_point="median")}, "operating_point"),
    ({"identifier": WindowIdentifier(recentre="yes")}, "recentre"),
    ({"identifier": WindowIdentifier(noise_prior=None)}, "noise_prior"),
    ({"identifier": {"na": 3}}, "identifier"),
    ({"n_jobs": 0}, "n_jobs"),
    ({"n_jobs": 1.5}, "n_jobs"),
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
    with pytest.raises(cdmpm.DimensionError, match="u"):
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
    y_off, u_off = mon.identifier_.offsets_
    np.testing.assert_allclose(y_off, sim.y[a:b].mean(axis=0))
    np.testing.assert_allclose(u_off, sim.u[a:b].mean(axis=0))
    proc = scen.process
    window = make_monitor(proc, identifier=WindowIdentifier(operating_point="window"))
    window.fit(sim.y[a:a + 1500], sim.u[a:a + 1500])
    assert window.identifier_.offsets_ is None and window.identifier.operating_point == "window"


def test_training_priors_without_the_noise_prior_are_held_without_it(example2, tmp_path):
    scen, sim, _, _ = example2
    a, b = scen.training
    mon = make_monitor(scen.process, identifier=WindowIdentifier(priors="training", noise_prior=False))
    mon.fit(sim.y[a:a + 1500], sim.u[a:a + 1500])
    held = mon.identifier_.regularization_
    assert held.a is None and held.b is not None and held.c is not None
    mon.save(tmp_path / "m")
    back = MismatchMonitor.load(tmp_path / "m")
    assert back.identifier_.noise_prior is False and back.identifier_.regularization_.a is None
    rep, again = mon.score(sim.y[b:b + 800], sim.u[b:b + 800]), back.score(sim.y[b:b + 800], sim.u[b:b + 800])
    np.testing.assert_array_equal(rep.p_spatial, again.p_spatial)
    # Given priors decide by their own a, whatever noise_prior says (it applies to tuned priors).
    with_a = make_monitor(scen.process, identifier=WindowIdentifier(priors="training", noise_prior=True))
    with_a.fit(sim.y[a:a + 1500], sim.u[a:a + 1500])
    given = WindowIdentifier(priors=with_a.identifier_.regularization_)
    assert given.noise_prior is False
    mon_given = make_monitor(scen.process, identifier=given).fit(sim.y[a:a + 1500], sim.u[a:a + 1500])
    assert mon_given.identifier_.regularization_.a is not None


def test_an_operating_point_the_window_contradicts_is_moved_toward_its_means(example2):
    """recentre: offsets the window's noise model explains leave the window as it was, bit for bit; an operating
    point off by more than the noise allows is moved most of the way to the window's means, which takes the
    pole back toward its estimate at the true operating point."""
    from cdmpm.windows import recentring

    scen, sim, mon, _ = example2
    nominal = mon._setup().nominal
    y0, u0 = mon.identifier_.offsets_
    yw, uw = sim.y[3000:3400], sim.u[3000:3400]
    plain = WindowIdentifier(recentre=False)
    plain.offsets_, plain.regularization_ = (y0, u0), None
    moving = WindowIdentifier()
    moving.offsets_, moving.regularization_ = (y0, u0), None
    res = plain.identify(yw, uw, nominal)
    assert recentring(yw, y0, res) == 0.0
    same, ref = moving.estimate(yw, uw, nominal), plain.estimate(yw, uw, nominal)
    for name in ("a", "b", "c", "f", "first_lag_share", "spatial"):
        np.testing.assert_array_equal(getattr(same, name), getattr(ref, name), err_msg=name)
    # An operating point off by 0.01 per bin: offsets with about 4 times the energy the window's noise explains,
    # so the share is about 1 - 1/4.
    off = y0 + 0.01 * np.random.default_rng(0).standard_normal(y0.size)
    plain.offsets_, moving.offsets_ = (off, u0), (off, u0)
    wrong = plain.identify(yw, uw, nominal)
    share = recentring(yw, off, wrong)
    assert 0.6 < share < 0.9
    moved = moving.identify(yw, uw, nominal)
    assert abs(moved.f - res.f) < 0.5 * abs(wrong.f - res.f)


def test_calibration_is_reported_on_the_monitor_and_in_the_summary(example2):
    _, _, mon, rep = example2
    assert set(mon.calibration_) == {"temporal", "spatial", "noise"}
    for part, cal in mon.calibration_.items():
        assert cal.alarm_rate == 0.01
        # The vote over overlapping windows lets each window exceed more often than the alarm rate.
        assert 0.01 < cal.target_rate < 0.1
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
        assert rep.alarm[part].mean() <= 0.01


@pytest.mark.parametrize("options", [{"detector": PartDetector(kind="svm", n_resample=100)},
                                     {"detector": PartDetector(kind="svm", n_resample=100, false_alarm_rate=None)},
                                     {"votes": VoteRule(n_average=3)},
                                     {"votes": VoteRule(parts={"spatial": {"n_recent": 10, "threshold": 0.5}})}])
def test_other_detectors_save_load_and_stream_identically(example2, tmp_path, options):
    scen, sim, _, _ = example2
    a, b = scen.training
    mon = make_monitor(scen.process, **options).fit(sim.y[a:b], sim.u[a:b])
    y, u = sim.y[7600:8900], sim.u[7600:8900]
    before = mon.score(y, u)
    back = MismatchMonitor.load(mon.save(tmp_path / "mon")[0])
    after = back.score(y, u)
    for name in ("p_temporal", "p_spatial", "p_noise", "s_spatial"):
        np.testing.assert_array_equal(getattr(before, name), getattr(after, name))
    back.reset()
    rows = [back.update(y[t], u[t]) for t in range(y.shape[0])]
    np.testing.assert_array_equal(cdmpm.MonitorReport.concat(rows).p_spatial, before.p_spatial)
    if "votes" in options and options["votes"].parts:
        # The spatial part votes over its own 10 windows, the others over 5.
        assert set(np.round(before.s_spatial * 10, 9)) <= set(range(11))
        assert set(np.round(before.s_temporal * 5, 9)) <= set(range(6))
        np.testing.assert_array_equal(before.alarm_spatial, before.s_spatial >= 0.5)
    elif "votes" in options:
        # Windows before n_average are in do not vote.
        assert np.isnan(before.p_spatial[:2]).all() and np.isfinite(before.p_spatial[2:]).all()


class _ExcitationFeatures(cdmpm.FeatureMap):
    """A made-up fourth part: the log of each window's excitation diagnostic."""

    name = "excitation"
    _PARAMS = ("scale",)

    def __init__(self, scale=1.0):
        self.scale = scale

    def check(self, nominal):
        if not self.scale > 0:
            raise cdmpm.ParameterError("scale must be > 0")

    def size(self, nominal):
        return 1

    def __call__(self, est, nominal):
        return np.array([np.log(est.excitation * self.scale)])


def test_a_registered_part_is_added_without_touching_the_others(example2, tmp_path, monkeypatch):
    scen, sim, mon, base = example2
    monkeypatch.setattr(cdmpm.features, "FEATURE_PARTS", dict(cdmpm.features.FEATURE_PARTS))
    cdmpm.register_part(_ExcitationFeatures)
    proc = scen.process
    a, b = scen.training
    four = make_monitor(proc, features={"excitation": _ExcitationFeatures()}).fit(sim.y[a:b], sim.u[a:b])
    y, u = sim.y[7600:8800], sim.u[7600:8800]
    rep = four.score(y, u)
    assert rep.parts == ("temporal", "spatial", "noise", "excitation")
    assert {"p_excitation", "s_excitation", "alarm_excitation"} <= set(rep.columns)
    assert rep.p_excitation.shape == (len(rep),) and set(four.calibration_) == set(rep.parts)
    # The three built-in parts score as they do without the fourth.
    three = mon.score(y, u)
    for part in ("temporal", "spatial", "noise"):
        np.testing.assert_array_equal(rep.p[part], three.p[part])
    back = MismatchMonitor.load(four.save(tmp_path / "four")[0])
    np.testing.assert_array_equal(back.score(y, u).p_excitation, rep.p_excitation)
    assert base.parts == ("temporal", "spatial", "noise")


def test_a_part_scaled_by_its_windows_standard_errors(example2, tmp_path):
    scen, sim, mon, rep = example2
    a, b = scen.training
    by_window = make_monitor(scen.process, detector={"temporal": PartDetector(scale="window")})
    by_window.fit(sim.y[a:b], sim.u[a:b])
    again = by_window.score(sim.y[b:], sim.u[b:], t0=b)
    # The same windows and features; the temporal part's statistic divides by each window's standard errors.
    np.testing.assert_array_equal(again.features["temporal"], rep.features["temporal"])
    np.testing.assert_array_equal(again.p_spatial, rep.p_spatial)
    assert not np.array_equal(again.p_temporal, rep.p_temporal)
    assert by_window.detectors_["temporal"].model_.by_window
    back = MismatchMonitor.load(by_window.save(tmp_path / "se")[0])
    np.testing.assert_array_equal(back.score(sim.y[b:], sim.u[b:], t0=b).p_temporal, again.p_temporal)
    # The temporal summary's standard errors: the delta method for logit f, and the share's own.
    est = _estimate_at(by_window, sim, b)
    f = est.f
    np.testing.assert_allclose(TemporalFeatures().standard_errors(est, None),
                               [est.f_se / (f * (1 - f)), est.first_lag_share_se])


def _estimate_at(mon, sim, end):
    setup = mon._setup()
    return mon.identifier_.estimate(sim.y[end - 400:end], sim.u[end - 400:end], setup.nominal)


def test_the_window_scale_needs_standard_errors_and_single_windows(example2):
    scen, sim, _, _ = example2
    a, b = scen.training
    with pytest.raises(cdmpm.errors.ParameterError, match=r"detector\['spatial'\] has scale='window'.*covariates"):
        make_monitor(scen.process, detector={"spatial": PartDetector(scale="window")})._setup()
    with pytest.raises(cdmpm.errors.DataError, match="standard errors.*spatial part"):
        make_monitor(scen.process, features={"spatial": SpatialFeatures(kind="rescaled", given_temporal=False)},
                     detector={"spatial": PartDetector(scale="window")}).fit(sim.y[a:b], sim.u[a:b])
    with pytest.raises(cdmpm.errors.ParameterError, match="n_average > 1.*scale='training'"):
        make_monitor(scen.process, detector=PartDetector(scale="window"),
                     votes=VoteRule(n_average=2)).fit(sim.y[a:b], sim.u[a:b])


def test_the_window_statistics_from_the_core_are_numpys():
    """``features.output_variance`` and the recentring test read the core's column statistics; against the NumPy
    expressions they replaced (missing scans and bins, a bin mask), to rounding."""
    from cdmpm import _core
    from cdmpm.features import output_variance

    rng = np.random.default_rng(3)
    for trial in range(20):
        y = rng.standard_normal((int(rng.integers(2, 300)), int(rng.integers(1, 120)))) * 3.0 + 1.0
        if trial % 2:
            y[rng.random(y.shape) < 0.1] = np.nan
            y[:, rng.integers(0, y.shape[1])] = np.nan
        mask = None if trial % 3 else rng.random(y.shape[1]) > 0.3
        sel = y if mask is None else y[:, mask]
        counts = np.sum(~np.isnan(sel), axis=0)
        ok = counts >= 2
        want = float(np.mean(np.nanvar(sel[:, ok], axis=0, ddof=1))) if ok.any() else np.nan
        assert output_variance(y, mask) == pytest.approx(want, rel=1e-12, nan_ok=True)
        bins = np.ones(y.shape[1], bool) if mask is None else mask
        means, _, _, n = _core.column_stats(y, bins)
        sel = y[:, bins]
        finite = np.isfinite(sel)
        want_means = np.where(finite.sum(0) > 0, np.where(finite, sel, 0.0).sum(0) / np.maximum(finite.sum(0), 1),
                              0.0)
        np.testing.assert_allclose(means, want_means, rtol=1e-12, atol=1e-14)
        assert np.array_equal(cdmpm.windows.column_means(y), np.where(
            np.isfinite(y).sum(0) > 0, np.where(np.isfinite(y), y, 0.0).sum(0) / np.maximum(np.isfinite(y).sum(0), 1),
            0.0))  # row-major input: NumPy's bits
        assert n == int(np.sum(np.all(np.isfinite(y[:, bins]), axis=1)))
    with pytest.raises(cdmpm.DimensionError, match="two-dimensional"):
        output_variance(np.ones(5))


def test_the_spatial_summary_moves_smoothly_with_its_radius():
    """An integer radius sums the knots 0 .. r - 1 (twice each but the centre's); a fractional one weights the
    boundary knot by the fraction of it within the radius, so the sums move continuously with it."""
    from types import SimpleNamespace

    from cdmpm.features import spatial_summary

    c = np.linspace(1.0, 0.1, 30)
    est = SimpleNamespace(c=c)
    near, far = np.exp(spatial_summary(est, 6))
    assert near == pytest.approx(c[0] + 2 * c[1:6].sum(), rel=1e-15)
    assert far == pytest.approx(c[0] + 2 * c[1:12].sum(), rel=1e-15)
    near_half = np.exp(spatial_summary(est, 6.5)[0])
    assert near_half == pytest.approx(c[0] + 2 * c[1:6].sum() + c[6], rel=1e-15)  # half of 2 c_6
    sums = [np.exp(spatial_summary(est, r)[0]) for r in np.linspace(5.0, 7.0, 41)]
    assert np.all(np.diff(sums) > 0) and np.max(np.diff(sums)) < 2 * c[5] * 0.05 + 1e-12
    assert np.exp(spatial_summary(est, 100.0)[0]) == pytest.approx(c[0] + 2 * c[1:].sum(), rel=1e-15)
    from cdmpm.features import spatial_features

    with pytest.warns(DeprecationWarning, match="radius"):
        old = spatial_features(est, "summary", n_local=6)  # the keyword's name before 0.6
    np.testing.assert_array_equal(old, spatial_summary(est, 6))


def test_the_spatial_summarys_standard_errors_are_the_delta_method_at_any_radius():
    """``spatial_summary_se`` from the knot sums' covariance that a window keeps equals the delta method on the full
    covariance of the knots, at integer and fractional radii, the near and the far sum; NaN without it."""
    from types import SimpleNamespace

    from cdmpm.features import knot_sums_covariance, spatial_summary, spatial_summary_se

    rng = np.random.default_rng(3)
    p = 30
    c = np.linspace(1.0, 0.1, p)
    L = 0.01 * rng.standard_normal((p, p))
    cov = L @ L.T
    est = SimpleNamespace(c=c, knot_sums_cov=knot_sums_covariance(cov, p))
    for r in (0.5, 1.0, 2.0, 4.3, 6.0, 6.5, 14.99, 20.0, 40.0):
        se = spatial_summary_se(est, r)
        for i, rr in enumerate((r, 2 * r)):
            # The gradient of log(sum) by finite differences of spatial_summary itself.
            grad = np.array([(spatial_summary(SimpleNamespace(c=c + 1e-7 * np.eye(p)[j]), r)[i]
                              - spatial_summary(SimpleNamespace(c=c), r)[i]) / 1e-7 for j in range(p)])
            assert se[i] == pytest.approx(np.sqrt(grad @ cov @ grad), rel=1e-5), (r, rr)
    assert np.all(np.isnan(spatial_summary_se(SimpleNamespace(c=c, knot_sums_cov=knot_sums_covariance(None, p)), 6)))
    assert np.all(np.isnan(spatial_summary_se(SimpleNamespace(c=c, knot_sums_cov=np.zeros((0, 3))), 6)))


def test_the_spatial_summarys_standard_errors_match_its_spread_given_the_temporal_summary():
    """Over normal closed-loop windows (the grid's reference condition, spatially correlated noise), the spread of
    ``[log g_near, log g_far]`` left once ``[logit f, first-lag share]`` is regressed out is the windows' median
    standard error (measured 0.98-1.13 over the grid's conditions; here two seeds, 40 windows each)."""
    from cdmpm import grid
    from cdmpm.features import spatial_summary, spatial_summary_se, temporal_summary
    from cdmpm.windows import window_ends

    scen = scenarios.condition_grid()["reference"]["no_change"]
    ratios = []
    for seed in (0, 1):
        sim = scen.run(seed)
        mon = grid._monitor(scen)
        setup = mon._setup()
        a, b = scen.training
        ident = setup.identifier.fit(sim.y[a:b], sim.u[a:b], setup.nominal, window=setup.window, step=setup.step)
        r = setup.nominal.local_radius
        X, T, SE = [], [], []
        for e in window_ends(b + 400, setup.window, setup.step):
            est = ident.estimate(sim.y[e - setup.window:e], sim.u[e - setup.window:e], setup.nominal)
            X.append(spatial_summary(est, r))
            T.append(temporal_summary(est))
            SE.append(spatial_summary_se(est, r))
        X, T, SE = np.array(X), np.array(T), np.array(SE)
        assert np.all(np.isfinite(SE)) and np.all(SE > 0)
        D = np.column_stack([np.ones(len(T)), T])
        resid = X - D @ np.linalg.lstsq(D, X, rcond=None)[0]
        ratios.append(resid.std(axis=0, ddof=3) / np.median(SE, axis=0))
    ratio = np.mean(ratios, axis=0)
    assert np.all((0.75 < ratio) & (ratio < 1.35)), ratios


def test_the_response_radius_is_set_by_the_response_not_the_actuator_spacing():
    """1.5 half-widths at half maximum of the response, in whole bins: Example 2's response gives 6 bins, the
    same response on bins half as wide 12, a response 1.5 times wider 9; the 91-zone machine's narrower response
    (180 mm on 15 mm bins, 5.1 bins per zone, so twice the spacing is 10) gives 6."""
    from cdmpm.features import response_radius

    s = cdmpm.CDProcess.paper_example().spatial
    bw = cdmpm.CDProcess.paper_example().bin_width
    assert response_radius([s.as_array()], bw, 30) == 6.0
    assert response_radius([s.as_array()], bw / 2, 60) == 12.0
    assert response_radius([s.replace(width=s.width * 1.5).as_array()], bw, 30) == 9.0
    narrow = cdmpm.SpatialParams(s.gain, 180.0, s.divergence, s.attenuation)
    assert response_radius([narrow.as_array()], 15.0, 30) == 6.0
    # The median of the windows' fits; rows that are not finite are left out; none at all gives NaN.
    rows = np.array([s.as_array(), s.replace(width=s.width * 1.5).as_array(), s.as_array(), np.full(4, np.nan)])
    assert response_radius(rows, bw, 30) == 6.0
    assert np.isnan(response_radius(np.full((3, 4), np.nan), bw, 30))


def test_a_format_6_monitor_keeps_the_noise_prior_and_the_taper_it_was_fitted_with(example2, tmp_path):
    """Format 6 identified its windows with the noise model's prior and tapered the covariates over 2.5-3.5
    training spreads; it loads with both and scores the same bits. A monitor saved now keeps 0.7's defaults."""
    scen, sim, mon, _ = example2
    assert mon.identifier_.noise_prior is False and mon.detectors_["spatial"].covariate_taper == (2.0, 3.0)
    back = MismatchMonitor.load(mon.save(tmp_path / "new")[0].with_suffix(""))
    assert back.identifier_.noise_prior is False and back.detectors_["spatial"].covariate_taper == (2.0, 3.0)
    a, b = scen.training
    old = make_monitor(scen.process, identifier=WindowIdentifier(noise_prior=True),
                       detector=PartDetector(covariate_taper=(2.5, 3.5))).fit(sim.y[a:a + 1600], sim.u[a:a + 1600])
    want = old.score(sim.y[5600:6800], sim.u[5600:6800])
    js, _ = old.save(tmp_path / "m")
    doc = json.loads(js.read_text())
    del doc["identifier"]["params"]["noise_prior"]
    for params in doc["params"]["detector"].values():
        del params["covariate_taper"]
    doc["version"] = 6
    js.write_text(json.dumps(doc))
    loaded = MismatchMonitor.load(tmp_path / "m")
    assert loaded.identifier_.noise_prior is True and loaded.identifier.noise_prior is True
    assert all(d.covariate_taper == (2.5, 3.5) for d in loaded.detectors_.values())
    got = loaded.score(sim.y[5600:6800], sim.u[5600:6800])
    for name in ("p_temporal", "p_spatial", "p_noise", "verdict"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_the_identifier_learns_the_training_shape_and_a_format_7_file_keeps_zero_mean_priors(example2, tmp_path):
    """``shape_prior="training"`` (default) learns the training period's response shape (close to the plant's),
    saves it, and every window's knots are identified with it; a given shape is used as given; a file of format 7
    or earlier loads with ``"none"``, the zero-mean priors it was fitted with, and scores the same bits."""
    scen, sim, mon, _ = example2
    shape = mon.identifier_.shape_prior_
    knots = scen.process.knots
    assert shape.shape == (mon.identifier_.p,) and np.linalg.norm(shape) == pytest.approx(1.0)
    assert shape @ knots / np.linalg.norm(knots) >= 0.98
    back = MismatchMonitor.load(mon.save(tmp_path / "new")[0].with_suffix(""))
    np.testing.assert_array_equal(back.identifier_.shape_prior_, shape)
    assert back.identifier_.shape_prior == "training"
    a, b = scen.training
    given = WindowIdentifier(shape_prior=2.0 * knots)
    mg = make_monitor(scen.process, identifier=given).fit(sim.y[a:a + 1600], sim.u[a:a + 1600])
    np.testing.assert_array_equal(mg.identifier_.shape_prior_, 2.0 * knots)
    back = MismatchMonitor.load(mg.save(tmp_path / "given")[0].with_suffix(""))
    np.testing.assert_array_equal(back.identifier.shape_prior, 2.0 * knots)
    old = make_monitor(scen.process, identifier=WindowIdentifier(shape_prior="none")).fit(
        sim.y[a:a + 1600], sim.u[a:a + 1600])
    assert old.identifier_.shape_prior_ is None
    want = old.score(sim.y[5600:6800], sim.u[5600:6800])
    js, _ = old.save(tmp_path / "m")
    doc = json.loads(js.read_text())
    del doc["identifier"]["params"]["shape_prior"]
    doc["version"] = 7
    js.write_text(json.dumps(doc))
    loaded = MismatchMonitor.load(tmp_path / "m")
    assert loaded.identifier_.shape_prior == "none" and loaded.identifier_.shape_prior_ is None
    got = loaded.score(sim.y[5600:6800], sim.u[5600:6800])
    for name in ("p_temporal", "p_spatial", "p_noise", "verdict"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    for bad, error in ((np.ones(3), cdmpm.DimensionError), (np.zeros(30), cdmpm.ParameterError),
                       ("mean", cdmpm.ParameterError)):
        with pytest.raises(error, match="shape_prior"):
            make_monitor(scen.process, identifier=WindowIdentifier(shape_prior=bad)).fit(sim.y[:800], sim.u[:800])


def test_the_monitor_fits_its_spatial_radius_and_a_format_5_file_keeps_the_zone_rule(example2, tmp_path):
    """``local_radius="response"`` (default) is fitted from the training windows' response and saved; a number is
    used as given; a file of format 5 or earlier loads with ``"zones"``, the actuator-spacing rule it was fitted
    with."""
    scen, sim, mon, _ = example2
    assert mon.local_radius == "response" and mon.local_radius_ == 6.0  # Example 2: as the zone rule
    js, _ = mon.save(tmp_path / "m")
    back = MismatchMonitor.load(tmp_path / "m")
    assert back.local_radius == "response" and back.local_radius_ == mon.local_radius_
    assert back._setup().nominal.local_radius == 6.0
    doc = json.loads(js.read_text())
    del doc["params"]["local_radius"], doc["fitted"]["local_radius"]
    doc["version"] = 5
    js.write_text(json.dumps(doc))
    old = MismatchMonitor.load(tmp_path / "m")
    assert old.local_radius == "zones" and old.local_radius_ == 6.0
    a, b = scen.training
    fixed = make_monitor(scen.process, local_radius=4.5).fit(sim.y[a:b], sim.u[a:b])
    assert fixed.local_radius_ == 4.5 and fixed.detectors_["spatial"].model_.mean[0] < mon.detectors_[
        "spatial"].model_.mean[0]  # a smaller radius sums fewer knots of the main lobe
    # The detectors read features at the radius they were fitted with until the monitor is fitted again.
    fixed.set_params(local_radius="zones")
    assert fixed._setup().nominal.local_radius == 4.5
    assert fixed.fit(sim.y[a:b], sim.u[a:b]).local_radius_ == 6.0
    for bad, exc in (("wide", cdmpm.errors.ParameterError), (0, cdmpm.errors.ParameterError), (None, TypeError)):
        with pytest.raises(exc, match="local_radius"):
            make_monitor(scen.process, local_radius=bad).fit(sim.y[a:b], sim.u[a:b])


def test_the_share_prefilter_is_saved_and_a_format_9_file_keeps_the_arx_filter(example2, tmp_path):
    """``WindowIdentifier(share_prefilter=)`` is saved and loaded (default ``"refit"``); a file of format 9 or
    earlier names none and loads with ``"arx"``, the filter its windows were identified with, and scores the same
    bits as a monitor fitted with ``"arx"``; a bad value is refused, naming it."""
    scen, sim, mon, _ = example2
    assert mon.identifier_.share_prefilter == "refit"
    a, _ = scen.training
    back = MismatchMonitor.load(mon.save(tmp_path / "refit")[0].with_suffix(""))
    assert back.identifier_.share_prefilter == "refit"
    old = make_monitor(scen.process, identifier=WindowIdentifier(share_prefilter="arx")).fit(
        sim.y[a:a + 1600], sim.u[a:a + 1600])
    want = old.score(sim.y[5600:6800], sim.u[5600:6800])
    js, _ = old.save(tmp_path / "m")
    doc = json.loads(js.read_text())
    assert doc["identifier"]["params"]["share_prefilter"] == "arx"
    del doc["identifier"]["params"]["share_prefilter"]
    doc["version"] = 9
    js.write_text(json.dumps(doc))
    loaded = MismatchMonitor.load(tmp_path / "m")
    assert loaded.identifier_.share_prefilter == "arx"
    got = loaded.score(sim.y[5600:6800], sim.u[5600:6800])
    for name in ("p_temporal", "p_spatial", "p_noise", "verdict"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    # The default's windows read another share than the ARX filter's (the same data, the same monitor else).
    refit = make_monitor(scen.process).fit(sim.y[a:a + 1600], sim.u[a:a + 1600])
    assert not np.array_equal(refit.score(sim.y[5600:6800], sim.u[5600:6800]).p_temporal, want.p_temporal)
    with pytest.raises(cdmpm.ParameterError, match="share_prefilter"):
        make_monitor(scen.process, identifier=WindowIdentifier(share_prefilter="ar")).fit(sim.y[:800], sim.u[:800])


def test_the_process_parts_pool_their_windows_errors_and_a_format_8_file_keeps_the_training_scale(example2, tmp_path):
    """``PartDetector(scale="auto")`` (default) pools the training spread with the windows' own standard errors
    where the part has them (temporal and spatial: a finite ``error_ratio``) and not where it has none (noise); the
    choice is saved; ``scale="pooled"`` on a part without standard errors is refused, naming it; a file of format
    8 or earlier that names no scale loads with ``"training"`` and scores the same bits."""
    scen, sim, mon, _ = example2
    cal = mon.calibration_
    for part in ("temporal", "spatial"):
        assert np.isfinite(cal[part].error_ratio) and 0.2 < cal[part].error_ratio < 5.0, part
    assert np.isnan(cal["noise"].error_ratio)
    back = MismatchMonitor.load(mon.save(tmp_path / "new")[0].with_suffix(""))
    assert back.calibration_["temporal"].error_ratio == cal["temporal"].error_ratio
    assert back.calibration_["spatial"].error_ratio == cal["spatial"].error_ratio
    a, b = scen.training
    with pytest.raises(cdmpm.DataError, match=r"detector\['noise'\] has scale='pooled'"):
        make_monitor(scen.process, detector={"noise": PartDetector(scale="pooled")}).fit(sim.y[a:b], sim.u[a:b])
    # The spatial part's other feature kinds give no standard errors either.
    with pytest.raises(cdmpm.DataError, match=r"detector\['spatial'\] has scale='pooled'"):
        make_monitor(scen.process, detector={"spatial": PartDetector(scale="pooled")},
                     features={"spatial": SpatialFeatures(kind="rescaled")}).fit(sim.y[a:b], sim.u[a:b])
    old = make_monitor(scen.process, detector=PartDetector(scale="training")).fit(sim.y[a:b], sim.u[a:b])
    assert all(np.isnan(c.error_ratio) for c in old.calibration_.values())
    want = old.score(sim.y[5600:6800], sim.u[5600:6800])
    js, _ = old.save(tmp_path / "m")
    doc = json.loads(js.read_text())
    for params in doc["params"]["detector"].values():
        del params["scale"]
    for c in doc["fitted"]["calibration"].values():
        del c["error_ratio"]
    doc["version"] = 8
    js.write_text(json.dumps(doc))
    loaded = MismatchMonitor.load(tmp_path / "m")
    assert all(d.scale == "training" for d in loaded.detectors_.values())
    got = loaded.score(sim.y[5600:6800], sim.u[5600:6800])
    for name in ("p_temporal", "p_spatial", "p_noise", "verdict"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
