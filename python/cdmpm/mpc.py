"""Constrained CD model-predictive control in the style of Fan (2003), solved as a QP (SPEC section 3).

The controller keeps its own nominal model (the plant at t = 0: ``G``, pole ``f``, delay ``d``), estimates the
output disturbance as ``y(t) - y_model(t)`` and holds it over the prediction horizon. Decision variables are the
next ``Hu`` actuator profiles ``U = [u(t); ...; u(t+Hu-1)]`` (``Hu * n`` values; ``u`` held after ``Hu-1``).

Why it is cheap: the temporal model is first order and shared by all actuators, so every prediction
``y(t+i|t) = G (free_i + sum_j S_ij u_j) + dhat`` factors into a small scalar matrix ``S`` (Hp x Hu) and the
spatial matrix ``G``. The CV cost then lives in actuator space: its Hessian is ``q1 kron(S^T S, G^T G)`` and its
linear term needs one ``G^T r`` per step. The Hessian (and its Cholesky factor and the clarabel problem) is
built once; only the linear term and the rate-constraint bounds change from step to step.

Solver paths, in order (:attr:`QPSolution.path`):

1. ``"unconstrained"``: the problem is strictly convex, so the unconstrained minimiser (one triangular solve pair
   with the cached factor) *is* the QP optimum whenever it satisfies every constraint.
2. ``"banded"``: :class:`cdmpm.qp.BandedQP`, an interior point on the banded structure (actuator-major, ``H`` and
   the bound, rate and bend rows are banded; the average rows enter by Woodbury) followed by an exact solve on the
   identified active set, returned only with a KKT certificate.
3. ``"clarabel"``: the reference (:class:`cdmpm.qp.ClarabelQP`, the condensed dense problem) when the banded path
   gives no certificate (a "fallback", counted), or when asked for (``force_clarabel``, ``fast_qp=False``,
   ``use_shortcut=False``).
"""

from __future__ import annotations

import dataclasses
import numbers
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from ._threads import single_threaded_blas
from ._validate import as_float_vector, check_int
from .errors import DimensionError, ParameterError
from .model import CDProcess
from .qp import BandedQP, ClarabelQP, QPResult

__all__ = ["CDMPC", "CONSTRAINT_TYPES", "MPCConfig", "QPSolution", "QP_PATHS", "second_difference"]

#: Constraint types, in the order used by :attr:`QPSolution.active` and ``SimulationResult.active``.
CONSTRAINT_TYPES = ("u_min", "u_max", "du_max", "avg_min", "avg_max", "bend_max")

#: Solver paths, in the order of the codes in ``SolverStats.path`` (see the module docstring).
QP_PATHS = ("unconstrained", "banded", "clarabel", "missing scan")

# A bound counts as active when the move is within this distance of it (units of u).
_ACTIVE_TOL = 1e-7
# The shortcut is accepted when no constraint is violated by more than this (units of u).
_SHORTCUT_TOL = 1e-9


