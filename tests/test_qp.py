"""Tests of the banded QP path (cdmpm.qp) against clarabel, on random QPs, degenerate and infeasible ones, and
the constrained CD-MPC of issue 11 (Example 1 plant, tight rate and bend limits, a measured reel profile)."""

from __future__ import annotations

import cdmpm
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
from cdmpm.mpc import CDMPC, QP_PATHS, MPCConfig
from cdmpm.qp import BandedQP, ClarabelQP

MOVE_TOL = 1e-5  # issue 11: moves to 1e-5
COST_TOL = 1e-8  # and the cost to 1e-8 relative
FEAS_TOL = 1e-6  # every constraint to 1e-6


def _cost(H, g, x) -> float:
    return float(x @ H @ x + 2.0 * g @ x)


def _clarabel(H, A, lo, hi, g) -> tuple[np.ndarray, str]:
    """The reference on the same QP: one-sided rows for the finite bounds."""
    A = sp.csr_matrix(A)
    fu, fl = np.isfinite(hi), np.isfinite(lo)
    C = sp.vstack([A[np.flatnonzero(fu)], -A[np.flatnonzero(fl)]], format="csc")
    d = np.concatenate([hi[fu], -lo[fl]])
    ref = ClarabelQP(H, C, scipy.linalg.cho_factor(H, lower=False))
    x, _, status = ref.solve(g, d)
    return x, status


def _violation(A, lo, hi, x) -> float:
    Ax = sp.csr_matrix(A) @ x
    return float(np.max(np.maximum(Ax - hi, lo - Ax)))


def _assert_same_optimum(H, A, lo, hi, g, res) -> None:
    assert res.certified, res
    x_ref, status = _clarabel(H, A, lo, hi, g)
    assert status == "Solved"
    assert _violation(A, lo, hi, res.x) <= FEAS_TOL
    assert np.max(np.abs(res.x - x_ref)) <= MOVE_TOL
    J, J_ref = _cost(H, g, res.x), _cost(H, g, x_ref)
    assert abs(J - J_ref) <= COST_TOL * max(abs(J_ref), 1.0)


# -- generic banded QPs --------------------------------------------------------------------------------------------


def _random_banded_qp(rng, n=60, bw=4, n_dense=2):
    """A random SPD banded H (in a shuffled variable order), local rows, a few dense rows, and random bounds."""
    B = np.zeros((n, n))
    for k in range(bw + 1):
        v = rng.normal(size=n - k)
        B += np.diag(v, k) + (np.diag(v, -k) if k else 0)
    H = B @ B.T / bw + 0.1 * np.eye(n)  # banded with 2 bw, positive definite
    perm = rng.permutation(n)
    inv = np.argsort(perm)
    H = H[np.ix_(inv, inv)]  # variable perm[i] of the shuffled problem is variable i of the banded one
    rows = []
    for i in range(n):  # bounds, differences, second differences in the banded order
        e = np.zeros(n)
        e[perm[i]] = 1.0
        rows.append(e)
        if i + 1 < n:
            e = np.zeros(n)
            e[perm[i + 1]], e[perm[i]] = 1.0, -1.0
            rows.append(e)
    for _ in range(n_dense):
        rows.append(rng.normal(size=n) / n)
    A = np.array(rows)
    g = 3.0 * rng.normal(size=n)
    x_u = -np.linalg.solve(H, g)
    # Bounds around a fraction of the unconstrained minimiser's row values: many bind.
    c = A @ x_u
    width = np.abs(rng.normal(size=A.shape[0])) * 0.3 * (1 + np.abs(c))
    centre = 0.5 * c
    return H, A, centre - width, centre + width, g, perm


