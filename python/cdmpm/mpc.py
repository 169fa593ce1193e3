"""Constrained CD model-predictive control in the style of Fan (2003), solved as a QP (SPEC section 3).

The controller keeps its own nominal model (the plant at t = 0: ``G``, pole ``f``, delay ``d``), estimates the
output disturbance as ``y(t) - y_model(t)`` and holds it over the prediction horizon. Decision variables are the
next ``Hu`` actuator profiles ``U = [u(t); ...; u(t+Hu-1)]`` (``Hu * n`` values; ``u`` held after ``Hu-1``).

Why it is cheap: the temporal model is first order and shared by all actuators, so every prediction
``y(t+i|t) = G (free_i + sum_j S_ij u_j) + dhat`` factors into a small scalar matrix ``S`` (Hp x Hu) and the
spatial matrix ``G``. The CV cost then lives in actuator space: its Hessian is ``q1 kron(S^T S, G^T G)`` and its
linear term needs one ``G^T r`` per step. The Hessian (and its Cholesky factor and the clarabel problem) is
built once; only the linear term and the rate-constraint bounds change from step to step.

Exact shortcut: the problem is strictly convex, so the unconstrained minimiser (one triangular solve pair with
the cached factor) *is* the QP optimum whenever it satisfies every constraint; only otherwise is clarabel called.
"""

from __future__ import annotations

import dataclasses
import numbers
import time
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from ._validate import as_float_vector, check_int
from .errors import DimensionError, ParameterError
from .model import CDProcess

__all__ = ["CDMPC", "CONSTRAINT_TYPES", "MPCConfig", "QPSolution", "second_difference"]

