"""Detectors and their calibration (cdmpm.detectors): the statistic, the vote model, and false-alarm rates that
hold on new data drawn like the training windows."""

import io

import numpy as np
import pytest
from cdmpm.detectors import GaussianModel, OneClassModel, calibrate, window_correlation, window_rate
from cdmpm.errors import DataError, ParameterError
from scipy import stats


def test_gaussian_statistic_is_the_shrunk_mahalanobis_distance():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((40, 3)) @ np.array([[1.0, 0.5, 0.0], [0.0, 2.0, 0.3], [0.0, 0.0, 0.1]]) + 5.0
    model = GaussianModel.fit(X, shrinkage=0.3)
    Z = (X - X.mean(0)) / X.std(0, ddof=1)
    S = 0.7 * np.corrcoef(X.T) + 0.3 * np.eye(3)
    x = rng.standard_normal((5, 3))
    z = (x - X.mean(0)) / X.std(0, ddof=1)
    expected = np.einsum("ij,jk,ik->i", z, np.linalg.inv(S), z) / 3
    np.testing.assert_allclose(model.statistic(x), expected, rtol=1e-10)
    # One row alone gives the same bits as in a batch (streaming equals batch scoring).
    assert model.statistic(x[2:3])[0] == model.statistic(x)[2]
    assert Z.shape == X.shape


def test_gaussian_model_round_trips_through_npz():
    X = np.random.default_rng(1).standard_normal((30, 4))
    model = GaussianModel.fit(X, shrinkage=0.2)
    buf = io.BytesIO()
    np.savez(buf, **model.arrays("spatial"))
    buf.seek(0)
    back = GaussianModel.from_arrays(np.load(buf, allow_pickle=False), "spatial")
    np.testing.assert_array_equal(back.statistic(X), model.statistic(X))


def test_gaussian_model_refuses_inconsistent_arrays():
    model = GaussianModel.fit(np.random.default_rng(2).standard_normal((20, 3)))
    arrays = model.arrays("noise")
    arrays["noise_precision"] = np.eye(2)
    with pytest.raises(DataError, match="inconsistent shapes"):
        GaussianModel.from_arrays(arrays, "noise")


def _windows_with_errors(rng, n, d, spread=1.0):
    """Rows ``[x, se]`` of windows whose errors are Gaussian with their own standard errors (times ``spread``)."""
    se = rng.uniform(0.5, 2.0, (n, d))
    return np.hstack([3.0 + spread * se * rng.standard_normal((n, d)), se])


def test_the_window_scale_divides_by_each_windows_standard_errors():
    rng = np.random.default_rng(5)
    X = _windows_with_errors(rng, 40, 2)
    model = GaussianModel.fit(X, shrinkage=0.3, by_window=True)
    x, se = X[:, :2], X[:, 2:]
    Z = (x - x.mean(0)) / se
    R = Z.T @ Z / 39
    R = R / np.sqrt(np.outer(np.diag(R), np.diag(R)))
    S = 0.7 * R + 0.3 * np.eye(2)
    new = _windows_with_errors(rng, 6, 2)
    z = (new[:, :2] - x.mean(0)) / new[:, 2:]
    np.testing.assert_allclose(model.statistic(new), np.einsum("ij,jk,ik->i", z, np.linalg.inv(S), z) / 2,
                               rtol=1e-10)
    # The same feature with twice the standard error is a quarter as far out; a zero one cannot be scaled.
    wide = new.copy()
    wide[:, 2:] *= 2
    np.testing.assert_allclose(model.statistic(wide), model.statistic(new) / 4, rtol=1e-12)
    wide[0, 2] = 0.0
    assert np.isnan(model.statistic(wide)[0])
    buf = io.BytesIO()
    np.savez(buf, **model.arrays("temporal"))
    buf.seek(0)
    back = GaussianModel.from_arrays(np.load(buf, allow_pickle=False), "temporal")
    assert back.by_window
    np.testing.assert_array_equal(back.statistic(new), model.statistic(new))


