"""Smoke test of the Rust extension ``cdmpm._core``: it imports, runs, and maps its errors (the comparisons
against the NumPy reference live in the tests of the identification)."""

import numpy as np
import pytest

_core = pytest.importorskip("cdmpm._core")
import cdmpm  # noqa: E402
from cdmpm import errors, reference  # noqa: E402
from cdmpm.model import knots_to_matrix  # noqa: E402


def test_basis_matches_python_model():
    centres = np.array([0.4, 3.1, 5.75, 9.0])
    c = np.array([1.0, 0.6, 0.25, -0.1, 0.02])
    basis = _core.Basis(11, centres, 5)
    assert (basis.n_bins, basis.n_actuators, basis.p) == (11, 4, 5)
    np.testing.assert_allclose(basis.dense(c), knots_to_matrix(c, 11, centres, 5), rtol=0, atol=1e-15)
    x = np.random.default_rng(0).standard_normal((6, 4))
    np.testing.assert_allclose(basis.apply(c, x[:, ::1]), x @ basis.dense(c).T, atol=1e-14)
    yt = np.random.default_rng(1).standard_normal((11, 6)).T  # non-contiguous
    np.testing.assert_allclose(basis.apply_transpose(c, yt), yt @ basis.dense(c), atol=1e-14)


def test_window_runs_and_losses_agree():
    rng = np.random.default_rng(2)
    m, n, N, p = 12, 4, 60, 5
    basis = _core.Basis(m, 3.0 * np.arange(n) + 1.0, p)
    y, u = rng.standard_normal((N, m)), rng.standard_normal((N, n))
    vs = np.ones(N, bool)
    vs[30] = False
    y[30] = np.nan
    w = _core.Window(y, u, basis, 1, 2, 3, np.ones(m, bool), vs)
    a, b, c = np.array([0.3, -0.1]), np.array([1.0, 0.5, 0.2, 0.1]), np.exp(-np.arange(p))
    g1, r1, yy1 = w.step1(c)
    g3, r3, yy3 = w.step3(a, b)
    th = np.concatenate([a, b])
    loss = w.loss(a, b, c)
    assert loss == pytest.approx(yy1 - 2 * th @ r1 + th @ g1 @ th, rel=1e-10)
    assert loss == pytest.approx(yy3 - 2 * c @ r3 + c @ g3 @ c, rel=1e-10)
    assert w.n_rows == m * w.usable_times.size
    cov = w.residual_covariance(a, b, c)
    assert cov.shape == (m, m)
    e = w.residuals(a, b, c)
    assert e.shape == (w.usable_times.size, m)
    assert float(np.sum(e * e)) == pytest.approx(loss, rel=1e-12)
    np.testing.assert_allclose(e.T @ e / e.shape[0], cov, rtol=1e-12, atol=1e-14)
    h, f, sse = w.temporal_fit(a, c, 0.01, 0.99)
    assert 0.01 <= f <= 0.99 and np.isfinite(h) and sse >= 0


def _window_and_oracle(seed: int, n_scans: int, missing_scans, p: int = 4) -> tuple:
    """A core window and its NumPy oracle on random data with two invalid bins (bin 0 all NaN) and the given
    missing scans (the first of them NaN in y), delay 2, na 3, nb 4."""
    from cdmpm.model import basis_matrices

    rng = np.random.default_rng(seed)
    m, n = 15, 5
    centres = 3.0 * np.arange(n) + 1.2
    y, u = rng.standard_normal((n_scans, m)), rng.standard_normal((n_scans, n))
    vb, vs = np.ones(m, bool), np.ones(n_scans, bool)
    vb[[0, 9]] = False
    vs[list(missing_scans)] = False
    y[:, 0] = np.nan
    y[missing_scans[0]] = np.nan
    w = _core.Window(y, u, _core.Basis(m, centres, p), 2, 3, 4, vb, vs)
    # The oracle's filters run over every scan, so it gets zeros where the core reads nothing.
    ref = reference.NumpyWindow(np.nan_to_num(y), u, basis_matrices(m, centres, p), 2, 3, 4, vb, vs)
    return w, ref


def test_residuals_match_numpy_reference():
    p = 4
    w, ref = _window_and_oracle(5, 70, (25, 40), p)
    a, b, c = np.array([0.2, -0.1, 0.05]), np.linspace(1.0, 0.2, 5), np.exp(-np.arange(p))
    e, e_ref = w.residuals(a, b, c), ref._residuals(a, b, c)
    assert e.shape == e_ref.shape
    np.testing.assert_allclose(e, e_ref, rtol=1e-12, atol=1e-12 * np.abs(e_ref).max())
    np.testing.assert_array_equal(w.usable_times, ref.usable_times)


