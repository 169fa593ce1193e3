"""The mapping error: the plant's changes, the per-window estimate (cdmpm.alignment) and the fourth monitor part."""

import cdmpm
import numpy as np
import pytest
from cdmpm import MismatchMonitor, PlantChange
from cdmpm.alignment import AlignmentFeatures, AlignmentProblem, estimate_alignment
from cdmpm.errors import ParameterError
from cdmpm.features import WindowEstimate
from cdmpm.model import mapped_centres

PROC = cdmpm.CDProcess.paper_example()


def _identify(sim, proc=PROC, n=400, **kw):
    return cdmpm.identify(sim.y[-n:], sim.u[-n:], centres=proc.centres, bin_width=proc.bin_width,
                          delay=proc.delay, alignment=True, **kw)


# -- the plant -----------------------------------------------------------------------------------------------------


def test_mapped_centres_shift_and_stretch_about_the_sheet_centre():
    c = np.array([1.0, 4.0, 7.0, 10.0])
    np.testing.assert_allclose(mapped_centres(c, 0.5, 0.0), c + 0.5)
    # The middle (5.5) stays, the edges move by delta1 * half span (4.5 bins).
    np.testing.assert_allclose(mapped_centres(c, 0.0, -0.02), 5.5 + 0.98 * (c - 5.5))


@pytest.mark.parametrize("kwargs, message", [
    ({"parameter": "wander", "start": 0, "value": 1.0}, "needs period"),
    ({"parameter": "delta0", "start": 0, "value": 1.0, "period": 100}, "period is for 'wander' only"),
    ({"parameter": "delta0", "start": 0, "factor": 2.0}, "not factor"),
    ({"parameter": "delta1", "start": 0, "value": 0.7}, "fraction in"),
    ({"parameter": "wander", "start": 0, "value": 1.0, "period": 1}, "PlantChange.period"),
])
def test_mapping_changes_refuse_bad_arguments_by_name(kwargs, message):
    with pytest.raises(ParameterError, match=message):
        PlantChange(**kwargs)


def test_mapping_timeline_steps_ramps_and_wander():
    changes = [PlantChange("delta0", 10, value=1.0, ramp=10), PlantChange("delta1", 5, value=-0.01),
               PlantChange("wander", 40, value=0.5, period=20)]
    sim = cdmpm.simulate(PROC, 80, controller=None, changes=changes, seed=1)
    d0, d1 = sim.plant.delta0, sim.plant.delta1
    assert d0[9] == 0.0 and d0[15] == pytest.approx(0.5) and d0[20] == 1.0
    assert d1[4] == 0.0 and np.all(d1[5:] == -0.01)
    np.testing.assert_allclose(d0[45], 1.0 + 0.5 * np.sin(2 * np.pi * 5 / 20))
    assert PlantChange("wander", 0, value=1.0, period=9).part == "alignment"
    assert PlantChange.from_dict(changes[2].to_dict()) == changes[2]
    true = sim.plant.process_at(PROC, 30)
    np.testing.assert_allclose(true.centres, mapped_centres(PROC.centres, 1.0, -0.01))


def test_a_mapping_error_is_the_plant_with_moved_centres():
    # Open loop, one seed: a shift from t = 0 gives exactly the output of the plant whose centres moved.
    moved = PROC.replace(centres=mapped_centres(PROC.centres, 0.7, 0.01))
    a = cdmpm.simulate(PROC, 50, controller=None, seed=3,
                       changes=[PlantChange("delta0", 0, value=0.7), PlantChange("delta1", 0, value=0.01)])
    b = cdmpm.simulate(moved, 50, controller=None, seed=3)
    np.testing.assert_allclose(a.y, b.y, rtol=0, atol=1e-12)


def test_the_controller_keeps_the_nominal_centres():
    sim = cdmpm.simulate(PROC, 30, changes=[PlantChange("delta0", 0, value=1.0)], seed=0)
    np.testing.assert_array_equal(sim.centres, PROC.centres)
    np.testing.assert_array_equal(sim.process.centres, PROC.centres)


# -- the estimate --------------------------------------------------------------------------------------------------


