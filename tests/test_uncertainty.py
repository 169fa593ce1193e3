"""Standard errors and intervals of the identification (cdmpm.uncertainty), and model validation on data
(cdmpm.resid, cdmpm.compare)."""

import dataclasses

import cdmpm
import numpy as np
import pytest
from cdmpm import CDProcess, identify
from scipy import stats


@pytest.fixture(scope="module")
def proc():
    return CDProcess.paper_example()


def _open_loop(proc, seeds, **kw):
    out = []
    for seed in seeds:
        sim = cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=seed)
        out.append((sim, identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
                                  **kw)))
    return out


@pytest.fixture(scope="module")
def open_loop(proc):
    return _open_loop(proc, range(12))


def _knot_coverage(proc, runs, n_knots=10, level=0.95):
    z = stats.norm.ppf(0.5 + level / 2)
    return np.array([[abs(r.c[k] - proc.knots[k]) <= z * r.c_se[k] for k in range(n_knots)] for _, r in runs])


def test_standard_errors_have_the_shapes_of_the_estimates(open_loop):
    _, res = open_loop[0]
    assert res.a_se.shape == res.a.shape and res.b_se.shape == res.b.shape and res.c_se.shape == res.c.shape
    assert np.all(res.a_se > 0) and np.all(res.c_se > 0) and 0 < res.f_se < 0.05
    lo, hi = res.f_ci(0.95)
    assert 0 < lo < res.f < hi < 1
    lo90, hi90 = res.f_ci(0.90)
    assert lo < lo90 < hi90 < hi
    se = res.spatial_se
    assert isinstance(se, cdmpm.SpatialParams) and se.gain > 0
    with pytest.raises(ValueError, match="level"):
        res.f_ci(1.5)


def test_knot_and_pole_intervals_cover_the_truth_in_open_loop(proc, open_loop):
    cover = _knot_coverage(proc, open_loop)
    assert 0.85 <= cover.mean() <= 1.0
    f_cover = np.mean([lo <= proc.pole <= hi for lo, hi in (r.f_ci(0.95) for _, r in open_loop)])
    assert f_cover >= 0.75  # 12 seeds: a 95 % interval misses 2 or more with probability 0.12


def test_first_lag_share_is_one_at_the_right_delay_and_zero_a_scan_later(proc, open_loop):
    """The first-lag share (the temporal part's delay feature) reads 1 when the delay is right, within its
    interval at about the stated rate, and near 0 when the process's delay is one scan longer than assumed (0.08-0.12
    in open loop: the pole is then fitted a little slow, 0.925 against 0.909, which leaves a little response at
    the first lag)."""
    z = np.array([(r.first_lag_share - 1.0) / r.first_lag_share_se for _, r in open_loop])
    assert np.all(np.isfinite(z))
    assert np.mean(np.abs(z) <= 1.96) >= 0.75  # 12 seeds, as for the pole above
    late = dataclasses.replace(proc, delay=proc.delay + 1)
    for seed in range(3):
        sim = cdmpm.simulate(late, 400, controller=None, input_std=0.3, seed=seed)
        res = identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
        assert abs(res.first_lag_share) < 0.25 and 1.0 - res.first_lag_share > 20 * res.first_lag_share_se


def test_spatial_interval_holds_the_valley_the_knots_cannot_resolve(proc, open_loop):
    for _, res in open_loop[:4]:
        lo, hi = res.spatial_ci(0.95)
        v, a, b = res.spatial.as_array(), lo.as_array(), hi.as_array()
        assert np.all(a <= v + 1e-12) and np.all(v - 1e-12 <= b)
        # Divergence is not determined by one open-loop window: the interval spans its valley, and the spatial
        # gain's interval holds the truth that the point fit (divergence 0 at the bound) misses.
        assert a[0] <= proc.spatial.gain <= b[0] and a[1] <= proc.spatial.width <= b[1]
        assert "divergence" in res.diagnostics.undetermined


@pytest.mark.slow
def test_open_loop_acceptance_over_40_seeds(proc):
    runs = _open_loop(proc, range(40))
    gain_err = np.median([abs(r.spatial.gain / proc.spatial.gain - 1) for _, r in runs])
    width_err = np.median([abs(r.spatial.width / proc.spatial.width - 1) for _, r in runs])
    assert gain_err <= 0.10 and width_err <= 0.10
    assert np.all(0.85 <= _knot_coverage(proc, runs).mean(axis=0))
    assert 0.85 <= np.mean([lo <= proc.pole <= hi for lo, hi in (r.f_ci() for _, r in runs)])