def test_first_lag_sums_match_numpy_reference():
    """The sums of the first-lag fit over runs of valid scans and valid bins, against the NumPy oracle."""
    p = 4
    w, ref = _window_and_oracle(8, 90, (25, 60), p)
    a, c = np.array([0.2, -0.1, 0.05]), np.exp(-np.arange(p))
    for f in (0.3, 0.9):
        got, want = np.array(w.temporal_lag_sums(a, c, f)), np.array(ref.temporal_lag_sums(a, c, f))
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
        # The first two are the first-order fit's P(f) and Q(f).
        P, Q, syt = w.temporal_profile(a, c, np.array([f]))
        np.testing.assert_allclose(got[[0, 1, 5]], [P[0], Q[0], syt], rtol=1e-12)
    with pytest.raises(errors.DataError):
        w.temporal_lag_sums(a, c, float("nan"))
    with pytest.raises(errors.DimensionError):
        w.temporal_lag_sums(a[:2], c, 0.5)


def test_errors_are_cdmpm_exceptions():
    with pytest.raises(errors.ParameterError):
        _core.Basis(0, np.array([1.0]), 3)
    with pytest.raises(errors.DataError):
        _core.Basis(5, np.array([np.nan]), 3)
    basis = _core.Basis(5, np.array([1.0, 3.0]), 3)
    with pytest.raises(errors.DimensionError):
        basis.dense(np.ones(2))
    with pytest.raises(errors.DimensionError):
        _core.Window(np.zeros((10, 4)), np.zeros((10, 2)), basis, 1, 1, 1, np.ones(4, bool), np.ones(10, bool))
    with pytest.raises(errors.ParameterError):
        _core.lfilter(np.ones(1), np.array([0.0, 1.0]), np.ones((3, 1)))


def test_solve_fit_spatial_lfilter():
    g = np.array([[4.0, 1.0], [1.0, 3.0]])
    x, cond, fallback = _core.solve_regularised(g, np.array([1.0, 2.0]), np.zeros((2, 2)))
    assert not fallback
    np.testing.assert_allclose(x, np.linalg.solve(g, [1.0, 2.0]))
    ev = np.linalg.eigvalsh(g)
    assert cond == pytest.approx(ev[-1] / ev[0])
    x2, cond2, _ = _core.solve_regularised(g, np.array([1.0, 2.0]), np.zeros((2, 2)), condition=False)
    np.testing.assert_array_equal(x2, x)
    assert np.isnan(cond2)
    # A singular system still falls back to the pseudo-inverse (and reports its condition number).
    x3, cond3, fallback3 = _core.solve_regularised(np.ones((2, 2)), np.array([2.0, 2.0]), np.zeros((2, 2)),
                                                   condition=False)
    np.testing.assert_allclose(x3, [1.0, 1.0])
    assert not np.isnan(cond3) and fallback3
    x4, _, fallback4 = reference.solve_regularised(np.ones((2, 2)), np.array([2.0, 2.0]), np.zeros((2, 2)))
    np.testing.assert_allclose(x4, [1.0, 1.0])
    assert fallback4
    from scipy import signal

    xs = np.random.default_rng(3).standard_normal((50, 3))
    np.testing.assert_allclose(
        _core.lfilter(np.array([0.5, 0.2]), np.array([2.0, -0.6]), xs),
        signal.lfilter([0.5, 0.2], [2.0, -0.6], xs, axis=0),
        atol=1e-13,
    )
    from cdmpm.model import SpatialParams, spatial_knots

    truth = (0.38, 269.0, 0.10, 1.5)
    knots = spatial_knots(SpatialParams(*truth), 20.8398, 30)
    th, cost = _core.fit_spatial(knots, 20.8398, np.array([[0.3, 200.0, 0.2, 4.0]]),
                                 np.array([1e-6, 1.0, 0.0, 0.0]), np.array([10.0, 5000.0, 1.0, 50.0]))
    np.testing.assert_allclose(th, truth, rtol=1e-6)
    assert cost < 1e-20