def _window_problem(sim, proc=PROC):
    """The pieces identify() builds, for tests of the criterion itself."""
    import importlib

    ident = importlib.import_module("cdmpm.identify")
    y, u = sim.y[-400:], sim.u[-400:]
    win, un, bins, _, _, yn = ident._window_for(y, u, proc.centres, proc.p, proc.delay, 20, 50, None, True, "rust")
    from cdmpm.model import spatial_knots

    c0 = spatial_knots(ident._default_init(proc.centres, proc.bin_width, proc.p), proc.bin_width, proc.p)
    als = ident._alternate_core(win, c0, 20, 5, 1e-6, "kernel")  # as identify() runs it
    prob = AlignmentProblem(yn, un, als["a"], als["b"], proc.delay, win.usable_times, bins, proc.centres, proc.p,
                            als["P3"])
    return win, als, prob


def test_the_cores_criterion_is_the_numpy_oracles():
    """backend="rust" (``cdmpm_core::mapping``) against this module's NumPy: the products, the criterion with its
    derivatives at a shifted and stretched mapping, and step 3's normal equations (the core's linear basis at the
    moved centres), each to rounding; and the whole estimate, within a thousandth of its standard error."""
    sim = cdmpm.simulate(PROC, 500, controller=None, seed=2, changes=[PlantChange("delta0", 0, value=0.4)])
    win, als, prob = _window_problem(sim)
    y, u = sim.y[-400:], sim.u[-400:]
    import importlib

    ident = importlib.import_module("cdmpm.identify")
    _, un, bins, _, _, yn = ident._window_for(y, u, PROC.centres, PROC.p, PROC.delay, 20, 50, None, True, "rust")
    ref = AlignmentProblem(yn, un, als["a"], als["b"], PROC.delay, win.usable_times, bins, PROC.centres, PROC.p,
                           als["P3"], backend="numpy")
    for got, want in ((prob.Z, ref.Z), (prob.C, ref.C)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * np.abs(want).max())
    assert prob.yy == pytest.approx(ref.yy, rel=1e-12)
    theta, c = np.array([0.3, -0.45]), als["c"] * 1.01
    for got, want in zip(prob.loss(theta, c, derivatives=True), ref.loss(theta, c, derivatives=True)):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
    assert prob.loss(theta, c) == pytest.approx(ref.loss(theta, c), rel=1e-12)
    for got, want in zip(prob._step3(theta), ref._step3(theta)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    kw = dict(s2=float(als["s2"]), max_shift=3.0, max_edge_shift=3.0)
    est, est_ref = estimate_alignment(prob, als["c"], **kw), estimate_alignment(ref, als["c"], **kw)
    assert est.delta0 == pytest.approx(est_ref.delta0, abs=1e-3 * est_ref.delta0_se)
    assert est.edge_shift == pytest.approx(est_ref.edge_shift, abs=1e-3 * est_ref.delta1_se * prob.half_span)
    assert est.delta0_se == pytest.approx(est_ref.delta0_se, rel=1e-6)
    with pytest.raises(cdmpm.ParameterError, match="backend"):
        AlignmentProblem(yn, un, als["a"], als["b"], PROC.delay, win.usable_times, bins, PROC.centres, PROC.p,
                         als["P3"], backend="fortran")
    # The core's functions refuse what they cannot use by name, never a panic.
    from cdmpm import _core

    times = np.asarray(win.usable_times, dtype=np.int64)
    args = (np.nan_to_num(yn), np.nan_to_num(un), als["a"], als["b"], PROC.delay)
    with pytest.raises(cdmpm.ParameterError, match="times"):
        _core.mapping_products(*args, np.concatenate([[-1], times]), bins)
    with pytest.raises(cdmpm.ParameterError, match="times"):
        _core.mapping_products(*args, np.concatenate([times, [yn.shape[0]]]), bins)
    with pytest.raises(cdmpm.DimensionError, match="Z"):
        _core.mapping_loss(prob.bins, PROC.centres, prob._lever, c, prob.Z[:-1], prob.C, prob.yy, prob.penalty)


def test_the_criterion_at_the_nominal_mapping_is_the_identifications_loss():
    # Integer distances: the cubic basis equals the linear one at delta = 0, so the actuator-space criterion must
    # reproduce the core's sum of squared residuals.
    sim = cdmpm.simulate(PROC, 500, controller=None, seed=2)
    win, als, prob = _window_problem(sim)
    c = als["c"]
    F = prob.loss(np.zeros(2), c)
    assert F - c @ als["P3"] @ c == pytest.approx(win.loss(als["a"], als["b"], c), rel=1e-9)


def test_the_criterions_gradient_matches_finite_differences():
    sim = cdmpm.simulate(PROC, 500, controller=None, seed=2,
                         changes=[PlantChange("delta0", 0, value=0.4)])
    _, als, prob = _window_problem(sim)
    theta, c = np.array([0.3, 0.2]), als["c"] * 1.01
    _, grad, _, _ = prob.loss(theta, c, derivatives=True)
    h = 1e-5
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (prob.loss(theta + e, c) - prob.loss(theta - e, c)) / (2 * h)
        assert grad[k] == pytest.approx(fd, rel=1e-4)
    for k in (0, 3, 10):
        e = np.zeros(c.size)
        e[k] = h
        fd = (prob.loss(theta, c + e) - prob.loss(theta, c - e)) / (2 * h)
        assert grad[2 + k] == pytest.approx(fd, rel=1e-4, abs=1e-6 * abs(grad).max())


@pytest.mark.parametrize("d0, d1", [(1.0, 0.0), (-0.6, 0.0), (0.0, -0.02), (0.5, 0.01), (0.0, 0.0)])
def test_the_estimate_recovers_a_known_mapping_in_open_loop(d0, d1):
    sim = cdmpm.simulate(PROC, 400, controller=None, warmup=200, seed=4,
                         changes=[PlantChange("delta0", 0, value=d0), PlantChange("delta1", 0, value=d1)])
    al = _identify(sim).alignment
    assert al.delta0 == pytest.approx(d0, abs=0.05) and al.delta1 == pytest.approx(d1, abs=0.001)
    # Standard errors: small in open loop, and the errors within 4 of them.
    assert 0 < al.delta0_se < 0.05 and 0 < al.delta1_se < 1e-3
    assert abs(al.delta0 - d0) < 4 * al.delta0_se + 0.01 and abs(al.delta1 - d1) < 4 * al.delta1_se + 1e-4
    assert not al.at_bound and al.c.shape == al.c_als.shape == (PROC.p,)


def test_the_estimate_recovers_a_shift_in_closed_loop_within_its_error():
    # Routine closed-loop windows (Table 2 MPC): the shift's standard error is about 0.2 bin per 400 scans.
    z, est = [], []
    for seed in range(4):
        sim = cdmpm.simulate(PROC, 400, warmup=200, seed=seed, changes=[PlantChange("delta0", 0, value=1.0)])
        al = _identify(sim).alignment
        assert 0.05 < al.delta0_se < 0.5
        z.append((al.delta0 - 1.0) / al.delta0_se)
        est.append(al.delta0)
    assert abs(np.median(est) - 1.0) < 0.35 and np.max(np.abs(z)) < 4, (est, z)


def test_non_integer_mapping_of_a_real_machine():
    # 466 bins of 15 mm, 91 zones of 78 mm, the sheet 1.5 % narrower at the scanner: the centres fall between
    # bins, and an extra shift of 1 bin with 0.5 % more shrinkage is recovered.
    centres = cdmpm.zone_centres(91, 78.0, 15.0, shrinkage=0.015)
    proc = cdmpm.CDProcess(n_bins=466, centres=centres, bin_width=15.0, spatial=cdmpm.SpatialParams(0.4, 180.0, 0.1,
                                                                                                    1.5),
                           pole=PROC.pole, delay=2, p=30, noise=cdmpm.NoiseModel.white(0.01))
    sim = cdmpm.simulate(proc, 400, controller=None, warmup=100, seed=5,
                         changes=[PlantChange("delta0", 0, value=1.0), PlantChange("delta1", 0, value=-0.005)])
    al = _identify(sim, proc).alignment
    assert al.delta0 == pytest.approx(1.0, abs=0.1) and al.delta1 == pytest.approx(-0.005, abs=0.001)


def test_identify_refuses_a_non_boolean_alignment():
    sim = cdmpm.simulate(PROC, 200, controller=None, seed=0)
    with pytest.raises(TypeError, match="alignment"):
        cdmpm.identify(sim.y, sim.u, centres=PROC.centres, bin_width=PROC.bin_width, alignment="yes")
    res = cdmpm.identify(sim.y, sim.u, centres=PROC.centres, bin_width=PROC.bin_width)
    assert res.alignment is None


def test_window_estimates_keep_the_mapping_and_read_old_records():
    sim = cdmpm.simulate(PROC, 400, controller=None, warmup=200, seed=6, changes=[PlantChange("delta0", 0, value=1)])
    est = WindowEstimate.from_result(_identify(sim))
    assert est.has_alignment and est.alignment[0] == pytest.approx(1.0, abs=0.05)
    shaped = est.shape_at_mapping()
    np.testing.assert_array_equal(shaped.c, est.alignment_c)
    # Fitted with the true mapping, the knots keep the peak that the nominal mapping smears out.
    assert shaped.c[0] > est.c[0]
    arrays = WindowEstimate.stack([est, WindowEstimate.missing(20, 50, PROC.p, 2)])
    back = WindowEstimate.unstack(arrays)
    np.testing.assert_array_equal(back[0].alignment, est.alignment)
    old = {k: v for k, v in arrays.items() if not k.startswith("alignment")}
    assert not WindowEstimate.unstack(old)[0].has_alignment


# -- the fourth part -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_runs():
    """Closed loop, rho = 0.3: 2000 normal scans to train on, then a step change at 2000 scored over 1600 scans.

    The shift is 1.5 bins: with 2000 training scans (17 overlapping windows) the calibrated threshold is wide,
    and the grid's 1-bin case (4000 training scans, 20 seeds) is measured in docs/alignment.md."""
    noise = cdmpm.scenarios.scenario_matrix()["no_change"].noise
    proc = PROC.replace(noise=noise)
    runs = {}
    for name, change in (("shift", PlantChange("delta0", 2000, value=1.5)),
                         ("width", PlantChange("width", 2000, factor=1.5))):
        runs[name] = cdmpm.simulate(proc, 3600, warmup=200, seed=11, changes=[change])
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=2,
                          features={"alignment": AlignmentFeatures()})
    # The noise and the input before 2000 are the same in both runs (one seed): train once.
    mon.fit(runs["shift"].y[:2000], runs["shift"].u[:2000])
    return mon, runs