def test_the_window_scale_keeps_its_false_alarm_rate_when_the_errors_are_off_by_a_factor():
    # Standard errors that are 1.5 times too small: the calibration's one scale absorbs the factor.
    rng = np.random.default_rng(6)
    rates = []
    for _ in range(100):
        X = _windows_with_errors(rng, 40, 2, spread=1.5)
        model, cal = calibrate(X, lambda Xs: GaussianModel.fit(Xs, shrinkage=0.3, by_window=True), rate=0.05,
                               guard=0, n_folds=5, window_fraction=1.0)
        new = _windows_with_errors(rng, 400, 2, spread=1.5)
        rates.append(np.mean(cal.threshold - model.transform(model.statistic(new)) < 0))
    assert 0.025 <= np.mean(rates) <= 0.055, np.mean(rates)


def test_leaving_one_window_out_keeps_the_rate_and_is_closer_to_it_than_five_blocks():
    # Overlapping windows (lag correlation 1 - l/4, as the monitor's): the folds' fits are smaller than the final
    # one, so their held-out statistics overstate its spread; one window per block (n_folds=None) overstates least.
    rng = np.random.default_rng(7)
    rates: dict = {None: [], 5: []}
    for _ in range(200):
        blocks = rng.standard_normal((23, 2))
        X = (blocks[:-3] + blocks[1:-2] + blocks[2:-1] + blocks[3:]) / 2.0
        new = rng.standard_normal((400, 2))
        for n_folds in rates:
            model, cal = calibrate(X, lambda Xs: GaussianModel.fit(Xs, shrinkage=0.3), rate=0.05, guard=3,
                                   n_folds=n_folds, window_fraction=0.25)
            rates[n_folds].append(np.mean(cal.threshold - model.transform(model.statistic(new)) < 0))
    one, five = np.mean(rates[None]), np.mean(rates[5])
    assert 0.025 <= one <= 0.055, one
    assert one > five, (one, five)


def _overlapping(rng, n, d):
    """``n`` windows of four consecutive independent blocks each (lag correlation 1 - l/4, as the monitor's), with
    unit variance per feature."""
    blocks = rng.standard_normal((n + 3, d))
    return (blocks[:-3] + blocks[1:-2] + blocks[2:-1] + blocks[3:]) / 2.0


def test_the_pooled_scale_keeps_the_rate_and_spares_the_training_periods_that_spread_little():
    # The windows' own standard errors are right (1): pooling them with the training spread keeps the mean rate
    # of new windows beyond the threshold under the target, and makes a training period that happened to spread
    # little (a tight threshold, many exceedances) rarer than with the training spread alone.
    rng = np.random.default_rng(8)
    rates: dict = {"training": [], "pooled": []}
    for _ in range(150):
        X = _overlapping(rng, 37, 2)
        new = _overlapping(rng, 1000, 2)
        for scale, errors in (("training", None), ("pooled", np.ones_like(X))):
            model, cal = calibrate(X, lambda Xs: GaussianModel.fit(Xs, shrinkage=0.3), rate=0.05, guard=3,
                                   n_folds=5, window_fraction=0.25, errors=errors)
            rates[scale].append(np.mean(cal.threshold - model.transform(model.statistic(new)) < 0))
            assert np.isfinite(cal.error_ratio) == (errors is not None)
    training, pooled = np.array(rates["training"]), np.array(rates["pooled"])
    assert 0.025 <= pooled.mean() <= 0.05, pooled.mean()
    assert np.quantile(pooled, 0.95) < np.quantile(training, 0.95), (np.quantile(pooled, 0.95),
                                                                     np.quantile(training, 0.95))


def test_the_pooled_scale_follows_the_errors_and_refuses_bad_ones():
    # Errors half the training spread make the statistics a window would have four times smaller (the statistic
    # is quadratic), and the threshold falls below the training one's.
    rng = np.random.default_rng(9)
    X = 2.0 + 3.0 * _overlapping(rng, 37, 2)
    fit = lambda Xs: GaussianModel.fit(Xs, shrinkage=0.3)  # noqa: E731
    kw = dict(rate=0.05, guard=3, n_folds=5, window_fraction=0.25)
    sd = X.std(0, ddof=1)
    _, full = calibrate(X, fit, errors=np.tile(sd, (37, 1)), **kw)
    _, half = calibrate(X, fit, errors=np.tile(sd / 2, (37, 1)), **kw)
    _, alone = calibrate(X, fit, **kw)
    assert half.error_ratio == pytest.approx(full.error_ratio / 4, rel=1e-12)
    # Errors equal to the training spread: below 1, because the held-out statistics overstate the final model's
    # new windows (its folds fit fewer windows) and the errors' scale does not.
    assert 0.4 < full.error_ratio < 1.1
    assert half.threshold < alone.threshold
    for bad in (np.ones((36, 2)), np.full((37, 2), np.nan), -np.ones((37, 2)), np.ones(37)):
        with pytest.raises(DataError, match="errors must hold"):
            calibrate(X, fit, errors=bad, **kw)


