"""Identification (SPEC section 2): recovery of the plant in open and closed loop, the loss, the backends, errors."""

import dataclasses

import cdmpm
import numpy as np
import pytest
from cdmpm import CDProcess, identify, reference


def knot_error(res, proc):
    return float(np.linalg.norm(res.c - proc.knots) / np.linalg.norm(proc.knots))


def run(proc, data, **kw):
    return identify(data.y, data.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, **kw)


@pytest.fixture(scope="module")
def proc():
    return CDProcess.paper_example()


@pytest.fixture(scope="module")
def open_loop(proc):
    return [cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=seed) for seed in (11, 12, 13)]


@pytest.fixture(scope="module")
def closed_loop(proc):
    # Example 1: 600 samples, identify on the last 400 (the first 200 are the start-up transient).
    return [cdmpm.simulate(proc, 400, warmup=200, seed=seed) for seed in range(40)]


def test_open_loop_example_1_recovers_the_plant(proc, open_loop):
    for data in open_loop:
        res = run(proc, data)
        assert knot_error(res, proc) <= 0.05
        assert abs(res.f - proc.pole) <= 0.005
        assert res.spatial.gain == pytest.approx(proc.spatial.gain, rel=0.10)
        assert res.spatial.width == pytest.approx(proc.spatial.width, rel=0.10)
        assert res.h == pytest.approx(1.0 - res.f)
        assert res.diagnostics.identifiable


def test_closed_loop_example_1(proc, closed_loop):
    """SPEC/issue targets: median knot error <= 25 %; pole as close to the OE oracle as the data allow.

    The pole target |f - f0| <= 0.01 is not reachable here: the output-error fit of step 5 given the *true* A and
    G has a median error of about 0.011 on these 400-sample closed-loop windows (per-window means removed), so
    the test holds the full algorithm, which also estimates A, B and c, to that oracle.
    """
    E = cdmpm.basis_matrices(proc.n_bins, proc.centres, proc.p)
    a_true = proc.noise.inverse_impulse_response(proc.p + 1)[1:21]
    errors, pole_errors, oracle = [], [], []
    for data in closed_loop:
        res = run(proc, data)
        errors.append(knot_error(res, proc))
        pole_errors.append(abs(res.f - proc.pole))
        assert np.all(np.diff(res.loss_history) <= 1e-12 * res.loss_history[0])
        y, u = data.y - data.y.mean(axis=0), data.u - data.u.mean(axis=0)
        win = reference.NumpyWindow(y, u, E, proc.delay, 20, 50, np.ones(proc.n_bins, bool), np.ones(len(y), bool))
        oracle.append(abs(win.temporal_fit(a_true, proc.knots, 1e-4, 0.9999)[1] - proc.pole))
    assert np.median(errors) <= 0.25, np.median(errors)
    assert np.median(pole_errors) <= 1.15 * np.median(oracle), (np.median(pole_errors), np.median(oracle))


def test_noise_model_is_recovered_in_closed_loop(proc, closed_loop):
    res = run(proc, closed_loop[0])
    true = proc.noise.impulse_response(31)[1:]
    est = res.noise_impulse_response(30)
    assert np.linalg.norm(est - true) / np.linalg.norm(true) <= 0.1
    # the residual covariance estimates the innovation variance (0.01 per bin)
    assert np.nanmean(np.diag(res.noise_cov)) == pytest.approx(proc.noise.variance, rel=0.1)


def test_non_integer_mapping_identifies_as_well_as_uniform_grid():
    # 78 mm zones over 15 mm bins, shrunk by 2.5 % onto the sheet and offset: no bin sits on a zone centre.
    centres = cdmpm.zone_centres(40, 78.0, 15.0, offset=9.0, shrinkage=0.025)
    proc = CDProcess(
        n_bins=int(np.ceil(centres[-1] + 3)), centres=centres, bin_width=15.0,
        spatial=cdmpm.SpatialParams(0.3, 180.0, 0.1, 1.5), pole=0.88, delay=2, ts=12.0, p=30,
        noise=CDProcess.paper_example().noise,
    )
    for seed in (31, 32):
        data = cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=seed)
        res = run(proc, data)
        assert knot_error(res, proc) <= 0.05
        assert abs(res.f - proc.pole) <= 0.005
        assert res.spatial.width == pytest.approx(proc.spatial.width, rel=0.10)