def test_the_part_alarms_on_a_shift_and_not_on_a_width_change(short_runs, tmp_path):
    mon, runs = short_runs
    rep = {name: mon.score(sim.y[2000:], sim.u[2000:], t0=2000) for name, sim in runs.items()}
    settled = rep["shift"].end - 400 >= 2000 + 400  # windows after the change and a full vote
    assert rep["shift"].parts == ("temporal", "spatial", "noise", "alignment")
    assert rep["shift"].alarm_alignment[settled].mean() >= 0.8
    assert np.all(rep["shift"].verdict[settled] != "normal")
    assert "alignment" in set(rep["shift"].verdict[settled])
    assert not rep["width"].alarm_alignment.any()
    assert not any("alignment" in v for v in rep["width"].verdict)
    np.testing.assert_allclose(np.median(rep["shift"].delta0[settled]), 1.5, atol=0.4)
    # Save and load: the part, its detector and the identifier's settings come back.
    back = MismatchMonitor.load(mon.save(tmp_path / "mon")[0])
    again = back.score(runs["shift"].y[2000:], runs["shift"].u[2000:], t0=2000)
    np.testing.assert_array_equal(again.p_alignment, rep["shift"].p_alignment)
    assert {"p_alignment", "s_alignment", "alarm_alignment", "delta0"} <= set(again.columns)