def test_marginal_likelihood_matches_numpy_reference():
    from cdmpm.regularization import KernelPrior, _nlml

    rng = np.random.default_rng(3)
    for trial in range(40):
        na, nb = int(rng.integers(0, 12)), int(rng.integers(1, 30))
        n = na + nb
        X = rng.standard_normal((4 * n + 10, n))
        yv = X @ rng.standard_normal(n) * 0.3 + rng.standard_normal(X.shape[0])
        G, r, yy = X.T @ X, X.T @ yv, float(yv @ yv)
        kind = "dc" if trial % 2 else "tc"
        priors = ([KernelPrior("tc", na, float(rng.uniform(0.01, 2)), float(rng.uniform(0.3, 0.99)))] if na
                  else []) + [KernelPrior(kind, nb, float(rng.uniform(0.01, 2)), float(rng.uniform(0.3, 0.99)),
                                          float(rng.uniform(-0.9, 0.9)) if kind == "dc" else 0.0)]
        value, grad = _core.neg_log_marginal_likelihood(
            G, r, yy, X.shape[0], 0.9, [(p.kind, p.size, p.scale, p.decay, p.corr) for p in priors])
        v0, g0 = _nlml(G, r, yy, X.shape[0], 0.9, priors, gradient=True)
        assert value == pytest.approx(v0, rel=1e-9)
        np.testing.assert_allclose(grad, g0, rtol=1e-7, atol=1e-9 * (1 + np.abs(g0).max()))


def test_tuning_in_the_core_reaches_the_reference_optimum_on_windows(monkeypatch):
    import sys

    import cdmpm
    from cdmpm import regularization

    problems = []
    real = regularization.tune_priors

    def spy(*args, **kw):
        problems.append((args, {k: v for k, v in kw.items() if k != "backend"}))
        return real(*args, **kw)

    monkeypatch.setattr(sys.modules["cdmpm.identify"], "tune_priors", spy)
    proc = cdmpm.CDProcess.paper_example()
    for seed in range(4):
        sim = (cdmpm.simulate(proc, 400, warmup=200, seed=seed) if seed % 2 else
               cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=seed))
        # The NumPy backend's loop calls tune_priors (the core's loop tunes inside its one call).
        cdmpm.identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay,
                       pole_jackknife=False, backend="numpy")
    assert len(problems) == 8  # (a, b) and c of each window
    for args, kw in problems:
        fast, ref = (real(*args, backend=b, **kw) for b in ("rust", "numpy"))
        assert fast.success and ref.success
        # the same optimum to the tuning's tolerance (ftol 1e-9 on the objective)
        assert fast.objective == pytest.approx(ref.objective, rel=1e-7)
        for p, q in zip(fast.priors, ref.priors):
            assert p.decay == pytest.approx(q.decay, abs=2e-3) and p.scale == pytest.approx(q.scale, rel=2e-2)
            assert p.corr == pytest.approx(q.corr, abs=2e-3)


def test_marginal_likelihood_errors_name_the_argument():
    G, r = np.eye(3), np.ones(3)
    with pytest.raises(errors.ParameterError, match="priors"):
        _core.neg_log_marginal_likelihood(G, r, 3.0, 10, 1.0, [("tc", 2, 1.0, 0.5, 0.0)])
    with pytest.raises(errors.ParameterError, match="priors"):
        _core.neg_log_marginal_likelihood(G, r, 3.0, 10, 1.0, [("ss", 3, 1.0, 0.5, 0.0)])
    with pytest.raises(errors.ParameterError, match="s2"):
        _core.neg_log_marginal_likelihood(G, r, 3.0, 10, 0.0, [("tc", 3, 1.0, 0.5, 0.0)])
    with pytest.raises(errors.DimensionError, match="gram"):
        _core.neg_log_marginal_likelihood(np.eye(2), r, 3.0, 10, 1.0, [("tc", 3, 1.0, 0.5, 0.0)])
    # not positive definite: +inf, the tuning steps back
    value, grad = _core.neg_log_marginal_likelihood(-10 * np.eye(3), r, 3.0, 10, 1.0, [("tc", 3, 1.0, 0.5, 0.0)])
    assert value == np.inf and grad is None


def _closed_and_open_loop_windows():
    import importlib

    import cdmpm

    ident = importlib.import_module("cdmpm.identify")
    proc = cdmpm.CDProcess.paper_example()
    out = []
    for seed in range(4):
        sim = (cdmpm.simulate(proc, 400, warmup=200, seed=seed) if seed % 2 else
               cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=seed))
        na = 0 if seed == 2 else 20  # one window without the noise block
        win, *_ = ident._window_for(sim.y, sim.u, proc.centres, proc.p, proc.delay, na, 50, None, True, "rust")
        c0 = cdmpm.spatial_knots(ident._default_init(proc.centres, proc.bin_width, proc.p), proc.bin_width, proc.p)
        out.append((win, c0, na))
    return ident, out