def test_the_pooled_scale_with_covariates_rescales_what_they_leave():
    # With covariates the errors are those given them: the residuals of the tested features from their regression
    # on the covariates are rescaled, the part the covariates explain is kept. Errors twice the residual spread
    # then make a window's statistic four times larger (quadratic, every covariate weight 1 within the taper).
    from cdmpm.detectors import _errors_scale

    rng = np.random.default_rng(11)
    n = 60
    angle = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    cov = np.column_stack([np.cos(angle), np.sin(angle)])  # (within the taper: radius sqrt(2) spreads)
    resid = 0.2 * rng.standard_normal((n, 2))
    X = np.column_stack([1.0 + cov @ np.array([[0.8, 0.3], [-0.2, 0.5]]) + resid, cov])
    model = GaussianModel.fit(X, shrinkage=0.3, n_covariates=2)
    assert np.all(model.covariate_weight(X) == 1.0)
    # The residuals' own spread in feature units, from the model's regression (the errors that change nothing).
    sd = model.scale[:2] * np.sqrt(np.diag(model.tested_correlation - model.explained))
    base = _errors_scale(model, X, np.tile(sd, (n, 1)), 9.0)
    # (1 + (1 + k) / n_eff: a new window's residual carries the error of the mean and of the k coefficients)
    assert base == pytest.approx(float(np.mean(model.statistic(X))) * (1 + 3 / 9.0), rel=1e-9)
    assert _errors_scale(model, X, np.tile(2 * sd, (n, 1)), 9.0) == pytest.approx(4 * base, rel=1e-9)
    # Errors for the covariates as well are refused: they have none.
    with pytest.raises(DataError, match="tested features"):
        _errors_scale(model, X, np.ones((n, 3)), 9.0)


def test_a_pooled_part_with_covariates_keeps_the_training_threshold_where_they_moved():
    # The errors are given the covariates, so they set the threshold of the conditional statistic only: a window
    # whose covariates moved beyond the taper (weight 0) gets the training scale's threshold, one within it the
    # pooled one, and one on the taper a threshold between them.
    from cdmpm import PartDetector
    from cdmpm.detectors import Calibration

    rng = np.random.default_rng(12)
    n = 37
    cov = _overlapping(rng, n, 2)
    X = np.column_stack([cov @ np.array([[0.8, 0.3], [-0.2, 0.5]]) + 0.3 * _overlapping(rng, n, 2), cov])
    kw = dict(part="spatial", index=1, window_rate=0.026, guard=3, window_fraction=0.25, n_covariates=2)
    pooled = PartDetector().fit(X, errors=np.full((n, 2), 0.2), **kw)
    alone = PartDetector(scale="training").fit(X, **kw)
    cp, ct = pooled.calibration_, alone.calibration_
    assert np.isfinite(cp.error_ratio) and cp.marginal_threshold == ct.threshold and np.isnan(ct.marginal_threshold)
    sd = X.std(axis=0, ddof=1)
    rows = np.array([[0.1, 0.1, 0.0, 0.0], [0.1, 0.1, 10 * sd[2], 0.0], [0.1, 0.1, 2.5 * sd[2] / 0.97, 0.0]])
    w = pooled.model_.covariate_weight(rows)
    assert w[0] == 1.0 and w[1] == 0.0 and 0.0 < w[2] < 1.0
    stat = pooled.model_.transform(pooled.model_.statistic(rows))
    p = pooled.decision(rows)
    assert p[0] == pytest.approx(cp.threshold - stat[0], rel=1e-12)
    assert p[1] == pytest.approx(ct.threshold - stat[1], rel=1e-12)
    assert min(cp.threshold, ct.threshold) < p[2] + stat[2] < max(cp.threshold, ct.threshold)
    # Files saved before the field load with NaN: one threshold for every window.
    d = cp.to_dict()
    del d["marginal_threshold"]
    assert np.isnan(Calibration.from_dict(d).marginal_threshold)