def test_the_three_parts_score_as_without_the_fourth_when_the_shape_is_nominal(short_runs):
    mon, runs = short_runs
    sim = runs["width"]
    kw = dict(centres=PROC.centres, bin_width=PROC.bin_width, delay=2)
    three = MismatchMonitor(**kw).fit(sim.y[:2000], sim.u[:2000])
    four = MismatchMonitor(**kw, identifier=cdmpm.WindowIdentifier(shape_at_mapping=False),
                           features={"alignment": AlignmentFeatures()}).fit(sim.y[:2000], sim.u[:2000])
    a, b = three.score(sim.y[2000:2800], sim.u[2000:2800]), four.score(sim.y[2000:2800], sim.u[2000:2800])
    for part in ("temporal", "spatial", "noise"):
        np.testing.assert_array_equal(a.p[part], b.p[part])
    assert np.all(np.isnan(a.delta0)) and np.all(np.isfinite(b.delta0))


# -- a longer span for the mapping estimate -------------------------------------------------------------------------


def test_a_longer_span_narrows_the_mapping_and_leaves_the_window_alone():
    sim = cdmpm.simulate(PROC, 800, controller=None, warmup=200, seed=7, changes=[PlantChange("delta0", 0, value=1)])
    kw = dict(centres=PROC.centres, bin_width=PROC.bin_width, delay=PROC.delay, alignment=True)
    own = cdmpm.identify(sim.y[400:], sim.u[400:], **kw)
    longer = cdmpm.identify(sim.y[400:], sim.u[400:], alignment_history=(sim.y[:400], sim.u[:400]), **kw)
    # Twice the scans: the standard error about 1/sqrt(2) of the window's, the estimate within it of the truth.
    assert longer.alignment.delta0_se == pytest.approx(own.alignment.delta0_se / np.sqrt(2), rel=0.15)
    assert abs(longer.alignment.delta0 - 1.0) < 4 * longer.alignment.delta0_se + 0.01
    # Every other estimate is the window's, bit for bit; no history is the window alone.
    np.testing.assert_array_equal(longer.c, own.c)
    assert longer.f == own.f
    empty = cdmpm.identify(sim.y[400:], sim.u[400:], alignment_history=(sim.y[:0], sim.u[:0]), **kw)
    assert empty.alignment.delta0 == own.alignment.delta0