def test_loss_history_is_non_increasing_for_fixed_and_tuned_priors(proc, closed_loop):
    res = run(proc, closed_loop[1], n_iter=8, tol=0.0)
    assert len(res.loss_history) == 8
    assert np.all(np.diff(res.loss_history) <= 1e-12 * res.loss_history[0])
    again = run(proc, closed_loop[2], n_iter=8, tol=0.0, regularization=res.regularization)
    assert np.all(np.diff(again.loss_history) <= 1e-12 * again.loss_history[0])


def test_diagnostics_report_the_tuning_and_the_solver(proc, closed_loop):
    tuned = run(proc, closed_loop[1])
    assert tuned.diagnostics.tuning_success is True and "a, b:" in tuned.diagnostics.tuning_message
    assert tuned.diagnostics.solver_fallbacks == 0
    fixed = run(proc, closed_loop[2], regularization=tuned.regularization)
    assert fixed.diagnostics.tuning_success is None and fixed.diagnostics.tuning_message == ""
    # (A singular system and its fall-back are checked on the solver itself in test_core_smoke.py.)


@pytest.mark.parametrize("backend", ["rust", "numpy"])
def test_the_share_prefilter_is_the_pooled_ar_fit_of_the_output_less_the_first_order_response(backend):
    """The normal equations from the scans' lagged dot products (the core's, and the NumPy oracle's) equal the
    least squares on the stacked regressor, at rows with a gap (a missing scan, NaN, reads as 0); a singular
    problem gives None (the ARX filter is then used); bad input is refused naming the argument."""
    from cdmpm.identify import _share_prefilter
    from scipy import signal

    rng = np.random.default_rng(3)
    y, v = rng.normal(size=(150, 7)), rng.normal(size=(150, 7))
    y[75] = np.nan
    h, f, d, na = 0.3, 0.8, 2, 5
    times = np.r_[12:70, 81:150]
    r = np.nan_to_num(y)
    r[d:] -= signal.lfilter([h], [1.0, -f], v[:-d], axis=0)
    X = np.stack([r[times - k] for k in range(1, na + 1)], axis=-1).reshape(-1, na)
    want = -np.linalg.lstsq(X, r[times].reshape(-1), rcond=None)[0]
    np.testing.assert_allclose(_share_prefilter(backend, y, v, h, f, d, na, times), want, rtol=1e-10, atol=1e-12)
    assert _share_prefilter(backend, np.zeros_like(y), np.zeros_like(v), h, f, d, na, times) is None
    assert _share_prefilter(backend, y, v, h, f, d, 0, times) is None
    if backend == "rust":
        from cdmpm import _core

        with pytest.raises(ValueError, match="times"):
            _core.share_prefilter(y, v, h, f, d, na, np.array([3]))
        with pytest.raises(ValueError, match="v"):
            _core.share_prefilter(y, v[:, :3], h, f, d, na, times)
        with pytest.raises(ValueError, match="delay"):
            _core.share_prefilter(y, v, h, f, 0, na, times)