@pytest.mark.parametrize("shaped", [False, True])
@pytest.mark.parametrize("priors", ["kernel", "kernel_process", "fixed", "none"])
def test_the_alternating_loop_in_the_core_follows_the_python_loop(priors, shaped):
    """``Window.alternate`` (one core call, the tuning inside) against the Python loop on the same window: the
    loss to 1e-9 relative, the estimates and the normal equations to the tuning's tolerance; with and without a
    prior shape (``identify(prior_shape=)``, here the plant's knots)."""
    ident, windows = _closed_and_open_loop_windows()
    shape = cdmpm.CDProcess.paper_example().knots if shaped else None
    for win, c0, na in windows:
        reg = priors
        if priors == "fixed":
            reg = ident._alternate(win, _core.solve_regularised, c0, na, 50, c0.size, 5, 1e-6, "kernel")[
                "regularization"]
        ref = ident._alternate(win, _core.solve_regularised, c0, na, 50, c0.size, 5, 1e-6, reg, shape=shape)
        got = ident._alternate_core(win, c0, na, 5, 1e-6, reg, shape)
        if shaped and priors != "none":  # the flat direction: the penalty leaves the shape free
            assert np.max(np.abs(got["P3"] @ shape)) < 1e-9 * np.max(np.abs(got["P3"])) * np.linalg.norm(shape)
        assert got["n_iter"] == ref["n_iter"] and got["converged"] == ref["converged"]
        np.testing.assert_allclose(got["loss"], ref["loss"], rtol=1e-9)
        np.testing.assert_allclose(got["fit"], ref["fit"], rtol=1e-9)
        assert got["s2"] == pytest.approx(ref["s2"], rel=1e-12)
        for key in ("a", "b", "b_raw", "c", "G1", "G3", "P1", "P3", "cov1", "cov3"):
            scale = np.max(np.abs(ref[key])) if ref[key].size else 1.0
            np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=1e-7 * scale, err_msg=key)
        for key in ("cond1", "cond3", "excitation"):
            assert got[key] == pytest.approx(ref[key], rel=1e-6), key
        assert got["solver_fallbacks"] == ref["solver_fallbacks"]
        assert got["tuning_success"] == ref["tuning_success"]
        assert got["tuning_message"] == ref["tuning_message"]
        if priors == "none":
            assert got["regularization"] is None and ref["regularization"] is None
            continue
        for q, r in zip(got["regularization"].to_dict().values(), ref["regularization"].to_dict().values()):
            if r is None:
                assert q is None
                continue
            assert (q["kind"], q["size"]) == (r["kind"], r["size"])
            for k in ("scale", "decay", "corr"):
                assert q[k] == pytest.approx(r[k], rel=1e-6, abs=1e-9), k


def test_the_alternating_loop_in_the_core_refuses_bad_input():
    rng = np.random.default_rng(5)
    m, n, N, p = 12, 4, 80, 5
    basis = _core.Basis(m, 3.0 * np.arange(n) + 1.0, p)
    y = rng.standard_normal((N, m))
    win = _core.Window(y, np.zeros((N, n)), basis, 1, 2, 3, np.ones(m, bool), np.ones(N, bool))
    c0 = np.ones(p)
    with pytest.raises(errors.NotIdentifiableError, match="B = 0"):
        win.alternate(c0, 5, 1e-6, "none")
    win = _core.Window(y, rng.standard_normal((N, n)), basis, 1, 2, 3, np.ones(m, bool), np.ones(N, bool))
    with pytest.raises(errors.DimensionError, match="c0"):
        win.alternate(np.ones(p + 1), 5, 1e-6, "none")
    with pytest.raises(errors.ParameterError, match="priors"):
        win.alternate(c0, 5, 1e-6, "ridge")
    good = (("tc", 2, 1.0, 0.5, 0.0), ("tc", 4, 1.0, 0.5, 0.0), ("dc", p, 1.0, 0.5, 0.5))
    assert win.alternate(c0, 5, 1e-6, good)["priors"] is not None
    with pytest.raises(errors.ParameterError, match="priors"):
        win.alternate(c0, 5, 1e-6, (good[0], good[1], ("dc", p, 1.0, 1.5, 0.5)))  # decay out of (0, 1)
    with pytest.raises(errors.DimensionError, match="priors"):
        win.alternate(c0, 5, 1e-6, (good[0], ("tc", 3, 1.0, 0.5, 0.0), good[2]))
    with pytest.raises(errors.ParameterError, match="n_iter"):
        win.alternate(c0, 0, 1e-6, "none")
    with pytest.raises(errors.DimensionError, match="shape"):
        win.alternate(c0, 5, 1e-6, good, shape=np.ones(p + 1))
    for bad in (np.zeros(p), np.r_[np.ones(p - 1), np.nan]):
        with pytest.raises(errors.ParameterError, match="shape"):
            win.alternate(c0, 5, 1e-6, good, shape=bad)