@pytest.mark.parametrize("seed", range(6))
def test_random_banded_qps_match_clarabel(seed):
    rng = np.random.default_rng(seed)
    H, A, lo, hi, g, perm = _random_banded_qp(rng)
    qp = BandedQP(H, A, order=perm)
    assert qp.bandwidth <= 8 and qp.dense_rows.size == 2  # the order is found banded; dense rows go to Woodbury
    res = qp.solve(g, lo, hi)
    assert res.max_violation <= 1e-9 and res.stationarity <= 1e-9
    _assert_same_optimum(H, A, lo, hi, g, res)
    # The multipliers have the sign of their side and vanish off the bounds.
    Ax = A @ res.x
    assert np.all(res.y[Ax < hi - 1e-7] <= 0) and np.all(res.y[Ax > lo + 1e-7] >= 0)


def test_default_order_finds_the_band_and_one_sided_rows_work():
    rng = np.random.default_rng(11)
    H, A, lo, hi, g, _ = _random_banded_qp(rng)
    lo[::3] = -np.inf  # one-sided rows
    hi[1::3] = np.inf
    qp = BandedQP(H, A)  # reverse Cuthill-McKee
    assert qp.bandwidth < H.shape[0] // 2
    _assert_same_optimum(H, A, lo, hi, g, qp.solve(g, lo, hi))


def test_degenerate_duplicate_and_implied_rows():
    """Rows repeated and rows implied by others (as bend rows can be) make the active set rank deficient."""
    rng = np.random.default_rng(5)
    H, A, lo, hi, g, perm = _random_banded_qp(rng, n_dense=0)
    qp0 = BandedQP(H, A, order=perm)
    x0 = qp0.solve(g, lo, hi).x
    act = np.flatnonzero(np.minimum(hi - A @ x0, A @ x0 - lo) < 1e-9)
    assert act.size >= 5
    # Each active row twice, and the sum of two active rows held at its value (implied by them, and binding).
    # Rows that x0 satisfies keep x0 the optimum, so the answer must not move.
    i, j = act[0], act[1]
    v = (A[i] + A[j]) @ x0
    A2 = np.vstack([A, A[act], A[i] + A[j]])
    lo2 = np.concatenate([lo, lo[act], [v - 1.0]])
    hi2 = np.concatenate([hi, hi[act], [v]])
    res = BandedQP(H, A2, order=perm).solve(g, lo2, hi2)
    _assert_same_optimum(H, A2, lo2, hi2, g, res)
    assert np.max(np.abs(res.x - x0)) < 1e-7  # the added rows only repeat what held already


def test_infeasible_problem_is_reported_not_answered():
    rng = np.random.default_rng(2)
    H, A, lo, hi, g, perm = _random_banded_qp(rng, n_dense=0)
    # x_p in [0, 1] and x_p - x_q in [5, 6] and x_q in [0, 1]: no point satisfies all three.
    p, q = perm[0], perm[1]
    lo[0], hi[0] = 0.0, 1.0  # row 0 is the bound on perm[0]
    lo[2], hi[2] = 0.0, 1.0  # row 2 is the bound on perm[1]
    lo[1], hi[1] = 5.0, 6.0  # row 1 is x_{perm[1]} - x_{perm[0]}
    assert A[0, p] == 1 and A[2, q] == 1 and A[1, q] == 1 and A[1, p] == -1
    res = BandedQP(H, A, order=perm, max_ipm=30, max_newton=20).solve(g, lo, hi)
    assert not res.certified and res.status == "not certified"
    assert res.max_violation > 1e-3


def test_augmented_lagrangian_stage_alone_is_exact():
    """Stage 3 (the fallback inside the banded path), run from a cold start, certifies the same optimum."""
    rng = np.random.default_rng(8)
    H, A, lo, hi, g, perm = _random_banded_qp(rng)
    qp = BandedQP(H, A, order=perm)
    q = 2.0 * g[qp.order]
    x, y, ok, steps = qp._core.augmented_lagrangian(q, lo, hi, np.zeros(qp.n), np.zeros(qp.n_rows))
    assert ok and steps > 0
    xo = np.empty(qp.n)
    xo[qp.order] = x
    ref = qp.solve(g, lo, hi)
    assert np.max(np.abs(xo - ref.x)) < 1e-8