def test_the_window_scale_is_checked_by_name():
    from cdmpm import PartDetector
    from cdmpm.errors import ParameterError

    with pytest.raises(ParameterError, match="scale must be one of"):
        PartDetector(scale="spread").check()
    for scale in ("window", "pooled"):
        with pytest.raises(ParameterError, match=f"scale='{scale}'.*gaussian"):
            PartDetector(kind="svm", scale=scale).check()
    PartDetector(kind="svm").check()  # "auto": the training scale for the SVM


def test_window_rate_matches_the_binomial_vote_for_independent_windows():
    # Independent windows (window_fraction = 1): P(Bin(5, q) >= 3) must equal the alarm rate.
    q = window_rate(0.01, n_recent=5, votes=3, window_fraction=1.0)
    assert stats.binom.sf(2, 5, q) == pytest.approx(0.01, rel=0.03)
    # Overlapping windows vote together more often, so each may exceed less often... but never below the rate.
    q_overlap = window_rate(0.01, n_recent=5, votes=3, window_fraction=0.25)
    assert 0.01 <= q_overlap < q


def test_window_correlation_of_overlapping_windows_and_their_means():
    assert window_correlation(np.array([0, 1, 2, 4]), 0.25).tolist() == [1.0, 0.75, 0.5, 0.0]
    # A mean of two windows: corr(1) = (rho0 + rho1 + rho1 + rho2) / (2 rho0 + 2 rho1) with rho = 1 - k/4.
    assert window_correlation(np.array([1]), 0.25, 2)[0] == pytest.approx((1 + 0.75 + 0.75 + 0.5) / 3.5)


@pytest.mark.parametrize("d", [2, 5])
def test_calibrated_gaussian_keeps_its_false_alarm_rate_on_new_windows(d):
    # Training windows drawn independently from a Gaussian with correlated features: the rate of new windows
    # beyond the calibrated threshold must be the target (the F bound is exact here), averaged over training sets.
    rng = np.random.default_rng(3)
    L = np.tril(rng.standard_normal((d, d))) + 2 * np.eye(d)
    rate, rates = 0.05, []
    for _ in range(150):
        X = rng.standard_normal((40, d)) @ L.T
        model, cal = calibrate(X, lambda Xs: GaussianModel.fit(Xs, shrinkage=0.3), rate=rate, guard=0, n_folds=5,
                               window_fraction=1.0)
        new = rng.standard_normal((400, d)) @ L.T
        p = cal.threshold - model.transform(model.statistic(new))
        rates.append(np.mean(p < 0))
    # Conservative by construction (the folds fit on fewer windows than the final model), but not by much.
    assert 0.025 <= np.mean(rates) <= rate + 0.005, np.mean(rates)


def test_calibration_refuses_too_few_windows():
    X = np.random.default_rng(4).standard_normal((6, 2))
    with pytest.raises(DataError, match="too few to calibrate"):
        calibrate(X, lambda Xs: GaussianModel.fit(Xs), rate=0.01, guard=3, n_folds=5, window_fraction=0.25)


def test_calibrated_svm_has_a_threshold_beyond_the_held_out_windows():
    rng = np.random.default_rng(5)
    X = rng.standard_normal((40, 3))

    def fit(Xs):
        return OneClassModel.fit(Xs, 1.5, n_resample=200, nu=0.05, gamma="scale", rng=np.random.default_rng(0))

    model, cal = calibrate(X, fit, rate=0.02, guard=1, n_folds=5, window_fraction=0.5)
    assert cal.held_out_rate <= 0.1 and cal.threshold > cal.held_out_mean
    far = X.mean(0) + 10 * X.std(0)
    assert cal.threshold - model.transform(model.statistic(far[None]))[0] < 0