def test_the_longer_span_refuses_bad_history_by_name():
    sim = cdmpm.simulate(PROC, 500, controller=None, seed=1)
    kw = dict(centres=PROC.centres, bin_width=PROC.bin_width, delay=PROC.delay)
    y, u = sim.y[100:], sim.u[100:]
    with pytest.raises(ParameterError, match="alignment_history.*alignment=True"):
        cdmpm.identify(y, u, alignment_history=(sim.y[:100], sim.u[:100]), **kw)
    with pytest.raises(cdmpm.errors.DimensionError, match="alignment_history"):
        cdmpm.identify(y, u, alignment=True, alignment_history=(sim.y[:100, :-1], sim.u[:100]), **kw)
    with pytest.raises(cdmpm.errors.DimensionError, match="alignment_history"):
        cdmpm.identify(y, u, alignment=True, alignment_history=(sim.y[:100], sim.u[:99]), **kw)
    with pytest.raises(ParameterError, match="alignment_history must be a pair"):
        cdmpm.identify(y, u, alignment=True, alignment_history=sim.y[:100], **kw)


@pytest.fixture(scope="module")
def long_span_monitor():
    """A monitor whose mapping reads 800 scans, fitted on 2000 normal closed-loop scans, and a run to score."""
    noise = cdmpm.scenarios.scenario_matrix()["no_change"].noise
    proc = PROC.replace(noise=noise)
    sim = cdmpm.simulate(proc, 3400, warmup=200, seed=12, changes=[PlantChange("delta0", 2000, value=1.5)])
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=2, n_jobs=1,
                          identifier=cdmpm.WindowIdentifier(alignment_window=800),
                          features={"alignment": AlignmentFeatures()}).fit(sim.y[:2000], sim.u[:2000])
    return mon, sim


def test_windows_without_the_longer_span_do_not_vote(long_span_monitor):
    mon, sim = long_span_monitor
    rep = mon.score(sim.y[2000:], sim.u[2000:], t0=2000)
    early = rep.end - 2000 < 800
    assert np.all(np.isnan(rep.delta0[early])) and np.all(np.isnan(rep.p_alignment[early]))
    assert np.all(np.isfinite(rep.delta0[~early]))
    # The other parts score every window, and read the window's own (nominal) knots.
    assert np.all(np.isfinite(rep.p_spatial))
    train = mon.training_report_
    assert np.isnan(train.delta0[:4]).all() and np.isfinite(train.delta0[4:]).all()
    # The part's windows correlate over 800 scans: fewer independent ones than the window's parts see.
    assert mon.calibration_["spatial"].n_effective == pytest.approx(len(train.end) * 100 / 400)
    assert mon.calibration_["alignment"].n_effective < mon.calibration_["spatial"].n_effective / 2