@pytest.mark.slow
def test_closed_loop_acceptance_over_seeds_no_choice_was_made_on(proc):
    # Seeds 40-99: the jackknife and its variance were chosen on seeds 0-39 (docs/uncertainty.md).
    cover, err, knots = [], [], []
    for seed in range(40, 100):
        sim = cdmpm.simulate(proc, 400, warmup=200, seed=seed)
        res = identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
        assert res.diagnostics.feedback > 5 and res.diagnostics.f_window != res.f  # the jackknife is on
        lo, hi = res.f_ci()
        cover.append(lo <= proc.pole <= hi)
        err.append(abs(res.f - proc.pole))
        knots.append(_knot_coverage(proc, [(None, res)])[0])
    assert np.mean(cover) >= 0.85 and np.all(np.mean(knots, axis=0) >= 0.85)
    # No worse than before the jackknife (median |f - f0| 0.0119 on seeds 0-39).
    assert np.median(err) <= 0.0119


def test_pole_jackknife_corrects_the_window_pole(proc):
    sim = cdmpm.simulate(proc, 400, warmup=200, seed=5)
    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    plain = identify(sim.y, sim.u, pole_jackknife=False, **kw)
    jack = identify(sim.y, sim.u, **kw)  # closed loop: on by default
    halves = [identify(sim.y[s], sim.u[s], regularization=plain.regularization, **kw).f
              for s in (slice(0, 200), slice(200, 400))]
    assert plain.diagnostics.f_window == plain.f and jack.diagnostics.f_window == plain.f
    assert jack.diagnostics.feedback > 5
    open_loop = cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=5)
    res = identify(open_loop.y, open_loop.u, **kw)
    assert res.diagnostics.feedback < 5 and res.diagnostics.f_window == res.f  # no feedback: no jackknife
    assert jack.f == pytest.approx(2 * plain.f - 0.5 * sum(halves), abs=1e-12)
    # the correction's own noise is in the interval: the halves' jackknife variance is added
    assert jack.f_se**2 == pytest.approx(plain.f_se**2 + 0.25 * (halves[0] - halves[1]) ** 2, rel=1e-9)
    np.testing.assert_array_equal(jack.c, plain.c)  # the knots are those of the window


def test_resid_passes_the_true_structure_and_fails_wrong_ones(proc):
    kw = dict(centres=proc.centres, bin_width=proc.bin_width)
    passed = {"true": [], "delay + 1": [], "na = 1": []}
    for seed in range(8):
        sim = cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=100 + seed)
        for name, extra in (("true", {}), ("delay + 1", {"delay": proc.delay + 1}), ("na = 1", {"na": 1})):
            res = identify(sim.y, sim.u, **{"delay": proc.delay, **kw, **extra})
            r = cdmpm.resid(res, sim.y, sim.u)
            passed[name].append(r.white and r.independent)
    assert np.mean(passed["true"]) >= 0.95
    assert np.mean(passed["delay + 1"]) <= 0.1 and np.mean(passed["na = 1"]) <= 0.1


def test_resid_shows_the_feedback_in_closed_loop(proc):
    sim = cdmpm.simulate(proc, 400, warmup=200, seed=3)
    res = identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    r = cdmpm.resid(res, sim.y, sim.u, max_lag=10)
    assert r.white and r.independent
    assert np.abs(r.cross_correlation[r.cross_lags < 0]).max() > 3 * r.cross_bound
    assert r.lags.tolist() == list(range(1, 11)) and r.cross_lags.size == 21


def test_compare_one_step_is_the_identification_residual(proc, open_loop):
    sim, res = open_loop[1]
    cmp = cdmpm.compare(res, sim.y, sim.u, horizon=1)
    lag = max(res.a.size, res.delay + res.b.size - 1)
    err = (sim.y - cmp.prediction)[lag + 1:, res.diagnostics.valid_bins]
    np.testing.assert_allclose(err, res.residuals[1:], rtol=1e-7, atol=1e-9 * np.abs(res.residuals).max())
    assert cmp.fit.shape == (sim.y.shape[1],) and np.isfinite(cmp.fit_pooled)
    k_step = cdmpm.compare(res, sim.y, sim.u, horizon=5).fit_pooled
    simulation = cdmpm.compare(res, sim.y, sim.u, horizon=None).fit_pooled
    assert cmp.fit_pooled >= k_step - 1e-9 and k_step >= simulation - 5.0


def test_validation_refuses_bad_input(proc, open_loop):
    sim, res = open_loop[0]
    with pytest.raises(cdmpm.DimensionError, match="u"):
        cdmpm.resid(res, sim.y, sim.u[:, :3])
    with pytest.raises(cdmpm.ParameterError, match="max_lag"):
        cdmpm.resid(res, sim.y, sim.u, max_lag=0)
    with pytest.raises(cdmpm.ParameterError, match="horizon"):
        cdmpm.compare(res, sim.y, sim.u, horizon=0)
    with pytest.raises(cdmpm.DataError, match="too few"):
        cdmpm.compare(res, sim.y[:30], sim.u[:30])