def test_bad_input_is_refused():
    H = np.eye(3)
    A = np.eye(3)
    with pytest.raises(ValueError, match="columns"):
        BandedQP(H, np.eye(4))
    with pytest.raises(ValueError, match="permutation"):
        BandedQP(H, A, order=[0, 0, 1])
    with pytest.raises(ValueError, match="P"):  # a Hessian that is not positive definite
        BandedQP(-H, A)
    qp = BandedQP(H, A)
    with pytest.raises(ValueError, match="lo < hi"):
        qp.solve(np.zeros(3), np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="g must be finite"):
        qp.solve(np.array([0.0, np.nan, 0.0]), -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="g must have shape"):
        qp.solve(np.zeros(4), -np.ones(3), np.ones(3))


def test_a_pickled_solver_gives_the_same_bits():
    """A controller is copied to workers (studies with n_jobs): its banded path travels as its matrices."""
    import pickle

    rng = np.random.default_rng(3)
    H, A, lo, hi, g, perm = _random_banded_qp(rng)
    qp = BandedQP(H, A, order=perm)
    copy = pickle.loads(pickle.dumps(qp))
    a, b = qp.solve(g, lo, hi), copy.solve(g, lo, hi)
    assert a.certified and np.array_equal(a.x, b.x) and np.array_equal(a.y, b.y)
    assert copy.bandwidth == qp.bandwidth and np.array_equal(copy.dense_rows, qp.dense_rows)


# -- the CD-MPC ----------------------------------------------------------------------------------------------------


def _issue_11(n_bins: int, n_actuators: int | None = None):
    """Issue 11's reproduction: the reel moisture profile (centred, std 0.5) on a plant of n_bins bins."""
    if n_actuators is None:
        proc = cdmpm.CDProcess.paper_example()
    else:
        spacing = n_bins / n_actuators
        centres = (np.arange(n_actuators) + 0.5) * spacing
        proc = cdmpm.CDProcess(n_bins=n_bins, centres=centres, bin_width=5.0,
                               spatial=cdmpm.SpatialParams(0.4, 60.0, 0.1, 1.5), pole=0.9, delay=2, p=30,
                               noise=cdmpm.CDProcess.paper_example().noise)
    reel = cdmpm.datasets.reel_moisture_profile().resample(proc.n_bins)
    dist = reel - reel.mean()
    cfg = MPCConfig(du_max=0.05, bend_max=0.2, u_min=-1, u_max=1)
    return proc, cfg, 0.5 * dist / dist.std()


def _check_against_clarabel(ctrl: CDMPC, every: int) -> dict:
    """Wrap ctrl.solve: every step's constraints, and every ``every``-th step against clarabel."""
    worst = {"violation": -np.inf, "move": 0.0, "cost": 0.0, "compared": 0}
    solve = ctrl.solve

    def checked(g, u_prev, **kw):
        sol = solve(g, u_prev, **kw)
        worst["violation"] = max(worst["violation"], ctrl.violation(sol.moves, u_prev))
        if ctrl.n_steps % every == 0:
            ref = solve(g, u_prev, force_clarabel=True)
            assert ref.status in ("Solved", "AlmostSolved")
            worst["move"] = max(worst["move"], float(np.max(np.abs(sol.moves - ref.moves))))
            J, J_ref = _cost(ctrl.hessian, g, sol.moves.ravel()), _cost(ctrl.hessian, g, ref.moves.ravel())
            worst["cost"] = max(worst["cost"], abs(J - J_ref) / max(abs(J_ref), 1.0))
            worst["compared"] += 1
        return sol

    ctrl.solve = checked  # type: ignore[method-assign]
    return worst