def test_a_longer_span_streams_and_resumes_bit_for_bit(long_span_monitor, tmp_path):
    mon, sim = long_span_monitor
    y, u = sim.y[2000:], sim.u[2000:]
    whole = mon.score(y, u, t0=2000)
    mon.reset(t0=2000)
    rng = np.random.default_rng(3)
    parts, i = [], 0
    while i < 900:
        k = int(rng.integers(1, 300))
        parts.append(mon.update(y[i:i + k], u[i:i + k]))
        i += k
    assert mon.state_.y.shape[0] == 799  # the span less one, not the window
    back = MismatchMonitor.load(mon.save(tmp_path / "mid")[0])
    parts.append(back.update(y[i:], u[i:]))
    streamed = cdmpm.MonitorReport.concat(parts)
    for col in ("p_alignment", "delta0", "p_spatial", "s_alignment"):
        np.testing.assert_array_equal(getattr(streamed, col), getattr(whole, col))


def test_the_longer_span_is_checked_by_name():
    kw = dict(centres=PROC.centres, bin_width=PROC.bin_width)
    y, u = np.zeros((800, PROC.n_bins)), np.zeros((800, PROC.n_actuators))
    with pytest.raises(ParameterError, match="alignment_window"):
        MismatchMonitor(**kw, identifier=cdmpm.WindowIdentifier(alignment_window=300),
                        features={"alignment": AlignmentFeatures()}).fit(y, u)
    with pytest.raises(TypeError, match="alignment_window"):
        MismatchMonitor(**kw, identifier=cdmpm.WindowIdentifier(alignment_window=800.5)).fit(y, u)


def test_monitor_errors_name_the_setting():
    kw = dict(centres=PROC.centres, bin_width=PROC.bin_width)
    y = np.zeros((800, PROC.n_bins))
    u = np.zeros((800, PROC.n_actuators))
    with pytest.raises(ParameterError, match="alignment features kind"):
        MismatchMonitor(**kw, features={"alignment": AlignmentFeatures(kind="x")}).fit(y, u)
    with pytest.raises(ParameterError, match="alignment=False"):
        MismatchMonitor(**kw, identifier=cdmpm.WindowIdentifier(alignment=False),
                        features={"alignment": AlignmentFeatures()}).fit(y, u)
    with pytest.raises(ParameterError, match="alignment must be None, True or False"):
        MismatchMonitor(**kw, identifier=cdmpm.WindowIdentifier(alignment="on")).fit(y, u)


def test_the_command_line_and_the_grid_tables_know_the_part():
    from cdmpm import cli, grid

    args = cli.build_parser().parse_args(["monitor", "--train", "a.npz", "--data", "b.npz", "--alignment"])
    assert args.alignment and isinstance(cli._alignment_part(args)["alignment"], AlignmentFeatures)
    assert cli._alignment_part(cli.build_parser().parse_args(["study"])) is None
    # The grid's measures count the alignment part as a process part.
    part = lambda changed, pre, post: {"changed": changed, "alarm_pre": pre, "alarm_post": post,  # noqa: E731
                                       "delay": 100 if post else None}
    r = {"parts": {"temporal": part(False, 0.0, 0.0), "spatial": part(False, 0.0, 0.1),
                   "noise": part(False, 0.0, 0.0), "alignment": part(True, 0.02, 0.9)}, "ramp": 0}
    m = grid._measures([r])
    assert m["false_process"] == 0.02 and m["detected"] == 0.9 and m["wrong_part"] == 0.1


def test_a_cached_grid_run_keeps_its_identifier_settings(tmp_path):
    from cdmpm import grid

    ident = cdmpm.WindowIdentifier(alignment=True)
    ident.offsets_ = None
    rows = [{"estimate": WindowEstimate.missing(20, 50, PROC.p, 2), "variance": 1.0}]
    record = {"train_end": np.array([400]), "score_end": np.array([500]), "train_rows": rows, "score_rows": rows,
              "identifier": ident}
    grid.save_record(tmp_path / "run.npz", record, identify_options={"alignment": True})
    back = grid.load_record(tmp_path / "run.npz", identify_options={"alignment": True})
    # A case identified later from these reused windows must estimate the mapping as this run did.
    assert back["identifier"].alignment is True
    with pytest.raises(ValueError, match="other settings"):
        grid.load_record(tmp_path / "run.npz")