#: Constraint types, in the order used by :attr:`QPSolution.active` and ``SimulationResult.active``.
CONSTRAINT_TYPES = ("u_min", "u_max", "du_max", "avg_min", "avg_max", "bend_max")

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
        True when the shortcut was infeasible (or disabled) and clarabel solved the QP.
    iterations : int
        Clarabel's interior-point iterations (0 on the shortcut).
    solve_time : float
        Wall time of the step's QP in seconds.
    status : str
        ``"unconstrained"`` on the shortcut, else clarabel's status.
    active : dict of str to bool
        Per constraint type (:data:`CONSTRAINT_TYPES`): whether the applied move ``moves[0]`` sits on it.
    """

    moves: np.ndarray
    used_clarabel: bool
    iterations: int
    solve_time: float
    status: str
    active: dict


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

    Notes
    -----
    Timing: :meth:`step` takes the measured profile ``y(t)`` and returns ``u(t)``, which reaches the output from
    ``y(t+d)`` on. The controller's model is driven by its own commanded profiles.
    """

    def __init__(self, process: CDProcess, config: MPCConfig | None = None, *, valid_bins=None) -> None:
        if not isinstance(process, CDProcess):
            raise TypeError(f"process must be a CDProcess, got {type(process).__name__}")
        config = MPCConfig() if config is None else config
        if not isinstance(config, MPCConfig):
            raise TypeError(f"config must be an MPCConfig, got {type(config).__name__}")
        self.process = process
        self.config = config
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
        self._build_clarabel()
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

    def _build_clarabel(self) -> None:
        """Constraint matrix ``A U <= b`` (one nonnegative cone) and the clarabel solver, built once."""
        cfg, n, Hu = self.config, self.n_actuators, self.control_horizon
        N = Hu * n
        I = sp.identity(N, format="csc")
        dD = sp.kron(sp.csc_matrix(np.eye(Hu) - np.eye(Hu, k=-1)), sp.identity(n), format="csc")
        avg = sp.kron(sp.identity(Hu), sp.csc_matrix(np.full((1, n), 1.0 / n)), format="csc")
        bend = sp.kron(sp.identity(Hu), sp.csc_matrix(self.D), format="csc")
        blocks = [I, -I, dD, -dD, avg, -avg, bend, -bend]
        self._A = sp.vstack(blocks, format="csc")
        self._A_csr = self._A.tocsr()  # row slices for the active-set solves
        # H^-1 A^T once: every active-set solve then needs only a column selection and a small (k, k) system.
        self._HiAT = scipy.linalg.cho_solve(self._chol, self._A.toarray().T, check_finite=False)
        self._warm_active: np.ndarray | None = None
        nb = (Hu * (n - 2))
        self._b0 = np.concatenate(
            [
                np.full(N, cfg.u_max),
                np.full(N, -cfg.u_min),
                np.full(N, cfg.du_max),
                np.full(N, cfg.du_max),
                np.full(Hu, cfg.avg_max),
                np.full(Hu, -cfg.avg_min),
                np.full(nb, cfg.bend_max),
                np.full(nb, cfg.bend_max),
            ]
        )
        # Rows of the first move's rate constraints, whose bounds move with u(t-1).
        self._rate_up = slice(2 * N, 2 * N + n)
        self._rate_dn = slice(3 * N, 3 * N + n)
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        # No presolve, so the problem keeps its shape and clarabel accepts in-place updates of q and b.
        settings.presolve_enable = False
        settings.tol_gap_abs = 1e-10
        settings.tol_gap_rel = 1e-10
        settings.tol_feas = 1e-10
        settings.max_iter = 200
        self._settings = settings
        self._P = sp.triu(sp.csc_matrix(2.0 * self.hessian), format="csc")
        self._cones = [clarabel.NonnegativeConeT(self._A.shape[0])]
        self._solver = clarabel.DefaultSolver(
            self._P, np.zeros(N), self._A, self._b0.copy(), self._cones, settings
        )
        self._can_update = bool(self._solver.is_data_update_allowed())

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
        self._warm_active = None
        self.n_clarabel = 0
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

    def constraint_bounds(self, u_prev) -> np.ndarray:
        """Right-hand side ``b`` of ``A U <= b`` given ``u(t-1)``."""
        b = self._b0.copy()
        b[self._rate_up] += u_prev
        b[self._rate_dn] -= u_prev
        return b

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
        """Unconstrained minimiser ``-H^{-1} g`` from the cached factor, shape (Hu, n)."""
        x = scipy.linalg.cho_solve(self._chol, -np.asarray(g), check_finite=False)
        return x.reshape(self.control_horizon, self.n_actuators)

    def solve_clarabel(self, g, u_prev):
        """Solve the QP with clarabel; returns ``(moves (Hu, n), iterations, status)``.

        The interior-point solution is polished on its active set (see :meth:`_polish`); the polished active set
        is remembered to warm-start the next step's active-set shortcut.
        """
        q = 2.0 * np.asarray(g, dtype=float)
        b = self.constraint_bounds(u_prev)
        if self._can_update:
            self._solver.update(q=q, b=b)
        else:  # pragma: no cover - only if a clarabel version refuses updates
            self._solver = clarabel.DefaultSolver(self._P, q, self._A, b, self._cones, self._settings)
        sol = self._solver.solve()
        status = str(sol.status)
        x = np.asarray(sol.x, dtype=float)
        if status in ("Solved", "AlmostSolved"):
            x = self._polish(x, np.asarray(sol.z, dtype=float), np.asarray(sol.s, dtype=float), g, b)
        return x.reshape(self.control_horizon, self.n_actuators), int(sol.iterations), status

    def _equality_qp(self, g, b, act):
        """Minimise the cost with the rows ``act`` of ``A U <= b`` held as equalities.

        Returns ``(x, lam)``: ``x = x_u - H^-1 A_a^T lam`` with ``(A_a H^-1 A_a^T) lam = A_a x_u - b_a``; at the QP
        optimum ``lam >= 0`` (it is half the multiplier of the cost ``U^T H U + 2 g^T U``).
        """
        Aa = self._A_csr[act]
        HiA = self._HiAT[:, act]
        K = (Aa @ HiA).T  # dense (k, k); the transpose keeps the sparse-times-dense product's layout
        x_u = scipy.linalg.cho_solve(self._chol, -g, check_finite=False)
        rhs = Aa @ x_u - b[act]
        try:
            cf = scipy.linalg.cho_factor(K, check_finite=False)
            lam = scipy.linalg.cho_solve(cf, rhs, check_finite=False)
        except np.linalg.LinAlgError:
            lam = None
        if lam is None or not np.all(np.isfinite(lam)) or np.linalg.norm(K @ lam - rhs) > 1e-9 * (
            1.0 + np.linalg.norm(rhs)
        ):
            # Degenerate active sets are common (a bound and a rate limit on the same value, bend rows that imply
            # each other), making K singular; least squares still gives the unique x.
            lam = scipy.linalg.lstsq(K, rhs, cond=1e-13, check_finite=False)[0]
        return x_u - HiA @ lam, lam

    def _polish(self, x, z, s, g, b) -> np.ndarray:
        """Refine an interior-point solution on its active set (exact up to rounding).

        Clarabel stops at a relative gap, which on this QP's large objective leaves moves ~1e-5 off the optimum.
        With the active rows guessed from complementarity (``z > s``), the equality-constrained minimiser follows
        from the cached factor. It is the QP optimum when it is feasible and no worse than clarabel's point (it
        minimises over a set that holds the optimum); otherwise clarabel's point is kept.
        """
        act = np.flatnonzero(z > s)
        self._warm_active = None
        if act.size == 0:
            return x
        xp, _ = self._equality_qp(g, b, act)
        feasible = float(np.max(self._A_csr @ xp - b)) <= _SHORTCUT_TOL
        H = self.hessian
        no_worse = xp @ H @ xp + 2.0 * g @ xp <= x @ H @ x + 2.0 * g @ x + 1e-12 * (1.0 + abs(g @ x))
        if feasible and no_worse:
            self._warm_active = act
            return xp
        return x

    def _active_set_shortcut(self, g, b):
        """Exact shortcut for constrained steps: last step's active set, accepted only on a KKT certificate.

        Held as equalities, the previous active set gives a candidate; if it satisfies every constraint and its
        multipliers are nonnegative, it meets the KKT conditions of this convex QP and is its optimum. Under a
        slowly varying disturbance the active set rarely changes, so most constrained steps end here.
        """
        act = self._warm_active
        if act is None:
            return None
        x, lam = self._equality_qp(g, b, act)
        if float(np.max(self._A_csr @ x - b)) > _SHORTCUT_TOL or float(lam.min()) < -1e-10 * (1.0 + np.abs(lam).max()):
            return None
        return x.reshape(self.control_horizon, self.n_actuators)

    def solve(self, g, u_prev, *, force_clarabel: bool = False) -> QPSolution:
        """Solve one QP: an exact shortcut when one applies (and is allowed), else clarabel.

        Shortcuts, in order: the unconstrained minimiser when it is feasible (status ``"unconstrained"``); the
        previous clarabel step's active set when it passes the KKT check (``"active set"``). Otherwise clarabel
        (its status, ``"Solved"`` when it succeeded).

        Parameters
        ----------
        g : ndarray of shape (control_horizon * n_actuators,)
            Linear term (see :meth:`linear_term`).
        u_prev : ndarray of shape (n_actuators,)
            ``u(t-1)``, for the rate constraint of the first move.
        force_clarabel : bool
            Solve with clarabel even when a shortcut applies (to compare the paths).
        """
        t0 = time.perf_counter()
        u_prev = np.asarray(u_prev, dtype=float)
        g = np.asarray(g, dtype=float)
        moves = self.unconstrained(g)
        used, iters, status = False, 0, "unconstrained"
        shortcut = self.config.use_shortcut and not force_clarabel
        if not shortcut or self.violation(moves, u_prev) > _SHORTCUT_TOL:
            warm = self._active_set_shortcut(g, self.constraint_bounds(u_prev)) if shortcut else None
            if warm is not None:
                moves, status = warm, "active set"
            else:
                x, iters, status = self.solve_clarabel(g, u_prev)
                used = True
                if status in ("Solved", "AlmostSolved"):
                    moves = x
                else:
                    # Infeasible or failed: hold the previous profile (feasible whenever u(t-1) was).
                    moves = np.tile(u_prev, (self.control_horizon, 1))
        return QPSolution(
            moves=moves,
            used_clarabel=used,
            iterations=iters,
            solve_time=time.perf_counter() - t0,
            status=status,
            active=self._active(moves[0], u_prev),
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
            )
        else:
            dhat = self._disturbance(y, z)
            self._dhat = dhat
            sol = self.solve(self.linear_term(dhat, z, self._past), u_prev)
        self._advance(z, sol.moves[0])
        self.n_steps += 1
        self.n_clarabel += int(sol.used_clarabel)
        return sol

    def _advance(self, z, u) -> None:
        self._z_prev = z
        self._past = np.roll(self._past, -1, axis=0)
        self._past[-1] = u