def test_bands_drawn_in_the_figures_are_the_intervals(proc, open_loop):
    from cdmpm.uncertainty import knot_band, temporal_band

    _, res = open_loop[2]
    lo, hi = knot_band(res, 0.95)
    np.testing.assert_allclose(hi - lo, 2 * stats.norm.ppf(0.975) * res.c_se)
    tlo, thi = temporal_band(res, 50, 0.95)
    ir = res.temporal_impulse_response(50, parametric=True)
    assert np.all(tlo <= ir + 1e-12) and np.all(ir <= thi + 1e-12)
    f_lo, f_hi = res.f_ci(0.95)
    d = res.delay
    assert thi[d] == pytest.approx(1 - f_lo) and tlo[d] == pytest.approx(1 - f_hi)  # lag d: 1 - f


def test_weighted_spatial_fit_lowers_the_whitened_cost_and_the_closed_loop_gain_error(proc):
    import sys

    from cdmpm.uncertainty import whitener

    ident = sys.modules["cdmpm.identify"]
    errs = []
    for seed in range(10):
        sim = cdmpm.simulate(proc, 400, warmup=200, seed=seed)
        res = identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
        start, _ = ident._fit_spatial("rust", res.c, proc.bin_width, ident._default_init(proc.centres,
                                                                                           proc.bin_width, proc.p))
        W = whitener(res.covariance["c_normalised"])
        g = res.covariance["gain_units"]

        def cost(th, W=W, c=res.c, g=g):
            return float(np.sum((W @ (cdmpm.spatial_knots(th, proc.bin_width, proc.p) - c) / g) ** 2))

        assert cost(res.spatial) <= cost(start) * (1 + 1e-9)
        errs.append(abs(res.spatial.gain / proc.spatial.gain - 1))
    assert np.median(errs) <= 0.10  # 0.139 unweighted on 40 seeds, 0.076 weighted (docs/uncertainty.md)


def test_row_correlation_factor_counts_correlated_bins():
    from cdmpm.uncertainty import row_correlation_factor

    rng = np.random.default_rng(0)
    v = rng.standard_normal((400, 60)) @ np.triu(np.ones((60, 60)))[:, :60] / 8  # smooth across bins
    white = rng.standard_normal((400, 60))
    assert row_correlation_factor(white, v) == pytest.approx(1.0, abs=0.15)
    ar = np.zeros_like(white)
    ar[:, 0] = white[:, 0]
    for i in range(1, 60):  # AR(1) across bins, rho 0.6
        ar[:, i] = 0.6 * ar[:, i - 1] + np.sqrt(1 - 0.36) * white[:, i]
    assert row_correlation_factor(ar, v) > 2.0


@pytest.mark.slow
def test_pole_interval_holds_with_spatially_correlated_noise(proc):
    noisy = CDProcess(proc.n_bins, proc.centres, proc.bin_width, proc.spatial, proc.pole, delay=proc.delay,
                      ts=proc.ts, p=proc.p, noise=proc.noise.replace(rho=0.6))
    cover = []
    for seed in range(30):
        sim = cdmpm.simulate(noisy, 400, warmup=200, seed=seed)
        res = identify(sim.y, sim.u, centres=noisy.centres, bin_width=noisy.bin_width, delay=noisy.delay)
        lo, hi = res.f_ci()
        cover.append(lo <= noisy.pole <= hi)
        assert res.covariance["row_correlation"] > 2.0
    assert np.mean(cover) >= 0.85  # 0.60 without the row-correlation factor


def test_the_noise_coefficients_standard_errors_are_the_delta_method_and_the_windows_spread(proc):
    """``noise_impulse_response_se`` is the delta method of ``a``'s covariance (checked against a finite-difference
    Jacobian), and over closed-loop windows it is the coefficients' spread (spatially white noise, 24 windows of
    400 scans; the grid's measurements in docs/monitoring.md, "0.9")."""
    from cdmpm.identify import noise_impulse_response, noise_impulse_response_se

    rng = np.random.default_rng(0)
    a = 0.3 * rng.standard_normal(6) * 0.5 ** np.arange(6)
    C = rng.standard_normal((6, 6))
    C = C @ C.T * 1e-4
    ir = lambda v: noise_impulse_response(dataclasses.make_dataclass("A", ["a"])(v), 8)  # noqa: E731
    J = np.array([(ir(a + 1e-6 * e) - ir(a - 1e-6 * e)) / 2e-6 for e in np.eye(6)]).T
    np.testing.assert_allclose(noise_impulse_response_se(a, C, 8), np.sqrt(np.diag(J @ C @ J.T)), rtol=1e-7)
    assert np.isnan(noise_impulse_response_se(a, np.zeros((0, 0)), 3)).all()
    coefs, ses = [], []
    for seed in range(2):
        sim = cdmpm.simulate(proc, 4800, warmup=200, seed=seed)
        for s in range(0, 4800, 400):
            res = identify(sim.y[s:s + 400], sim.u[s:s + 400], centres=proc.centres, bin_width=proc.bin_width,
                           delay=proc.delay)
            coefs.append(res.noise_impulse_response(5))
            ses.append(res.noise_impulse_response_se(5))
    ratio = np.std(coefs, axis=0, ddof=1) / np.median(ses, axis=0)
    assert np.all((0.65 < ratio) & (ratio < 1.4)), ratio