def _target(value, name: str):
    """A target as a float, or as a read-only tuple of floats for a profile target."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        v = float(value)
        if not np.isfinite(v):
            raise ParameterError(f"MPCConfig.{name} must be finite, got {value!r}")
        return v
    return tuple(float(x) for x in as_float_vector(value, f"MPCConfig.{name}"))


@dataclass(frozen=True)
class MPCConfig:
    """Tuning and constraints of the CD-MPC; the defaults are the paper's Table 2.

    Parameters
    ----------
    q1 : float
        CV target weight on ``||y(t+i|t) - y_target||^2``, i = 1..horizon.
    q2 : float
        MV temporal movement weight on ``||du(t+j)||^2``, j = 0..control_horizon-1.
    q3 : float
        MV target weight on ``||u(t+j) - u_target||^2``.
    q4 : float
        MV spatial picketing weight on ``||D u(t+j)||^2``, ``D`` the second difference across actuators.
    horizon : int
        Prediction horizon ``Hp`` in samples.
    control_horizon : int
        Control horizon ``Hu`` in samples (``1 <= Hu <= Hp``).
    u_min, u_max : float
        Bounds on every actuator (units of u).
    du_max : float
        Bound on ``|u(t+j) - u(t+j-1)|`` per actuator and move.
    avg_min, avg_max : float
        Bounds on the mean of the actuator profile.
    bend_max : float
        Bound on ``|u_{k-1} - 2 u_k + u_{k+1}|``.
    y_target : float or sequence of float of shape (n_bins,)
        CV target; the simulation works in deviations, so 0 (the paper's 42 is the absolute target).
    u_target : float or sequence of float of shape (n_actuators,)
        MV target.
    use_shortcut : bool
        Accept the unconstrained minimiser when it is feasible (exact). False sends every step to clarabel.
    """

    q1: float = 0.40
    q2: float = 0.25
    q3: float = 0.17
    q4: float = 0.14
    horizon: int = 25
    control_horizon: int = 4
    u_min: float = -20.0
    u_max: float = 20.0
    du_max: float = 15.0
    avg_min: float = -1.0
    avg_max: float = 1.0
    bend_max: float = 30.0
    y_target: float | tuple = 0.0
    u_target: float | tuple = 0.0
    use_shortcut: bool = True

    def __post_init__(self) -> None:
        for name in ("q1", "q2", "q3", "q4", "u_min", "u_max", "du_max", "avg_min", "avg_max", "bend_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"MPCConfig.{name} must be a real number, got {value!r}")
            if not np.isfinite(float(value)):
                raise ParameterError(f"MPCConfig.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("q1", "q2", "q3", "q4"):
            if getattr(self, name) < 0:
                raise ParameterError(f"MPCConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.q2 == 0 and self.q3 == 0:
            # Without either the Hessian can be singular (G has near-null high-frequency modes).
            raise ParameterError("MPCConfig needs q2 > 0 or q3 > 0 for a strictly convex QP, got q2 = q3 = 0")
        object.__setattr__(self, "horizon", check_int(self.horizon, "MPCConfig.horizon", minimum=1))
        object.__setattr__(
            self,
            "control_horizon",
            check_int(self.control_horizon, "MPCConfig.control_horizon", minimum=1, maximum=self.horizon),
        )
        if not self.u_min < self.u_max:
            raise ParameterError(f"MPCConfig.u_min must be < u_max, got u_min={self.u_min}, u_max={self.u_max}")
        if not self.avg_min <= self.avg_max:
            raise ParameterError(
                f"MPCConfig.avg_min must be <= avg_max, got avg_min={self.avg_min}, avg_max={self.avg_max}"
            )
        if self.avg_max < self.u_min or self.avg_min > self.u_max:
            raise ParameterError(
                f"MPCConfig average band [{self.avg_min}, {self.avg_max}] does not meet the bounds "
                f"[{self.u_min}, {self.u_max}]: no profile is feasible"
            )
        if not self.du_max > 0:
            raise ParameterError(f"MPCConfig.du_max must be > 0, got {self.du_max!r}")
        if not self.bend_max > 0:
            raise ParameterError(f"MPCConfig.bend_max must be > 0, got {self.bend_max!r}")
        object.__setattr__(self, "y_target", _target(self.y_target, "y_target"))
        object.__setattr__(self, "u_target", _target(self.u_target, "u_target"))
        object.__setattr__(self, "use_shortcut", bool(self.use_shortcut))

    def replace(self, **changes) -> MPCConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The fields as plain Python values (tuples as lists), for TOML and JSON."""
        out = dataclasses.asdict(self)
        for key in ("y_target", "u_target"):
            if isinstance(out[key], tuple):
                out[key] = list(out[key])
        return out


def second_difference(n: int) -> np.ndarray:
    """The bending operator ``D`` of shape (n-2, n): ``(D u)_k = u_k - 2 u_{k+1} + u_{k+2}``."""
    n = int(n)
    D = np.zeros((max(n - 2, 0), n))
    k = np.arange(n - 2)
    D[k, k] = 1.0
    D[k, k + 1] = -2.0
    D[k, k + 2] = 1.0
    return D


@dataclass
class QPSolution:
    """The solution of one MPC step's QP.

    Attributes
    ----------
    moves : ndarray of shape (control_horizon, n_actuators)
        Optimal actuator profiles ``u(t), ..., u(t+Hu-1)``; ``moves[0]`` is applied.
    used_clarabel : bool
        True when clarabel solved the QP (``path == "clarabel"``).
    iterations : int
        Interior-point iterations of the path that solved it (clarabel's, or the banded path's); 0 when
        unconstrained.
    solve_time : float
        Wall time of the step's QP in seconds (including a failed banded attempt before a fallback).
    status : str
        ``"unconstrained"``, ``"optimal"`` (banded, certified), or clarabel's status.
    active : dict of str to bool
        Per constraint type (:data:`CONSTRAINT_TYPES`): whether the applied move ``moves[0]`` sits on it.
    path : str
        Which path solved the QP: one of :data:`QP_PATHS`.
    fallback : bool
        True when the banded path ran but gave no certificate, so clarabel solved the QP.
    """

    moves: np.ndarray
    used_clarabel: bool
    iterations: int
    solve_time: float
    status: str
    active: dict
    path: str = "clarabel"
    fallback: bool = False


class CDMPC:
    """CD-MPC with a fixed nominal model; the QP is built and factorised once.

    Parameters
    ----------
    process : CDProcess
        The nominal model (``G``, ``pole``, ``delay``): the plant at t = 0.
    config : MPCConfig
        Tuning and constraints (default: the paper's Table 2).
    valid_bins : array_like of bool of shape (n_bins,), optional
        Bins the controller sees (False for dead or edge bins): only these enter the CV cost. Default: all.
    fast_qp : bool
        Solve constrained steps with the banded path (:class:`cdmpm.qp.BandedQP`) before clarabel. False sends
        them to clarabel (today's reference; the banded solver is then not built).

    Notes
    -----
    Timing: :meth:`step` takes the measured profile ``y(t)`` and returns ``u(t)``, which reaches the output from
    ``y(t+d)`` on. The controller's model is driven by its own commanded profiles.
    """

    def __init__(
        self, process: CDProcess, config: MPCConfig | None = None, *, valid_bins=None, fast_qp: bool = True
    ) -> None:
        if not isinstance(process, CDProcess):
            raise TypeError(f"process must be a CDProcess, got {type(process).__name__}")
        config = MPCConfig() if config is None else config
        if not isinstance(config, MPCConfig):
            raise TypeError(f"config must be an MPCConfig, got {type(config).__name__}")
        self.process = process
        self.config = config
        self.fast_qp = bool(fast_qp)
        m, n = process.n_bins, process.n_actuators
        if n < 3:
            raise ParameterError(f"process needs >= 3 actuators for the bending constraint, got {n}")
        if valid_bins is None:
            valid = np.ones(m, dtype=bool)
        else:
            valid = np.asarray(valid_bins)
            if valid.dtype != bool or valid.shape != (m,):
                raise DimensionError(
                    f"valid_bins must be a boolean array of shape ({m},), got {valid.dtype} {valid.shape}"
                )
            if not valid.any():
                raise ParameterError("valid_bins must keep at least one bin")
        self.valid_bins = valid.copy()
        self.n_bins, self.n_actuators = m, n
        self.f = float(process.pole)
        self.h = float(process.h)
        self.delay = int(process.delay)
        Hp, Hu = config.horizon, config.control_horizon
        self.horizon, self.control_horizon = Hp, Hu

        G = process.G
        self.G = G
        self._Gv = np.ascontiguousarray(G[valid])
        self._GvT = np.ascontiguousarray(self._Gv.T)
        GtG = self._GvT @ self._Gv
        self._GtG = GtG
        self.D = second_difference(n)

        y_target = np.broadcast_to(np.asarray(config.y_target, dtype=float), (m,)) if np.ndim(config.y_target) == 0 \
            else np.asarray(config.y_target, dtype=float)
        if y_target.shape != (m,):
            raise DimensionError(f"MPCConfig.y_target must be a scalar or of shape ({m},), got {y_target.shape}")
        u_target = np.broadcast_to(np.asarray(config.u_target, dtype=float), (n,)) if np.ndim(config.u_target) == 0 \
            else np.asarray(config.u_target, dtype=float)
        if u_target.shape != (n,):
            raise DimensionError(f"MPCConfig.u_target must be a scalar or of shape ({n},), got {u_target.shape}")
        self._y_target_v = np.array(y_target[valid])
        self._u_target = np.array(u_target)

        S, a, C = self._temporal_prediction()
        self._S = S
        # Per control move j: weights of z(t) and of the known past moves in sum_i S_ij free_i.
        self._Sa = S.T @ a  # (Hu,)
        self._SC = S.T @ C  # (Hu, d-1)
        self._Ssum = S.sum(axis=0)  # (Hu,)

        dD = np.eye(Hu) - np.eye(Hu, k=-1)  # du_j = u_j - u_{j-1}
        H = (
            config.q1 * np.kron(S.T @ S, GtG)
            + config.q2 * np.kron(dD.T @ dD, np.eye(n))
            + config.q3 * np.eye(Hu * n)
            + config.q4 * np.kron(np.eye(Hu), self.D.T @ self.D)
        )
        H = 0.5 * (H + H.T)
        self.hessian = H  # cost = U^T H U + 2 g^T U + const
        self._chol = scipy.linalg.cho_factor(H, lower=False, check_finite=False)
        self._build_constraints()
        self.reset()

    # -- construction -------------------------------------------------------------------------------------------

    def _temporal_prediction(self):
        """``z(t+i) = a_i z(t) + sum_k C_ik u(t+k-d) + sum_j S_ij u_j`` of the first-order model.

        ``z`` is the model state in actuator space, ``y_model = G z``; ``z(t+1) = f z(t) + h u(t+1-d)``.
        Moves ``u(t+k-d)`` with ``k < d`` are already decided (columns of ``C``); later ones are decisions
        ``u_j``, ``j = min(k-d, Hu-1)`` (the profile is held after the control horizon).
        """
        Hp, Hu, d, f, h = self.horizon, self.control_horizon, self.delay, self.f, self.h
        S = np.zeros((Hp, Hu))
        C = np.zeros((Hp, max(d - 1, 0)))
        a = f ** np.arange(1, Hp + 1)
        for i in range(1, Hp + 1):
            for k in range(1, i + 1):
                w = h * f ** (i - k)
                if k < d:
                    C[i - 1, k - 1] += w
                else:
                    S[i - 1, min(k - d, Hu - 1)] += w
        return S, a, C

    def _build_constraints(self) -> None:
        """The constraint rows ``lo <= R U <= hi`` (two-sided) and both solvers, built once.

        Rows, in order: bounds on every ``u`` (N), rate limits ``u_j - u_{j-1}`` (N; the first move's bounds
        follow ``u(t-1)``), the mean of each move (Hu), the bends of each move (Hu (n-2)). Clarabel gets them one-
        sided, ``[R; -R] U <= [hi; -lo]``.
        """
        cfg, n, Hu = self.config, self.n_actuators, self.control_horizon
        N = Hu * n
        dD = sp.kron(sp.csr_matrix(np.eye(Hu) - np.eye(Hu, k=-1)), sp.identity(n), format="csr")
        avg = sp.kron(sp.identity(Hu), sp.csr_matrix(np.full((1, n), 1.0 / n)), format="csr")
        bend = sp.kron(sp.identity(Hu), sp.csr_matrix(self.D), format="csr")
        R = sp.vstack([sp.identity(N, format="csr"), dD, avg, bend], format="csr")
        nb = Hu * (n - 2)
        self._lo0 = np.concatenate(
            [np.full(N, cfg.u_min), np.full(N, -cfg.du_max), np.full(Hu, cfg.avg_min), np.full(nb, -cfg.bend_max)]
        )
        self._hi0 = np.concatenate(
            [np.full(N, cfg.u_max), np.full(N, cfg.du_max), np.full(Hu, cfg.avg_max), np.full(nb, cfg.bend_max)]
        )
        self._rate0 = slice(N, N + n)  # the first move's rate rows, whose bounds move with u(t-1)
        self._rows = R
        self._A = sp.vstack([R, -R], format="csc")  # one-sided, as clarabel sees it (A U <= b)
        self._clarabel = ClarabelQP(self.hessian, self._A, self._chol)
        # Actuator-major order (variable k * Hu + j is u_j of actuator k) makes H banded: G^T G is banded in k.
        order = np.arange(N).reshape(Hu, n).T.ravel()
        self._banded = BandedQP(self.hessian, R, order=order) if self.fast_qp else None

    # -- state --------------------------------------------------------------------------------------------------

    def reset(self, u0=None) -> None:
        """Start from rest: model state 0 and past moves ``u0`` (default 0), shape (n_actuators,)."""
        n = self.n_actuators
        u0 = np.zeros(n) if u0 is None else as_float_vector(u0, "u0")
        if u0.shape != (n,):
            raise DimensionError(f"u0 must have shape ({n},), got {u0.shape}")
        # past[k] = u(t-d+k), k = 0..d-1 at the start of step t; z_prev = z(t-1).
        self._past = np.tile(u0, (self.delay, 1))
        # Steady state of the model under u0: z = u0 (unit temporal gain).
        self._z_prev = u0.copy()
        self._dhat = np.zeros(int(self.valid_bins.sum()))
        self._warm: QPResult | None = None  # the last banded solution, the next one's starting point
        self.n_clarabel = 0
        self.n_fallback = 0
        self.n_steps = 0

    @property
    def u_previous(self) -> np.ndarray:
        """The last commanded profile ``u(t-1)``, shape (n_actuators,)."""
        return self._past[-1].copy()

    # -- QP -----------------------------------------------------------------------------------------------------

    def linear_term(self, dhat, z, past) -> np.ndarray:
        """Linear term ``g`` of ``U^T H U + 2 g^T U`` for a disturbance estimate and model state.

        Parameters
        ----------
        dhat : ndarray of shape (n_valid_bins,)
            Output-disturbance estimate on the valid bins.
        z : ndarray of shape (n_actuators,)
            Model state ``z(t)`` (``y_model(t) = G z(t)``).
        past : ndarray of shape (delay, n_actuators)
            ``u(t-d), ..., u(t-1)``.

        Returns
        -------
        ndarray of shape (control_horizon * n_actuators,)
        """
        cfg = self.config
        # W_j = sum_i S_ij free_i in actuator space; the CV term is G^T G W_j + (sum_i S_ij) G^T (dhat - y_sp).
        W = np.outer(self._Sa, z)
        if self.delay > 1:
            W += self._SC @ past[1:]
        r = self._GvT @ (dhat - self._y_target_v)
        g = cfg.q1 * (W @ self._GtG + np.outer(self._Ssum, r))
        g[0] -= cfg.q2 * past[-1]
        g -= cfg.q3 * self._u_target
        return g.ravel()

    def constraint_limits(self, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(lo, hi)`` of the two-sided rows ``lo <= R U <= hi`` given ``u(t-1)``."""
        lo, hi = self._lo0.copy(), self._hi0.copy()
        lo[self._rate0] += u_prev
        hi[self._rate0] += u_prev
        return lo, hi

    def constraint_bounds(self, u_prev) -> np.ndarray:
        """Right-hand side ``b`` of the one-sided ``A U <= b`` (clarabel's form) given ``u(t-1)``."""
        lo, hi = self.constraint_limits(u_prev)
        return np.concatenate([hi, -lo])

    def violation(self, moves, u_prev) -> float:
        """Largest constraint violation of ``moves`` (Hu, n) given ``u(t-1)``; <= 0 when feasible."""
        cfg = self.config
        U = np.asarray(moves)
        du = np.diff(U, axis=0, prepend=u_prev[None, :])
        mean = U.mean(axis=1)
        bend = U[:, :-2] - 2.0 * U[:, 1:-1] + U[:, 2:]
        return float(
            max(
                U.max() - cfg.u_max,
                cfg.u_min - U.min(),
                np.abs(du).max() - cfg.du_max,
                mean.max() - cfg.avg_max,
                cfg.avg_min - mean.min(),
                np.abs(bend).max() - cfg.bend_max,
            )
        )

    def active_constraints(self, u) -> dict:
        """Which constraint types the profile ``u`` (n,) sits on, given the previous move ``u(t-1)``."""
        return self._active(np.asarray(u, dtype=float), self._past[-1])

    def _active(self, u, u_prev) -> dict:
        cfg, tol = self.config, _ACTIVE_TOL
        mean = u.mean()
        bend = np.abs(u[:-2] - 2.0 * u[1:-1] + u[2:])
        return {
            "u_min": bool(u.min() <= cfg.u_min + tol),
            "u_max": bool(u.max() >= cfg.u_max - tol),
            "du_max": bool(np.abs(u - u_prev).max() >= cfg.du_max - tol),
            "avg_min": bool(mean <= cfg.avg_min + tol),
            "avg_max": bool(mean >= cfg.avg_max - tol),
            "bend_max": bool(bend.max() >= cfg.bend_max - tol),
        }

    def unconstrained(self, g) -> np.ndarray:
        """Unconstrained minimiser ``-H^{-1} g`` from the cached dense factor, shape (Hu, n).

        (The banded factor of ``2 H`` gives it in 0.06 instead of 2.8 ms at 2000 x 300, but not bit for bit: the
        dense one keeps every simulation that never binds, such as Example 2 under Table 2, identical to before.)
        """
        x = scipy.linalg.cho_solve(self._chol, -np.asarray(g), check_finite=False)
        return x.reshape(self.control_horizon, self.n_actuators)

    def solve_clarabel(self, g, u_prev):
        """Solve the QP with clarabel (then polished on its active set); returns ``(moves (Hu, n), iterations,
        status)``."""
        x, iters, status = self._clarabel.solve(np.asarray(g, dtype=float), self.constraint_bounds(u_prev))
        return x.reshape(self.control_horizon, self.n_actuators), iters, status

    @single_threaded_blas  # small dense solves (unconstrained path, clarabel): BLAS threads only spin
    def solve(self, g, u_prev, *, force_clarabel: bool = False) -> QPSolution:
        """Solve one QP by the first path that applies (see the module docstring and :attr:`QPSolution.path`).

        Parameters
        ----------
        g : ndarray of shape (control_horizon * n_actuators,)
            Linear term (see :meth:`linear_term`).
        u_prev : ndarray of shape (n_actuators,)
            ``u(t-1)``, for the rate constraint of the first move.
        force_clarabel : bool
            Solve with clarabel even when another path applies (to compare the paths).
        """
        t0 = time.perf_counter()
        u_prev = np.asarray(u_prev, dtype=float)
        g = np.asarray(g, dtype=float)
        shortcut = self.config.use_shortcut and not force_clarabel
        moves = self.unconstrained(g)
        path, iters, status, fallback = "unconstrained", 0, "unconstrained", False
        if not shortcut or self.violation(moves, u_prev) > _SHORTCUT_TOL:
            path = "clarabel"
            if shortcut and self._banded is not None:
                res = self._banded.solve(g, *self.constraint_limits(u_prev), warm=self._warm)
                if res.certified:
                    self._warm = res
                    moves = res.x.reshape(self.control_horizon, self.n_actuators)
                    path, iters, status = "banded", res.ipm_iterations, res.status
                else:
                    fallback = True
            if path == "clarabel":
                x, iters, status = self.solve_clarabel(g, u_prev)
                if status in ("Solved", "AlmostSolved"):
                    moves = x
                else:
                    # Infeasible or failed: hold the previous profile (feasible whenever u(t-1) was).
                    moves = np.tile(u_prev, (self.control_horizon, 1))
        return QPSolution(
            moves=moves,
            used_clarabel=path == "clarabel",
            iterations=iters,
            solve_time=time.perf_counter() - t0,
            status=status,
            active=self._active(moves[0], u_prev),
            path=path,
            fallback=fallback,
        )

    # -- closed loop ----------------------------------------------------------------------------------------------

    def qp_data(self, y) -> tuple[np.ndarray, np.ndarray]:
        """The linear term ``g`` and ``u(t-1)`` the next :meth:`step` would solve with, without advancing.

        For tests and studies: build a state, then compare :meth:`solve` paths on it.
        """
        z = self.f * self._z_prev + self.h * self._past[0]
        dhat = self._disturbance(np.asarray(y, dtype=float), z)
        return self.linear_term(dhat, z, self._past), self._past[-1].copy()

    def _disturbance(self, y, z) -> np.ndarray:
        yv = y[self.valid_bins]
        dhat = yv - self._Gv @ z
        bad = np.isnan(dhat)
        if bad.any():
            # A valid bin without a reading this scan keeps its last estimate.
            dhat[bad] = self._dhat[bad]
        return dhat

    def step(self, y) -> QPSolution:
        """One control step: measured ``y(t)`` of shape (n_bins,) in, :class:`QPSolution` out.

        A scan that is entirely NaN (missing) holds the profile: the moves repeat ``u(t-1)`` and no QP is solved.
        """
        y = np.asarray(y, dtype=float)
        if y.shape != (self.n_bins,):
            raise DimensionError(f"y must have shape ({self.n_bins},), got {y.shape}")
        z = self.f * self._z_prev + self.h * self._past[0]
        u_prev = self._past[-1]
        if np.isnan(y[self.valid_bins]).all():
            sol = QPSolution(
                moves=np.tile(u_prev, (self.control_horizon, 1)),
                used_clarabel=False,
                iterations=0,
                solve_time=0.0,
                status="missing scan",
                active=self._active(u_prev, u_prev),
                path="missing scan",
            )
        else:
            dhat = self._disturbance(y, z)
            self._dhat = dhat
            sol = self.solve(self.linear_term(dhat, z, self._past), u_prev)
        self._advance(z, sol.moves[0])
        self.n_steps += 1
        self.n_clarabel += int(sol.used_clarabel)
        self.n_fallback += int(sol.fallback)
        return sol

    def _advance(self, z, u) -> None:
        self._z_prev = z
        self._past = np.roll(self._past, -1, axis=0)
        self._past[-1] = u