def test_issue_11_reproduction_paper_size_matches_clarabel():
    """200 scans of the reproduction: rate and bend limits bind on (nearly) every step, the banded path solves
    them all, and its moves are clarabel's (every 5th step compared; all steps checked for feasibility)."""
    proc, cfg, dist = _issue_11(222)
    ctrl = CDMPC(proc, cfg)
    worst = _check_against_clarabel(ctrl, every=5)
    sim = cdmpm.simulate(proc, 200, controller=ctrl, disturbance=dist, seed=0)
    assert sim.active["du_max"].mean() > 0.95 and sim.active["bend_max"].mean() > 0.9
    counts = sim.solver.path_counts()
    assert sum(counts.values()) == 200 and counts["banded"] >= 198, counts
    assert sim.solver.n_fallback == counts["clarabel"]  # a clarabel step here is always a fallback
    assert worst["compared"] == 40
    assert worst["violation"] <= FEAS_TOL
    assert worst["move"] <= MOVE_TOL, worst
    assert worst["cost"] <= COST_TOL, worst


def test_issue_11_reproduction_reduced_large_size_matches_clarabel():
    """A few steps at a reduced large size (1000 bins, 150 actuators, 600 moves)."""
    proc, cfg, dist = _issue_11(1000, 150)
    ctrl = CDMPC(proc, cfg)
    worst = _check_against_clarabel(ctrl, every=1)
    sim = cdmpm.simulate(proc, 3, controller=ctrl, disturbance=dist, seed=0)
    assert sim.solver.path_counts()["banded"] == 3
    assert worst["compared"] == 3 and worst["violation"] <= FEAS_TOL
    assert worst["move"] <= MOVE_TOL and worst["cost"] <= COST_TOL, worst


def test_degenerate_bound_and_rate_limit_on_the_same_value():
    """u(t-1) at u_max - du_max: the first move's bound and rate limit are the same constraint."""
    proc = cdmpm.CDProcess.paper_example()
    cfg = MPCConfig(u_min=-1.0, u_max=1.0, du_max=0.3, bend_max=5.0, horizon=10, control_horizon=2)
    ctrl = CDMPC(proc, cfg)
    u_prev = np.full(proc.n_actuators, cfg.u_max - cfg.du_max)
    ctrl.reset(u_prev)
    g, up = ctrl.qp_data(np.full(proc.n_bins, -5.0))  # drives every actuator up, into both limits
    sol = ctrl.solve(g, up)
    ref = ctrl.solve(g, up, force_clarabel=True)
    assert sol.path == "banded" and np.allclose(sol.moves[0], cfg.u_max, atol=1e-9)
    lo, hi = ctrl.constraint_limits(up)
    assert np.sum(np.isclose(ctrl._rows @ sol.moves.ravel(), hi, atol=1e-9)) > proc.n_actuators  # both bind
    assert np.max(np.abs(sol.moves - ref.moves)) <= MOVE_TOL
    assert _cost(ctrl.hessian, g, sol.moves.ravel()) == pytest.approx(_cost(ctrl.hessian, g, ref.moves.ravel()),
                                                                      rel=COST_TOL)


def test_infeasible_step_falls_back_to_clarabel_which_reports_it():
    """u(t-1) far above u_max with a small rate limit: no first move is feasible. The banded path cannot
    certify, clarabel runs (a counted fallback), reports the infeasibility, and the profile is held."""
    proc = cdmpm.CDProcess.paper_example()
    ctrl = CDMPC(proc, MPCConfig(u_min=-1.0, u_max=1.0, du_max=0.1, horizon=8, control_horizon=2))
    u_prev = np.full(proc.n_actuators, 3.0)
    ctrl._banded.max_ipm, ctrl._banded.max_newton = 30, 10  # keep the doomed attempt short
    sol = ctrl.solve(np.zeros(ctrl.control_horizon * proc.n_actuators), u_prev)
    assert sol.fallback and sol.path == "clarabel" and sol.used_clarabel
    assert "Infeasible" in sol.status
    assert np.array_equal(sol.moves[0], u_prev)