def test_the_refitted_share_prefilter_moves_the_first_lag_share_only_and_reads_the_delay(proc, closed_loop):
    """Nothing but the first-lag share (and its variance) reads the filter it is fitted through; through the
    refitted filter, corrected for what it absorbs, the share reads about 1 at the right delay in closed loop
    (within its interval) and about 0 when the process's delay is one scan longer, as through the ARX filter."""
    data = closed_loop[5]
    refit, arx = run(proc, data), run(proc, data, share_prefilter="arx")
    for name in ("a", "b", "c", "c_als", "residuals"):
        np.testing.assert_array_equal(getattr(refit, name), getattr(arx, name), err_msg=name)
    assert refit.f == arx.f and refit.spatial == arx.spatial
    assert refit.first_lag_share != arx.first_lag_share
    for res in (refit, arx):
        assert abs(res.first_lag_share - 1.0) < 3 * res.first_lag_share_se
    late = dataclasses.replace(proc, delay=proc.delay + 1)
    for seed in range(2):
        sim = cdmpm.simulate(late, 400, warmup=200, seed=seed)
        res = run(proc, sim, share_prefilter="refit")
        assert abs(res.first_lag_share) < 0.3 and 1.0 - res.first_lag_share > 5 * res.first_lag_share_se
    # Dead bins and missing scans: the filter is fitted on the rows the other fits use.
    y = data.y.copy()
    y[:, :5], y[100:103], y[250, 40] = np.nan, np.nan, np.nan
    res = identify(y, data.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
                   share_prefilter="refit")
    assert abs(res.first_lag_share - 1.0) < 3 * res.first_lag_share_se