def test_the_temporal_step_is_the_three_calls_from_one_preparation():
    # temporal_fit, temporal_profile at f -+ delta and temporal_lag_sums at f, bit for bit, on both backends.
    p = 4
    core, oracle = _window_and_oracle(8, 90, (30, 31, 60), p)
    a, c = np.array([0.3, -0.1, 0.05]), np.exp(-np.arange(p))
    for win in (core, oracle):
        (h, f, sse), P, Q, sums = win.temporal_step(a, c, 0.01, 0.99, 1e-3)
        assert (h, f, sse) == tuple(win.temporal_fit(a, c, 0.01, 0.99))
        P3, Q3, _ = win.temporal_profile(a, c, np.array([f - 1e-3, f, f + 1e-3]))
        assert list(P) == list(P3) and list(Q) == list(Q3)
        assert tuple(sums) == tuple(win.temporal_lag_sums(a, c, f))
    got, want = core.temporal_step(a, c, 0.01, 0.99, 1e-3), oracle.temporal_step(a, c, 0.01, 0.99, 1e-3)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-7)
    np.testing.assert_allclose(got[3], want[3], rtol=1e-7)
    with pytest.raises(errors.DataError, match="delta"):
        core.temporal_step(a, c, 0.01, 0.99, float("nan"))


def test_lag_products_and_cross_sums_match_numpy_reference():
    rng = np.random.default_rng(9)
    e, v = rng.standard_normal((60, 13)), rng.standard_normal((60, 13))
    np.testing.assert_allclose(_core.lag_products(e, v, 10), reference.lag_products(e, v, 10), rtol=1e-12)
    np.testing.assert_allclose(_core.lag_products(e, v, 40), reference.lag_products(e, v, 40), rtol=1e-12)
    np.testing.assert_allclose(_core.cross_sums(e, v, 5), reference.cross_sums(e, v, 5), rtol=1e-12, atol=1e-12)
    # Fortran-ordered input reads as its logical values.
    np.testing.assert_allclose(_core.lag_products(np.asfortranarray(e), v, 3), reference.lag_products(e, v, 3),
                               rtol=1e-12)
    with pytest.raises(errors.DimensionError, match="v"):
        _core.lag_products(e, v[:, :-1], 3)
    assert _core.lag_products(e[:0], v[:0], 3).size == 0


def test_the_whitened_spatial_fit_matches_numpy_reference():
    from cdmpm import SpatialParams
    from cdmpm.uncertainty import knots_jacobian, whitener

    rng = np.random.default_rng(10)
    p, bw = 30, 20.84
    truth = np.array([0.0123, 106.0, 0.2, 1.6])
    lower, upper = np.array([-1.0, 1.0, 0.0, 0.0]), np.array([1.0, 1000.0, 1.0, 10.0])
    for k in range(4):
        c = knots_jacobian(truth, bw, p)[0] + 4e-4 * rng.standard_normal(p)
        L = np.tril(rng.standard_normal((p, p))) * 1e-4 + 1e-3 * np.eye(p)
        W = whitener(L @ L.T)
        start = SpatialParams(0.01, 80.0 + 10 * k, 0.1, 1.0)
        got, cost = _core.fit_spatial_whitened(c, np.ascontiguousarray(W), bw, start.as_array(), lower, upper)
        want, want_cost = reference.whitened_fit(c, W, bw, start, lower, upper)
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
        assert cost == pytest.approx(want_cost, rel=1e-8)
    with pytest.raises(errors.DimensionError, match="w"):
        _core.fit_spatial_whitened(c, W[:, :-1].copy(), bw, start.as_array(), lower, upper)