def test_a_part_votes_over_its_own_windows_and_its_state_round_trips():
    from cdmpm.votes import VoteRule, VoteState

    rule = VoteRule(parts={"alignment": {"n_recent": 10, "threshold": 0.5}})
    rule.check()
    assert (rule.of("alignment").n_recent, rule.of("alignment").votes_needed) == (10, 5)
    assert (rule.of("spatial").n_recent, rule.of("spatial").votes_needed) == (5, 3)
    state = rule.start(("spatial", "alignment", "noise"))
    for k in range(12):
        state, s, _ = rule.push(state, {"spatial": -1.0, "alignment": -1.0 if k % 2 else 1.0, "noise": 1.0},
                                window=400, step=100)
        state = VoteState.from_dict(state.to_dict())
    assert len(state.votes["alignment"]) == 10 and len(state.votes["spatial"]) == 5
    assert s["alignment"] == 0.5 and s["spatial"] == 1.0 and s["noise"] == 0.0


def test_the_noise_hold_off_holds_a_new_process_alarm_but_not_one_already_raised():
    from cdmpm.votes import VoteRule, VoteState

    def run(rule):
        # The spatial part is outside from window 0, the temporal part from window 6; the noise part turns
        # outside at window 5 and stays (a noise change while the spatial mismatch is already alarmed).
        state, alarms = rule.start(("temporal", "spatial", "noise")), []
        for k in range(14):
            p = {"temporal": -1.0 if k >= 6 else 1.0, "spatial": -1.0, "noise": -1.0 if k >= 5 else 1.0}
            state, s, held = rule.push(state, p, window=400, step=100)
            state = VoteState.from_dict(state.to_dict())  # the exempt parts survive a save
            alarms.append((s["temporal"] >= 0.6, s["spatial"] >= 0.6, held))
        return alarms

    rule = VoteRule()
    assert rule.holdoff(400, 100) == 4
    alarms = run(rule)
    # Held: windows 5-8. The spatial alarm, raised at window 2, stays raised through the hold.
    assert [h for _, _, h in alarms] == [k in range(5, 9) for k in range(14)]
    assert all(sp for _, sp, _ in alarms[2:])
    # The temporal part turns outside during the hold: its votes there are held, so its alarm waits for three
    # votes after the hold (windows 9, 10, 11).
    assert [t for t, _, _ in alarms].index(True) == 11
    # holdoff_raised=True (the rule saved monitors of format 3 or earlier keep, with holdoff_started=True) holds
    # the raised alarm too.
    old = run(VoteRule(holdoff_raised=True, holdoff_started=True))
    assert not any(sp for _, sp, _ in old[7:11]) and old[12][1]
    with pytest.raises(ParameterError, match="holdoff_raised"):
        VoteRule(holdoff_raised=1).check()


def test_a_part_one_vote_short_when_the_hold_begins_keeps_voting_unless_started_parts_are_held():
    from cdmpm.votes import VoteRule, VoteState

    def run(rule):
        # The temporal part is outside from window 3 (a process change); at window 5, two negative votes in, the
        # change moves the noise part outside too. The spatial part turns outside at window 6, during the hold.
        state, out = rule.start(("temporal", "spatial", "noise")), []
        for k in range(14):
            p = {"temporal": -1.0 if k >= 3 else 1.0, "spatial": -1.0 if k >= 6 else 1.0,
                 "noise": -1.0 if k >= 5 else 1.0}
            state, s, held = rule.push(state, p, window=400, step=100)
            state = VoteState.from_dict(state.to_dict())
            out.append((s["temporal"] >= 0.6, s["spatial"] >= 0.6, held))
        return out

    held_all = run(VoteRule(holdoff_started=True))
    assert [h for _, _, h in held_all] == [k in range(5, 9) for k in range(14)]
    # Held (format 4 and earlier): the temporal alarm waits for three votes after the hold, like the spatial one.
    assert [t for t, _, _ in held_all].index(True) == 11
    assert [sp for _, sp, _ in held_all].index(True) == 11
    started = run(VoteRule())
    # Not held (the default): its third vote, at window 5, raises it; the spatial part, which had no vote in, is
    # still held.
    assert [t for t, _, _ in started].index(True) == 5 and all(t for t, _, _ in started[5:])
    assert [sp for _, sp, _ in started].index(True) == 11
    with pytest.raises(ParameterError, match="holdoff_started"):
        VoteRule(holdoff_started="no").check()