def test_rust_and_numpy_backends_agree(proc, closed_loop):
    data = closed_loop[3]
    kw = dict(n_iter=3, tol=0.0)
    tuned = run(proc, data, backend="rust", **kw)
    tuned_ref = run(proc, data, backend="numpy", **kw)
    # The priors' tuning is a different optimiser in each backend (the core's quasi-Newton method, scipy's
    # L-BFGS-B): the same optimum to the tuning's tolerance ...
    np.testing.assert_allclose(tuned.loss_history, tuned_ref.loss_history, rtol=1e-5)
    np.testing.assert_allclose(tuned.c, tuned_ref.c, rtol=1e-3, atol=1e-3 * np.abs(tuned_ref.c).max())
    assert tuned.f == pytest.approx(tuned_ref.f, abs=1e-4)
    # ... and under the same priors, everything else to rounding.
    kw["regularization"] = tuned.regularization
    rust = run(proc, data, backend="rust", **kw)
    ref = run(proc, data, backend="numpy", **kw)
    np.testing.assert_allclose(rust.loss_history, ref.loss_history, rtol=1e-9)
    np.testing.assert_allclose(rust.a, ref.a, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(rust.b, ref.b, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(rust.c, ref.c, rtol=1e-6, atol=1e-9)
    assert rust.f == pytest.approx(ref.f, abs=1e-7)
    # theta_S itself can sit where the fit is flat (divergence near 0 trades with gain and attenuation), so the
    # two optimisers are compared on the response they fit and on its cost.
    knots = [cdmpm.spatial_knots(r.spatial, proc.bin_width, proc.p) for r in (rust, ref)]
    np.testing.assert_allclose(knots[0], knots[1], rtol=0, atol=1e-4 * np.abs(knots[1]).max())
    assert rust.diagnostics.spatial_fit_cost <= 1.01 * ref.diagnostics.spatial_fit_cost + 1e-12
    np.testing.assert_allclose(rust.noise_cov, ref.noise_cov, rtol=1e-8, atol=1e-14)
    # The standard errors come from the same normal equations and sums of squares in both.
    np.testing.assert_allclose(rust.a_se, ref.a_se, rtol=1e-6)
    np.testing.assert_allclose(rust.c_se, ref.c_se, rtol=1e-5)
    assert rust.f_se == pytest.approx(ref.f_se, rel=1e-4)
    # The first-lag share through the refitted filter (its AR fit in the core, and the oracle's): the inputs
    # already differ by the knots' 1e-6, and the correction 1 / k (about 1.6) amplifies that.
    rust, ref = (run(proc, data, backend=b, share_prefilter="refit", **kw) for b in ("rust", "numpy"))
    assert rust.first_lag_share == pytest.approx(ref.first_lag_share, abs=2e-6)
    assert rust.first_lag_share_se == pytest.approx(ref.first_lag_share_se, rel=1e-5)


def test_results_are_bit_identical_on_identical_input(proc, closed_loop):
    data = closed_loop[4]
    one, two = run(proc, data), run(proc, data)
    assert np.array_equal(one.c, two.c) and np.array_equal(one.b, two.b) and one.f == two.f


def test_identifier_estimator_contract(proc, open_loop):
    est = cdmpm.ClosedLoopIdentifier(centres=proc.centres, bin_width=proc.bin_width, delay=2)
    assert est.get_params()["na"] == 20
    assert est.fit(open_loop[0].y, open_loop[0].u) is est
    assert knot_error(est.result_, proc) <= 0.05


def test_inputs_are_not_modified(proc, open_loop):
    y = np.asfortranarray(open_loop[0].y)
    u = open_loop[0].u[:, :].copy()
    y0, u0 = y.copy(), u.copy()
    identify(y, u, centres=proc.centres, bin_width=proc.bin_width, delay=2)
    assert np.array_equal(y, y0) and np.array_equal(u, u0)


@pytest.mark.parametrize(
    "change, error, match",
    [
        (dict(u=np.zeros((400, 73))), cdmpm.DimensionError, "centres"),
        (dict(y=np.zeros((399, 222))), cdmpm.DimensionError, "same number of scans"),
        (dict(y=np.zeros(222)), cdmpm.DimensionError, "y must be two-dimensional"),
        (dict(delay=0), cdmpm.ParameterError, "delay"),
        (dict(na=-1), cdmpm.ParameterError, "na"),
        (dict(bin_width=0.0), cdmpm.ParameterError, "bin_width"),
        (dict(regularization="ridge"), cdmpm.ParameterError, "regularization"),
        (dict(noise_prior="no"), cdmpm.ParameterError, "noise_prior"),
        (dict(backend="fortran"), cdmpm.ParameterError, "backend"),
        (dict(share_prefilter="window"), cdmpm.ParameterError, "share_prefilter"),
        (dict(y=np.random.default_rng(1).normal(size=(60, 222)), u=np.random.default_rng(0).normal(size=(60, 74))),
         cdmpm.NotIdentifiableError,
         "usable regression rows"),
        (dict(u=np.ones((400, 74))), cdmpm.NotIdentifiableError, "constant"),
        (dict(u=np.full((400, 74), np.inf)), cdmpm.ParameterError, "u contains infinite"),
        (dict(y=np.full((400, 222), "a")), TypeError, "y must hold real numbers"),
    ],
)
def test_bad_input_raises_clear_errors(proc, open_loop, change, error, match):
    kw = dict(y=open_loop[0].y, u=open_loop[0].u, centres=proc.centres, bin_width=proc.bin_width, delay=2)
    kw.update(change)
    with pytest.raises(error, match=match):
        identify(kw.pop("y"), kw.pop("u"), **kw)


def test_window_without_excitation_is_flagged(proc, closed_loop):
    quiet = cdmpm.simulate(proc, 400, controller=None, input_std=1e-3, seed=5)
    res = run(proc, quiet)
    assert not res.diagnostics.identifiable and res.diagnostics.excitation < 1.0
    assert run(proc, closed_loop[0]).diagnostics.identifiable  # routine closed-loop data are informative


def test_dead_bins_and_missing_scans_are_left_out(proc, open_loop):
    data = open_loop[1]
    y = data.y.copy()
    y[:, :6] = np.nan  # sheet edges
    y[:, -6:] = np.nan
    y[[100, 101, 250], :] = np.nan  # missing scans
    res = identify(y, data.u, centres=proc.centres, bin_width=proc.bin_width, delay=2)
    used = res.diagnostics.valid_bins
    assert used.sum() == proc.n_bins - 12 and not used[:6].any() and not used[-6:].any()
    assert res.diagnostics.n_usable_times < 348  # rows whose lags reach a missing scan are dropped
    assert knot_error(res, proc) <= 0.08
    assert np.isnan(res.noise_cov[0]).all() and np.isfinite(res.noise_cov[np.ix_(used, used)]).all()


def test_noise_prior_false_leaves_the_noise_model_unpenalised(proc, closed_loop):
    """``noise_prior=False``: no prior on A (its block of step 1 is plain least squares given B and C), B and C
    tuned as before; both backends agree, and the plant and noise model are recovered as well as with it."""
    data = closed_loop[0]
    res = run(proc, data, noise_prior=False)
    assert res.regularization.a is None and res.regularization.b is not None and res.regularization.c is not None
    assert res.diagnostics.tuning_message.startswith("b: ")
    # Each backend's own optimiser of the priors (test_rust_and_numpy_backends_agree): the tuning's tolerance.
    ref = run(proc, data, noise_prior=False, backend="numpy")
    assert ref.regularization.a is None
    np.testing.assert_allclose(res.loss_history, ref.loss_history, rtol=1e-5)
    for name in ("a", "b", "c"):
        got, want = getattr(res, name), getattr(ref, name)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-3 * np.max(np.abs(want)), err_msg=name)
    assert res.f == pytest.approx(ref.f, abs=1e-4)
    with_prior = run(proc, data)
    assert with_prior.regularization.a is not None
    assert knot_error(res, proc) <= knot_error(with_prior, proc) + 0.02
    true = proc.noise.impulse_response(31)[1:]
    assert np.linalg.norm(res.noise_impulse_response(30) - true) / np.linalg.norm(true) <= 0.1
    # Given priors decide for themselves: a Regularization with an A prior contradicts noise_prior=False.
    with pytest.raises(cdmpm.ParameterError, match="noise_prior"):
        run(proc, data, noise_prior=False, regularization=with_prior.regularization)
    held = run(proc, data, noise_prior=False, regularization=res.regularization)
    assert held.regularization.a is None


def test_a_prior_shape_pulls_the_knots_toward_it_and_the_data_still_decide(proc, closed_loop):
    """``prior_shape``: the priors shrink the knots toward a multiple of the shape instead of toward zero. With the
    plant's own shape the knots' shape error (unit-norm knots against the truth's) falls, median over 40 closed-loop
    windows 0.151 -> 0.115; a wrong shape (the response 1.5 times wider) barely moves the fit (median width +3 %:
    the data dominate the prior). Both backends agree, and the refusals name the argument."""
    unit = lambda c: np.asarray(c, float) / np.linalg.norm(c)  # noqa: E731
    wider = cdmpm.spatial_knots(proc.spatial.replace(width=1.5 * proc.spatial.width), proc.bin_width, proc.p)
    err = {"none": [], "plant": [], "wider": []}
    width = {"none": [], "wider": []}
    for data in closed_loop:
        for name, shape in (("none", None), ("plant", proc.knots), ("wider", wider)):
            res = run(proc, data, prior_shape=shape)
            err[name].append(np.linalg.norm(unit(res.c) - unit(proc.knots)))
            if name in width:
                width[name].append(res.spatial.width)
    assert np.median(err["plant"]) <= 0.85 * np.median(err["none"])
    assert np.mean(np.array(err["plant"]) < np.array(err["none"])) >= 0.75
    assert np.median(width["wider"]) <= 1.10 * proc.spatial.width
    assert abs(np.median(width["wider"]) / np.median(width["none"]) - 1) <= 0.06
    data = closed_loop[0]
    got, ref = run(proc, data, prior_shape=proc.knots), run(proc, data, prior_shape=proc.knots, backend="numpy")
    np.testing.assert_allclose(got.c, ref.c, rtol=0, atol=1e-4 * np.max(np.abs(ref.c)))
    assert got.f == pytest.approx(ref.f, abs=1e-5)
    with pytest.raises(cdmpm.DimensionError, match="prior_shape"):
        run(proc, data, prior_shape=np.ones(proc.p + 1))
    with pytest.raises(cdmpm.ParameterError, match="prior_shape"):
        run(proc, data, prior_shape=np.zeros(proc.p))
    with pytest.raises(cdmpm.ParameterError, match="prior_shape"):
        run(proc, data, prior_shape=np.r_[np.ones(proc.p - 1), np.nan])


def test_known_operating_point_can_replace_window_means(proc, closed_loop):
    data = closed_loop[6]
    rng = np.random.default_rng(3)
    y_off, u_off = 42.0 + rng.normal(size=proc.n_bins), 50.0 + rng.normal(size=proc.n_actuators)
    raw = run(proc, data, detrend=False)
    shifted = identify(data.y + y_off, data.u + u_off, centres=proc.centres, bin_width=proc.bin_width, delay=2,
                       detrend=(y_off, u_off))
    np.testing.assert_allclose(shifted.c, raw.c, rtol=1e-6, atol=1e-9)
    assert shifted.f == pytest.approx(raw.f, abs=1e-6)  # the pole fit is flat: rounding moves it ~1e-8
    with pytest.raises(cdmpm.DimensionError, match="detrend offsets"):
        run(proc, data, detrend=(y_off[:-1], u_off))
    with pytest.raises(TypeError, match="detrend"):
        run(proc, data, detrend="yes")


@pytest.mark.parametrize("point", ["none", "window", "given"])
def test_the_cores_window_preparation_is_numpys_bit_for_bit(point):
    """``_core.prepare_window`` against its NumPy oracle: missing scans, dead and masked bins, every operating point,
    the same bits (the core sums in NumPy's orders)."""
    from cdmpm import _core, reference

    rng = np.random.default_rng(7)
    for trial in range(30):
        N, m, n = int(rng.integers(30, 300)), int(rng.integers(3, 250)), int(rng.integers(2, 60))
        y = rng.standard_normal((N, m)) * rng.uniform(0.01, 100) + rng.uniform(-5, 5, m)
        u = rng.standard_normal((N, n)) * rng.uniform(0.01, 10)
        if trial % 3 == 1:
            y[rng.integers(0, N, 4)] = np.nan  # missing scans
        if trial % 4 == 2:
            y[:, rng.integers(0, m, 2)] = np.nan  # dead bins
            u[rng.integers(0, N, 2)] = np.nan
        mask = None if trial % 5 else rng.random(m) > 0.2
        offsets = (rng.standard_normal(m), rng.standard_normal(n)) if point == "given" else (None, None)
        got = _core.prepare_window(y, u, mask, point, *offsets)
        want = reference.prepare_window(y, u, mask, point, *offsets)
        for g, w in zip(got[:4], want[:4]):
            assert np.array_equal(g, w, equal_nan=True)
        assert got[4:] == want[4:]


def test_the_window_preparation_refuses_what_it_cannot_use():
    from cdmpm import _core

    y, u = np.full((20, 4), np.nan), np.ones((20, 2))
    with pytest.raises(cdmpm.NotIdentifiableError, match="no valid bins"):
        _core.prepare_window(y, u, None, "window")
    y = np.ones((20, 4))
    with pytest.raises(cdmpm.ParameterError, match="y_offset"):
        _core.prepare_window(y, u, None, "given", np.array([np.nan, 0, 0, 0.0]), np.zeros(2))
    with pytest.raises(cdmpm.ParameterError, match="point"):
        _core.prepare_window(y, u, None, "given")  # offsets missing
    with pytest.raises(cdmpm.DimensionError, match="valid_bins"):
        _core.prepare_window(y, u, np.ones(3, bool), "none")
    # Constant data: no scale (identify then says which of y and u is constant).
    assert _core.prepare_window(y, u, None, "none")[4:] == (None, None)
