"""Tests of the CD-MPC: the condensed QP, the shortcut against clarabel, constraints, and disturbance rejection."""

from __future__ import annotations

import cdmpm
import numpy as np
import pytest
from cdmpm.errors import DimensionError, ParameterError
from cdmpm.mpc import CDMPC, CONSTRAINT_TYPES, MPCConfig, second_difference
from scipy.optimize import nnls

TOL = 1e-6


@pytest.fixture(scope="module")
def process():
    return cdmpm.CDProcess.paper_example()


@pytest.fixture(scope="module")
def mpc(process):
    return CDMPC(process)


def _feasibility(cfg: MPCConfig, U: np.ndarray, u_prev: np.ndarray) -> dict:
    """Signed margins (<= 0 when satisfied) of every constraint type over all moves."""
    du = np.diff(U, axis=0, prepend=u_prev[None])
    mean = U.mean(axis=1)
    bend = U[:, :-2] - 2 * U[:, 1:-1] + U[:, 2:]
    return {
        "u_min": cfg.u_min - U.min(),
        "u_max": U.max() - cfg.u_max,
        "du_max": np.abs(du).max() - cfg.du_max,
        "avg_min": cfg.avg_min - mean.min(),
        "avg_max": mean.max() - cfg.avg_max,
        "bend_max": np.abs(bend).max() - cfg.bend_max,
    }


def _cost(ctrl: CDMPC, g: np.ndarray, U: np.ndarray) -> float:
    x = U.ravel()
    return float(x @ ctrl.hessian @ x + 2 * g @ x)


def _kkt_residual(ctrl: CDMPC, g: np.ndarray, u_prev: np.ndarray, U: np.ndarray) -> float:
    """Relative stationarity residual with nonnegative multipliers on the active rows: ~0 only at the optimum."""
    x = U.ravel()
    A = ctrl._A.toarray()
    b = ctrl.constraint_bounds(u_prev)
    grad = 2 * (ctrl.hessian @ x + g)
    act = b - A @ x < 1e-7
    if not act.any():
        return float(np.linalg.norm(grad) / max(1.0, np.linalg.norm(g)))
    _lam, res = nnls(A[act].T, -grad, maxiter=20 * act.sum())
    return float(res / max(1.0, np.linalg.norm(grad)))


# -- configuration -------------------------------------------------------------------------------------------------