def test_a_longer_vote_lets_each_window_exceed_more_often_for_the_same_alarm_rate():
    short = window_rate(0.01, n_recent=5, votes=3, window_fraction=0.25)
    long = window_rate(0.01, n_recent=10, votes=5, window_fraction=0.25)
    assert 0.01 < short < long < 0.2


def _gain_and_pole(rng, n, shift_gain=0.0, shift_pole=0.0):
    """Rows ``[log g_near, log g_far, pole, share]`` whose gains share the pole's estimation error (correlation
    about 0.85, as a closed-loop window's do), with a true change of the gains or of the pole added."""
    pole = rng.standard_normal(n)
    share = rng.standard_normal(n)
    own = rng.standard_normal((n, 2)) @ np.array([[0.5, 0.0], [0.3, 0.45]]).T
    gains = 0.85 * pole[:, None] + own + shift_gain
    return np.column_stack([gains, pole + shift_pole, share])


def _rate(model, cal, rows):
    return float(np.mean(cal.threshold - model.transform(model.statistic(rows)) < 0))


def test_conditioning_on_the_pole_keeps_the_false_alarm_rate_and_finds_a_gain_change_more_often():
    rng = np.random.default_rng(11)
    fit_conditional = lambda Xs: GaussianModel.fit(Xs, shrinkage=0.3, n_covariates=2)  # noqa: E731
    fit_marginal = lambda Xs: GaussianModel.fit(Xs[:, :2], shrinkage=0.3)  # noqa: E731
    normal, gain, pole_moved, marginal_gain = [], [], [], []
    for _ in range(100):
        X = _gain_and_pole(rng, 40)
        model, cal = calibrate(X, fit_conditional, rate=0.05, guard=0, n_folds=5, window_fraction=1.0)
        plain, plain_cal = calibrate(X[:, :2], fit_marginal, rate=0.05, guard=0, n_folds=5, window_fraction=1.0)
        normal.append(_rate(model, cal, _gain_and_pole(rng, 400)))
        gain.append(_rate(model, cal, _gain_and_pole(rng, 400, shift_gain=1.5)))
        marginal_gain.append(_rate(plain, plain_cal, _gain_and_pole(rng, 400, shift_gain=1.5)[:, :2]))
        # A pole that really moved (a temporal change) with the gains where they were: beyond the taper the
        # statistic is the marginal one, which stays near its target instead of alarming.
        pole_moved.append(_rate(model, cal, _gain_and_pole(rng, 400, shift_pole=6.0)))
    assert 0.025 <= np.mean(normal) <= 0.06, np.mean(normal)
    assert np.mean(gain) > 1.5 * np.mean(marginal_gain), (np.mean(gain), np.mean(marginal_gain))
    assert np.mean(pole_moved) <= 0.08, np.mean(pole_moved)


def test_the_covariate_weight_falls_from_one_to_zero_over_the_taper():
    from cdmpm.detectors import COVARIATE_TAPER, covariate_taper

    lo, hi = COVARIATE_TAPER
    w = covariate_taper(np.array([0.0, lo, (lo + hi) / 2, hi, 2 * hi, np.nan]))
    np.testing.assert_allclose(w[:5], [1.0, 1.0, 0.5, 0.0, 0.0], atol=1e-15)
    assert np.isnan(w[5])
    # At weight 0 the statistic is the marginal one of the tested features.
    rng = np.random.default_rng(12)
    X = _gain_and_pole(rng, 60)
    model = GaussianModel.fit(X, shrinkage=0.3, n_covariates=2)
    far = _gain_and_pole(rng, 5, shift_pole=10.0)
    marginal = GaussianModel.fit(X[:, :2], shrinkage=0.3)
    np.testing.assert_allclose(model.covariate_weight(far), 0.0)
    np.testing.assert_allclose(model.statistic(far), marginal.statistic(far[:, :2]), rtol=1e-12)
    # So it is for a window without covariates (the part still votes), and without tested features it is NaN.
    gap = _gain_and_pole(rng, 3)
    gap[0, 2], gap[1, 3], gap[2, 0] = np.nan, np.inf, np.nan
    np.testing.assert_allclose(model.statistic(gap[:2]), marginal.statistic(gap[:2, :2]), rtol=1e-12)
    assert np.isnan(model.statistic(gap[2:])[0])