def test_simulator_reports_paths_and_fallbacks():
    proc, cfg, dist = _issue_11(222)
    ctrl = CDMPC(proc, cfg.replace(horizon=10, control_horizon=2))
    real = ctrl._banded.solve
    calls = {"n": 0}

    def flaky(g, lo, hi, **kw):  # every third banded solve "fails" to certify: clarabel takes over, counted
        calls["n"] += 1
        res = real(g, lo, hi, **kw)
        if calls["n"] % 3 == 0:
            res.certified = False
        return res

    ctrl._banded.solve = flaky  # type: ignore[method-assign]
    sim = cdmpm.simulate(proc, 12, controller=ctrl, disturbance=dist, seed=0,
                         realism=cdmpm.Realism(missing_scans=(5,)))
    st = sim.solver
    counts = st.path_counts()
    assert set(counts) == set(QP_PATHS) and sum(counts.values()) == 12
    assert counts["missing scan"] == 1 and st.path[5] == QP_PATHS.index("missing scan")
    assert st.n_fallback == counts["clarabel"] == calls["n"] // 3 > 0
    assert np.array_equal(st.used_clarabel, st.path == QP_PATHS.index("clarabel"))
    assert "fallbacks" in st.summary()
    # Without the banded path every constrained step is clarabel's, and none is a fallback.
    plain = cdmpm.simulate(proc, 4, controller=CDMPC(proc, cfg, fast_qp=False), disturbance=dist, seed=0)
    assert plain.solver.path_counts()["clarabel"] == 4 and plain.solver.n_fallback == 0


@pytest.mark.slow
def test_issue_11_acceptance_2000_scans_every_step_against_clarabel():
    """The acceptance study: 2,000 scans, every constraint to 1e-6 and every step's moves to clarabel's."""
    proc, cfg, dist = _issue_11(222)
    ctrl = CDMPC(proc, cfg)
    worst = _check_against_clarabel(ctrl, every=1)
    sim = cdmpm.simulate(proc, 2000, controller=ctrl, disturbance=dist, seed=0)
    assert worst["compared"] == 2000 and sim.solver.n_failed == 0
    assert worst["violation"] <= FEAS_TOL
    assert worst["move"] <= MOVE_TOL and worst["cost"] <= COST_TOL, worst


def test_core_csr_product_has_scipys_bits_and_refuses_bad_arrays():
    import pickle

    from cdmpm import _core

    rng = np.random.default_rng(5)
    for shape in ((884, 296), (296, 884), (0, 7), (7, 0)):
        M = sp.random(*shape, density=0.05, random_state=rng, format="csr")
        C = _core.CsrMatrix(M.shape, M.indptr.astype(np.int64), M.indices.astype(np.int64), M.data)
        x = rng.standard_normal(shape[1])
        np.testing.assert_array_equal(C.matvec(x), M @ x)
        np.testing.assert_array_equal(pickle.loads(pickle.dumps(C)).matvec(x), M @ x)
    with pytest.raises(cdmpm.DimensionError, match="x"):
        C.matvec(np.ones(3))
    ip, ix = np.array([0, 1, 2], np.int64), np.array([0, 5], np.int64)
    with pytest.raises(cdmpm.ParameterError, match="indices"):
        _core.CsrMatrix((2, 3), ip, ix, np.ones(2))
    with pytest.raises(cdmpm.ParameterError, match="indptr"):
        _core.CsrMatrix((2, 3), np.array([0, 2, 1], np.int64), np.array([0, 1], np.int64), np.ones(2))
    with pytest.raises(cdmpm.DataError, match="data"):
        _core.CsrMatrix((2, 3), ip, np.array([0, 1], np.int64), np.array([1.0, np.nan]))