def test_config_defaults_are_table_2():
    c = MPCConfig()
    assert (c.q1, c.q2, c.q3, c.q4) == (0.40, 0.25, 0.17, 0.14)
    assert (c.horizon, c.control_horizon) == (25, 4)
    assert (c.u_min, c.u_max, c.du_max, c.avg_min, c.avg_max, c.bend_max) == (-20, 20, 15, -1, 1, 30)
    assert (c.y_target, c.u_target) == (0.0, 0.0)
    with pytest.raises(AttributeError):
        c.q1 = 1.0  # frozen


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"q1": -1.0}, "q1"),
        ({"q2": 0.0, "q3": 0.0}, "q2"),
        ({"horizon": 0}, "horizon"),
        ({"control_horizon": 30}, "control_horizon"),
        ({"u_min": 5.0, "u_max": 5.0}, "u_min"),
        ({"du_max": 0.0}, "du_max"),
        ({"avg_min": 2.0, "avg_max": 1.0}, "avg_min"),
        ({"avg_min": 30.0, "avg_max": 40.0}, "average"),
        ({"bend_max": -1.0}, "bend_max"),
        ({"q4": float("nan")}, "q4"),
        ({"y_target": [np.inf]}, "y_target"),
    ],
)
def test_config_validation_names_the_argument(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        MPCConfig(**kwargs)


def test_config_type_errors():
    with pytest.raises(TypeError, match="q1"):
        MPCConfig(q1="0.4")
    with pytest.raises(TypeError, match="process"):
        CDMPC("not a process")


def test_target_shapes_checked(process):
    with pytest.raises(DimensionError, match="y_target"):
        CDMPC(process, MPCConfig(y_target=[0.0, 1.0]))
    with pytest.raises(DimensionError, match="valid_bins"):
        CDMPC(process, valid_bins=np.ones(5, dtype=bool))


def test_second_difference():
    D = second_difference(5)
    u = np.arange(5.0) ** 2
    assert np.allclose(D @ u, 2.0)
    assert np.allclose(D @ np.arange(5.0), 0.0)


# -- the condensed QP is the stated cost ---------------------------------------------------------------------------


def _explicit_cost(ctrl: CDMPC, y: np.ndarray, U: np.ndarray) -> float:
    """SPEC section 3's cost by simulating the nominal model over the horizon, step by step."""
    cfg, f, h, d = ctrl.config, ctrl.f, ctrl.h, ctrl.delay
    past = ctrl._past.copy()  # u(t-d) .. u(t-1)
    z = f * ctrl._z_prev + h * past[0]
    dhat = y - ctrl.G @ z
    Hu, Hp = U.shape[0], cfg.horizon

    def u_at(k):  # u(t + k) for any k >= -d
        return past[d + k] if k < 0 else U[min(k, Hu - 1)]

    J = 0.0
    zi = z
    for i in range(1, Hp + 1):
        zi = f * zi + h * u_at(i - d)
        J += cfg.q1 * np.sum((ctrl.G @ zi + dhat - cfg.y_target) ** 2)
    D = second_difference(ctrl.n_actuators)
    for j in range(Hu):
        du = U[j] - u_at(j - 1)
        J += cfg.q2 * du @ du + cfg.q3 * np.sum((U[j] - cfg.u_target) ** 2) + cfg.q4 * np.sum((D @ U[j]) ** 2)
    return J


@pytest.mark.parametrize("delay", [1, 2, 4])
def test_condensed_cost_matches_explicit_prediction(process, delay):
    proc = process.replace(delay=delay)
    ctrl = CDMPC(proc, MPCConfig(horizon=12, control_horizon=3, y_target=0.05, u_target=0.1))
    rng = np.random.default_rng(3)
    for _ in range(5):  # leave a nonzero state and history behind
        ctrl.step(rng.normal(size=proc.n_bins))
    y = rng.normal(size=proc.n_bins)
    g, _ = ctrl.qp_data(y)
    U0 = np.zeros((3, proc.n_actuators))
    J0 = _explicit_cost(ctrl, y, U0)
    for _ in range(3):
        U = rng.normal(size=U0.shape)
        x = U.ravel()
        assert _explicit_cost(ctrl, y, U) - J0 == pytest.approx(x @ ctrl.hessian @ x + 2 * g @ x, rel=1e-10)


# -- shortcut and clarabel -----------------------------------------------------------------------------------------


def test_shortcut_and_clarabel_agree_when_unconstrained(mpc, process):
    rng = np.random.default_rng(0)
    mpc.reset()
    for _ in range(3):
        y = 0.1 * rng.normal(size=process.n_bins)
        g, u_prev = mpc.qp_data(y)
        fast = mpc.solve(g, u_prev)
        ref = mpc.solve(g, u_prev, force_clarabel=True)
        assert not fast.used_clarabel and ref.used_clarabel and ref.status == "Solved"
        assert np.max(np.abs(fast.moves - ref.moves)) < TOL
        mpc.step(y)


def _binding_cases(process):
    x = np.arange(process.n_bins)
    big = 40 * np.sin(2 * np.pi * x / 60)
    return {
        "bounds": (MPCConfig(), big, ("u_min", "u_max")),
        "rate": (MPCConfig(du_max=0.05), 3 * np.sin(2 * np.pi * x / 60), ("du_max",)),
        "average": (MPCConfig(avg_min=-0.2, avg_max=0.2), np.full(process.n_bins, 2.0), ("avg_min",)),
        "bend": (MPCConfig(bend_max=0.05), 2 * np.sin(2 * np.pi * x / 9), ("bend_max",)),
    }


@pytest.mark.parametrize("case", ["bounds", "rate", "average", "bend"])
def test_binding_constraints_reach_bounds_and_are_optimal(process, case):
    cfg, y, expected = _binding_cases(process)[case]
    ctrl = CDMPC(process, cfg)
    g, u_prev = ctrl.qp_data(y)
    unc = ctrl.unconstrained(g)
    assert ctrl.violation(unc, u_prev) > 1e-3  # the shortcut is infeasible here
    sol = ctrl.solve(g, u_prev)
    assert sol.path == "banded" and sol.status == "optimal" and not sol.fallback and sol.iterations > 0
    ref = ctrl.solve(g, u_prev, force_clarabel=True)
    assert ref.used_clarabel and ref.status == "Solved" and ref.iterations > 0
    assert np.max(np.abs(ref.moves - sol.moves)) < 1e-5
    assert _cost(ctrl, g, sol.moves) == pytest.approx(_cost(ctrl, g, ref.moves), rel=1e-8)
    margins = _feasibility(cfg, sol.moves, u_prev)
    assert max(margins.values()) <= TOL
    for name in expected:
        assert margins[name] > -TOL, f"{name} should bind: margin {margins[name]}"
        prev = np.vstack([u_prev[None], sol.moves[:-1]])
        assert any(ctrl._active(sol.moves[j], prev[j])[name] for j in range(len(sol.moves))), name
    assert _kkt_residual(ctrl, g, u_prev, sol.moves) < 1e-6
    # The same QP solved twice (warm solver object, fresh data update) gives the same answer.
    again = ctrl.solve(g, u_prev, force_clarabel=True)
    assert np.max(np.abs(again.moves - ref.moves)) < TOL


def test_disabled_shortcut_sends_every_step_to_clarabel(process):
    ctrl = CDMPC(process, MPCConfig(use_shortcut=False, horizon=8, control_horizon=2))
    fast = CDMPC(process, MPCConfig(horizon=8, control_horizon=2))
    rng = np.random.default_rng(1)
    for _ in range(3):
        y = 0.1 * rng.normal(size=process.n_bins)
        a, b = ctrl.step(y), fast.step(y)
        assert a.used_clarabel and not b.used_clarabel
        assert np.max(np.abs(a.moves - b.moves)) < TOL
    assert ctrl.n_clarabel == 3 and fast.n_clarabel == 0


def test_missing_scan_holds_the_profile(process):
    ctrl = CDMPC(process)
    first = ctrl.step(np.full(process.n_bins, 0.5)).moves[0]
    held = ctrl.step(np.full(process.n_bins, np.nan))
    assert held.status == "missing scan" and np.array_equal(held.moves[0], first)


def test_invalid_bins_are_ignored(process):
    valid = np.ones(process.n_bins, dtype=bool)
    valid[:10] = False
    ctrl = CDMPC(process, valid_bins=valid)
    y = np.zeros(process.n_bins)
    y[:10] = np.nan
    assert np.all(np.isfinite(ctrl.step(y).moves))
    y2 = y.copy()
    y2[:10] = 100.0  # readings from bins the controller does not use change nothing
    ctrl2 = CDMPC(process, valid_bins=valid)
    assert np.allclose(ctrl2.step(y2).moves, CDMPC(process, valid_bins=valid).step(y).moves)


# -- closed loop ---------------------------------------------------------------------------------------------------


def test_closed_loop_constraints_hold_at_every_step():
    """A disturbance far beyond the actuators' reach and tight limits: every constraint type binds somewhere."""
    proc = cdmpm.CDProcess.paper_example(noise=cdmpm.NoiseModel((1.0, -0.6), (1.0, 0.4), 0.01))
    cfg = MPCConfig(du_max=2.0, bend_max=6.0, avg_min=-0.5, avg_max=0.5, horizon=10, control_horizon=2)
    x = np.arange(proc.n_bins)
    dist = 30 * np.sin(2 * np.pi * x / 70) + 4.0 + 3 * np.sin(2 * np.pi * x / 12)
    sim = cdmpm.simulate(proc, 40, controller=cfg, disturbance=dist, seed=2)
    u = sim.u
    assert u.min() >= cfg.u_min - TOL and u.max() <= cfg.u_max + TOL
    du = np.diff(u, axis=0, prepend=np.zeros((1, proc.n_actuators)))
    assert np.abs(du).max() <= cfg.du_max + TOL
    assert u.mean(axis=1).min() >= cfg.avg_min - TOL and u.mean(axis=1).max() <= cfg.avg_max + TOL
    bend = u[:, :-2] - 2 * u[:, 1:-1] + u[:, 2:]
    assert np.abs(bend).max() <= cfg.bend_max + TOL
    # Where they bind, the moves reach the bounds.
    for name in ("u_max", "u_min", "du_max", "avg_min", "bend_max"):
        assert sim.active[name].any(), name
    assert np.isclose(u.max(), cfg.u_max, atol=TOL) and np.isclose(u.min(), cfg.u_min, atol=TOL)
    assert np.isclose(np.abs(du).max(), cfg.du_max, atol=TOL)
    assert np.isclose(u.mean(axis=1).min(), cfg.avg_min, atol=TOL)
    assert np.isclose(np.abs(bend).max(), cfg.bend_max, atol=TOL)
    counts = sim.solver.path_counts()
    assert counts["banded"] > 0 and sim.solver.n_fallback == 0 and sim.solver.n_failed == 0
    assert counts["banded"] + counts["clarabel"] + counts["unconstrained"] == sim.n_samples
    assert sim.solver.iterations[sim.solver.path != 0].min() > 0
    assert set(sim.active) == set(CONSTRAINT_TYPES)


def _reel_profile(n_bins: int) -> np.ndarray:
    """The on-sheet reel profile resampled by cell averages onto ``n_bins`` bins spanning the sheet, mean removed."""
    reel = cdmpm.datasets.reel_moisture_profile()
    assert reel.values.size == 450
    prof = reel.resample(n_bins)
    assert prof.mean() == pytest.approx(reel.values.mean(), rel=1e-3)
    return prof - prof.mean()


def _long_wave_energy(x: np.ndarray, min_wavelength_bins: float) -> float:
    X = np.fft.rfft(x - x.mean())
    k = np.arange(X.size)
    keep = (k > 0) & (x.size / np.maximum(k, 1) > min_wavelength_bins)
    return float(np.sum(np.abs(X[keep]) ** 2))


def test_mpc_removes_long_wavelengths_of_a_measured_reel_profile():
    """Acceptance: >= 80 % of the energy at wavelengths beyond ~7 zones is gone after 300 scans, 2-sigma lower."""
    proc = cdmpm.CDProcess.paper_example(noise=cdmpm.NoiseModel.white(0.0))
    prof = _reel_profile(proc.n_bins)
    bins_per_zone = 3
    sim = cdmpm.simulate(proc, 300, disturbance=prof, seed=0)
    left = sim.y[-1]
    cut = 7 * bins_per_zone
    removed = 1 - _long_wave_energy(left, cut) / _long_wave_energy(prof, cut)
    assert removed >= 0.80, removed
    assert 2 * left.std() < 2 * prof.std()
    # With the plant's noise on, the scan-averaged profile tells the same story.
    noisy = cdmpm.simulate(cdmpm.CDProcess.paper_example(), 300, disturbance=prof, seed=0)
    avg = noisy.y[-50:].mean(axis=0)
    assert 1 - _long_wave_energy(avg, cut) / _long_wave_energy(prof, cut) >= 0.80


def test_banded_path_is_exact_in_steady_constrained_operation(process):
    """Under a static disturbance (bounds binding for good), every banded step equals clarabel's solution."""
    cfg = MPCConfig(horizon=10, control_horizon=2)
    ctrl = CDMPC(process, cfg)
    x = np.arange(process.n_bins)
    dist = 30 * np.sin(2 * np.pi * x / 70)
    u_hist, paths = [], []
    z = np.zeros(process.n_actuators)
    for _ in range(40):
        # The nominal plant without noise: y = G z + disturbance, z the first-order response to the moves.
        y = process.G @ z + dist
        g, u_prev = ctrl.qp_data(y)
        sol = ctrl.step(y)
        paths.append(sol.path)
        u_hist.append(sol.moves[0])
        if sol.path == "banded":
            ref = ctrl.solve(g, u_prev, force_clarabel=True)
            assert np.max(np.abs(ref.moves - sol.moves)) < 1e-5
            assert _kkt_residual(ctrl, g, u_prev, sol.moves) < 1e-6
        z = ctrl.f * z + ctrl.h * (u_hist[-ctrl.delay] if len(u_hist) >= ctrl.delay else 0.0)
    assert paths.count("banded") > 30 and ctrl.n_fallback == 0, paths