def test_a_conditional_model_round_trips_and_refuses_arrays_that_do_not_fit():
    X = _gain_and_pole(np.random.default_rng(13), 40)
    model = GaussianModel.fit(X, shrinkage=0.3, n_covariates=2)
    assert model.n_covariates == 2 and model.precision.shape == (2, 2)
    buf = io.BytesIO()
    np.savez(buf, **model.arrays("spatial"))
    buf.seek(0)
    back = GaussianModel.from_arrays(np.load(buf, allow_pickle=False), "spatial")
    np.testing.assert_array_equal(back.statistic(X), model.statistic(X))
    arrays = model.arrays("spatial")
    arrays["spatial_coef"] = np.zeros((1, 2))
    with pytest.raises(DataError, match="inconsistent shapes"):
        GaussianModel.from_arrays(arrays, "spatial")
    arrays = model.arrays("spatial")
    del arrays["spatial_coef"]  # four columns, two tested, and nothing to condition with
    with pytest.raises(DataError, match="inconsistent shapes"):
        GaussianModel.from_arrays(arrays, "spatial")


def test_the_covariate_taper_is_a_parameter_the_model_keeps():
    from cdmpm import PartDetector
    from cdmpm.detectors import LEGACY_COVARIATE_TAPER

    rng = np.random.default_rng(16)
    X = _gain_and_pole(rng, 40)
    rows = _gain_and_pole(rng, 30, shift_pole=2.5)  # covariates about 2.5 spreads out: inside one taper, not another
    kw = dict(part="spatial", index=1, window_rate=0.05, guard=0, window_fraction=1.0, n_covariates=2)
    wide, narrow = (PartDetector(covariate_taper=t).fit(X, **kw) for t in ((2.5, 3.5), (1.0, 2.0)))
    assert wide.model_.taper == (2.5, 3.5) and narrow.model_.taper == (1.0, 2.0)
    assert np.mean(narrow.model_.covariate_weight(rows)) < np.mean(wide.model_.covariate_weight(rows))
    # Saved with the model; a file written before the parameter existed reads as the default it used.
    arrays = narrow.model_.arrays("spatial")
    assert GaussianModel.from_arrays(arrays, "spatial").taper == (1.0, 2.0)
    del arrays["spatial_taper"]
    assert GaussianModel.from_arrays(arrays, "spatial").taper == LEGACY_COVARIATE_TAPER
    arrays["spatial_taper"] = np.array([2.0, 1.0])
    with pytest.raises(DataError, match="taper"):
        GaussianModel.from_arrays(arrays, "spatial")
    for bad in ((3.0, 2.0), (1.0,), (-1.0, 2.0), (1.0, np.inf), "wide"):
        with pytest.raises(ParameterError, match="covariate_taper"):
            PartDetector(covariate_taper=bad).check()


def test_the_svm_tests_a_parts_own_features_without_its_covariates():
    from cdmpm import PartDetector

    X = _gain_and_pole(np.random.default_rng(14), 40)
    det = PartDetector(kind="svm").fit(X, part="spatial", index=1, window_rate=0.05, guard=0, window_fraction=1.0,
                                       n_covariates=2)
    assert det.model_.mean.size == 2
    alone = PartDetector(kind="svm").fit(X[:, :2], part="spatial", index=1, window_rate=0.05, guard=0,
                                         window_fraction=1.0)
    np.testing.assert_array_equal(det.decision(X), alone.decision(X[:, :2]))


def test_a_conditional_statistic_is_the_same_bits_alone_or_in_a_batch():
    rng = np.random.default_rng(15)
    model = GaussianModel.fit(_gain_and_pole(rng, 40), shrinkage=0.3, n_covariates=2)
    rows = _gain_and_pole(rng, 50, shift_pole=2.5)  # weights across the taper
    assert len(np.unique(model.covariate_weight(rows))) > 10
    batch = model.statistic(rows)
    assert all(model.statistic(rows[i:i + 1])[0] == batch[i] for i in range(50))
