"""Detectors of the mismatch monitor: one per model part, fitted on the feature vectors of normal windows.

Two detectors share one calibration:

- :class:`GaussianModel` (the default): a shrunk Gaussian model of the standardised features, whose statistic is
  the squared Mahalanobis distance per feature, ``T2 = z' S^-1 z / d``.
- :class:`OneClassModel`: the paper's resampled one-class SVM (Sec. 4.2), whose outlyingness is ``-decision``.

:func:`calibrate` sets the alarm threshold of either from training windows that the detector did not see:
blocked cross-validation over the training period in time order, with a guard so that a held-out window shares
no scan with a window the fold was fitted on. The held-out statistics are the reference for new normal windows
(the in-sample ones are too small: a detector fitted on few windows hugs them). The threshold is a one-sided
prediction bound of their distribution at the target rate ``q`` per window, with ``n_eff`` the number of
independent windows they hold (windows times ``step / window``): for the Gaussian model a scaled F bound
(:meth:`GaussianModel.bound`: one scale estimated, the shape known), for the SVM the Student bound
``m + t_{n_eff - 1}(1 - q) s sqrt(1 + 1 / n_eff)`` of the held-out mean ``m`` and spread ``s``. The decision value
is ``p = threshold - g(statistic)`` on the detector's normalising scale ``g`` (``T2^(1/3)`` for the Gaussian
model, the identity for the SVM's ``-decision``): positive inside, as the paper's eq. 28.
:func:`window_rate` turns a target rate of alarms (a vote over several overlapping windows) into ``q``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import stats

from ._params import ParamsMixin
from ._validate import check_int, check_positive
from .errors import DataError, ParameterError

__all__ = ["DETECTORS", "SCALES", "Calibration", "GaussianModel", "OneClassModel", "PartDetector", "RESAMPLING_KINDS",
           "calibrate"]

#: The detectors a part can use.
DETECTORS = ("gaussian", "svm")
#: What standardises a part's features (``PartDetector(scale=)``).
SCALES = ("auto", "training", "window", "pooled")


class GaussianModel:
    """A Gaussian model of one part's features with a shrunk correlation matrix.

    ``z = (x - mean) / scale`` per coefficient; ``S = (1 - shrinkage) R + shrinkage I`` with ``R`` the correlation
    of the training windows; ``statistic(x) = z' S^-1 z / d``. Shrinkage toward the identity keeps every direction
    at a variance of at least ``shrinkage`` times a coefficient's training variance: a few dozen overlapping
    windows cannot estimate the small eigenvalues of a 30-dimensional covariance, and a plain inverse would
    make every new window look far out along them.

    With ``by_window`` the scale is each window's own standard errors instead of the training windows' spread: a
    row is the features followed by their standard errors, ``[x, se]``, and ``z = (x - mean) / se``; ``R`` is
    the correlation of the training windows' ``z``. An uncertain window then counts for less, and the spread is
    not estimated from the few independent windows a training period holds (only the mean and the correlation
    are); the calibration's one scale still absorbs standard errors that are too small or too large.

    With ``k`` covariates (``n_covariates``), the last ``k`` columns of a row are not tested but conditioned on:
    the statistic reads the residuals of the other ``d`` from their regression on the covariates,
    ``e = z_s - w B' z_c``, with ``B = R_cc^-1 R_cs`` and the weight ``w`` of :func:`covariate_taper` (1 while the
    covariates are within their normal spread, 0 once they have moved far). ``e`` has the correlation
    ``R_ss - (2 w - w^2) explained``: the conditional one at ``w = 1``, the marginal one at ``w = 0``, each
    normalised and shrunk as above before it is inverted.

    Attributes
    ----------
    mean, scale : ndarray of shape (n_columns,)
        ``n_columns = d + k``.
    precision : ndarray of shape (d, d)
        ``S^-1`` (with covariates, the conditional one: ``w = 1``).
    dof : float
        Satterthwaite degrees of freedom of the statistic (:meth:`bound`).
    shrinkage : float
    by_window : bool
        Rows are ``[features, standard errors]``, scaled by the latter (``scale`` is then ones).
    coef : ndarray of shape (k, d)
        ``B``; ``(0, d)`` without covariates.
    tested_correlation : ndarray of shape (d, d)
        ``R_ss``, the tested features' marginal correlation (covariates only).
    explained : ndarray of shape (d, d)
        The part of ``R_ss`` the covariates explain: ``R_ss`` less the residual covariance, which is
        ``R_ss - B' R_cs`` scaled by ``(n - 1) / (n - 1 - k)`` for the regression's degrees of freedom
        (covariates only).
    covariate_precision : ndarray of shape (k, k)
        ``R_cc^-1``, which measures how far a window's covariates are from normal (the taper's radius).
    taper : (float, float)
        The radii where the covariates' weight starts to fall from 1 and reaches 0 (:func:`covariate_taper`).
    """

    kind = "gaussian"
    # Wilson-Hilferty: the cube root of a chi-square variable is close to normal in its upper tail, whatever the
    # dimension (the logarithm is not: its long lower tail inflates the spread and pushes the bound out).
    transform = staticmethod(np.cbrt)

    def __init__(self, mean, scale, precision, shrinkage, dof, by_window=False, coef=None, tested_correlation=None,
                 explained=None, covariate_precision=None, taper=None):
        self.mean = np.asarray(mean, dtype=float)
        self.scale = np.asarray(scale, dtype=float)
        self.precision = np.asarray(precision, dtype=float)
        self.shrinkage = float(shrinkage)
        self.dof = float(dof)
        self.by_window = bool(by_window)
        d = self.precision.shape[0]
        self.coef = np.zeros((0, d)) if coef is None else np.asarray(coef, dtype=float)
        k = self.coef.shape[0]
        empty = np.zeros((d, d)) if k == 0 else None
        self.tested_correlation = empty if tested_correlation is None else np.asarray(tested_correlation, float)
        self.explained = empty if explained is None else np.asarray(explained, dtype=float)
        self.covariate_precision = (np.zeros((k, k)) if covariate_precision is None
                                    else np.asarray(covariate_precision, dtype=float))
        self.taper = COVARIATE_TAPER if taper is None else (float(taper[0]), float(taper[1]))

    @property
    def n_covariates(self) -> int:
        """Trailing columns of a row that the statistic conditions on instead of testing."""
        return int(self.coef.shape[0])

    @classmethod
    def fit(cls, X, *, shrinkage: float = 0.3, by_window: bool = False, n_covariates: int = 0,
            taper=None) -> GaussianModel:
        X = np.asarray(X, dtype=float)
        k = int(n_covariates)
        if k and by_window:
            raise ParameterError("covariates need the training scale (by_window=False)")
        if by_window:
            X, se = _features_and_errors(X)
            mean = X.mean(axis=0)
            scale = np.ones_like(mean)
            Z = (X - mean) / se
            R = Z.T @ Z / max(X.shape[0] - 1, 1)
            # A correlation: the scale is the windows' own, the training windows set only how the features co-vary.
            sd = np.sqrt(np.diag(R))
            sd[~(sd > 0)] = 1.0
            R = R / np.outer(sd, sd)
        else:
            mean = X.mean(axis=0)
            scale = X.std(axis=0, ddof=1)
            scale[~(scale > 0)] = 1.0
            Z = (X - mean) / scale
            R = Z.T @ Z / max(X.shape[0] - 1, 1)
        extra = {}
        if k:
            # The tested features' regression on the covariates: over normal windows, the estimation errors they
            # share. The statistic's correlation at w = 1 is the conditional one. Its residual variance has
            # n - 1 - k degrees of freedom; with fewer than 2 there is nothing to condition with (B = 0).
            n = X.shape[0]
            R_ss, R_cs, R_cc = R[:-k, :-k], R[-k:, :-k], R[-k:, -k:]
            cov_precision = np.linalg.pinv(R_cc)
            coef = cov_precision @ R_cs if n - 1 - k >= 2 else np.zeros_like(R_cs)
            # explained is what conditioning removes, so that R_ss - explained is the unbiased residual covariance.
            residual = (R_ss - R_cs.T @ coef) * ((n - 1) / (n - 1 - k) if coef.any() else 1.0)
            extra = dict(coef=coef, tested_correlation=R_ss, explained=R_ss - residual,
                         covariate_precision=cov_precision, taper=taper)
            R = _correlation(residual)
        precision, dof = _shrunk_precision(R, shrinkage)
        return cls(mean, scale, precision, shrinkage, dof, by_window, **extra)

    def bound(self, held: np.ndarray, rate: float, n_eff: float, error_ratio: float | None = None) -> float:
        """Threshold of ``statistic`` from held-out values, on the ``transform`` scale.

        Out of sample the standardised features are modelled as Gaussian with ``k`` times the fitted covariance
        (the fit is too tight by an unknown factor), so that the statistic is ``k chi2_nu / nu`` with ``nu`` the
        Satterthwaite degrees of freedom ``dof`` of the shrunk statistic (``d`` without shrinkage). ``k`` is the
        mean of the held-out statistics, which pools ``n_eff * nu`` degrees of freedom, so a new window's
        statistic over ``k_hat`` follows ``F(nu, n_eff nu)``: the bound is ``k_hat F^-1(1 - rate; nu, n_eff nu)``.
        One scale, not a mean and a spread, is estimated from the few independent training windows, so the bound
        is much tighter than a distribution-free one, and close to exact for Gaussian features.

        ``error_ratio`` (``scale="pooled"``, :func:`calibrate`): what ``k`` would be if the features spread as
        the windows' own standard errors say, as a fraction of ``k_hat``. That second estimate is given the
        weight of the training windows (``n_eff``): ``k = k_hat (1 + error_ratio) / 2`` over
        ``2 n_eff nu`` degrees of freedom. (``k_hat`` overstates the final model's new windows a little, because
        the folds fit fewer windows; the errors' estimate does not, so it is below 1 even where the errors are
        the spread: about 0.6-0.9.)
        """
        k = float(np.mean(self.inverse(held)))
        dof2 = n_eff * self.dof
        if error_ratio is not None:
            k, dof2 = k * (1.0 + float(error_ratio)) / 2.0, 2.0 * dof2
        return float(self.transform(k * stats.f.ppf(1.0 - rate, self.dof, dof2)))

    @staticmethod
    def inverse(g):
        return np.asarray(g, dtype=float) ** 3

    def statistic(self, X) -> np.ndarray:
        """``z' S^-1 z / d`` of the rows of ``X`` (raw features, and with ``by_window`` their standard errors;
        with covariates, of the residuals ``e``), shape (n,); NaN rows give NaN."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if self.by_window:
            X, se = _features_and_errors(X)
            Z = (X - self.mean) / se
        else:
            Z = (X - self.mean) / self.scale
        if self.n_covariates:
            return self._conditional_statistic(Z)
        # Row by row (no BLAS blocking across rows), so one window's value does not depend on its batch.
        return np.einsum("ij,jk,ik->i", Z, self.precision, Z, optimize=False) / Z.shape[1]

    def covariate_weight(self, X) -> np.ndarray:
        """The weight ``w`` of the covariates in the statistic of each row of ``X`` (:func:`covariate_taper`); 0
        for a row whose covariates are not all finite (its statistic is then the marginal one)."""
        Z = (np.atleast_2d(np.asarray(X, dtype=float)) - self.mean) / self.scale
        return self._weight(Z[:, -self.n_covariates:])

    def _weight(self, Zc: np.ndarray) -> np.ndarray:
        q = np.einsum("ij,jk,ik->i", Zc, self.covariate_precision, Zc, optimize=False)
        return np.where(np.isfinite(q), covariate_taper(np.sqrt(np.maximum(q, 0.0)), self.taper), 0.0)

    def _conditional_statistic(self, Z: np.ndarray) -> np.ndarray:
        k = self.n_covariates
        w = self._weight(Z[:, -k:])
        Zc = np.where(np.isfinite(Z[:, -k:]), Z[:, -k:], 0.0)  # (weight 0 where a covariate is missing)
        # Row by row here too (einsum without BLAS), so that a window scores the same bits alone or in a batch.
        E = Z[:, :-k] - w[:, None] * np.einsum("ij,jk->ik", Zc, self.coef, optimize=False)
        out = np.full(Z.shape[0], np.nan)
        t = 2.0 * w - w * w  # the share of the explained correlation that the residual no longer has
        for ti in np.unique(t[np.isfinite(t)]):
            rows = t == ti
            cov = self.tested_correlation - ti * self.explained
            sd = np.sqrt(np.maximum(np.diag(cov), 1e-12))
            P = self.precision if ti == 1.0 else _shrunk_precision(_correlation(cov), self.shrinkage)[0]
            Ei = E[rows] / sd
            # One row at a time: einsum's kernel over several rows can round differently from one row alone.
            out[rows] = [float(e @ P @ e) / Ei.shape[1] for e in Ei]
        return out

    def arrays(self, prefix: str) -> dict:
        out = {f"{prefix}_mean": self.mean, f"{prefix}_scale": self.scale, f"{prefix}_precision": self.precision,
               f"{prefix}_shrinkage": np.float64(self.shrinkage), f"{prefix}_dof": np.float64(self.dof),
               f"{prefix}_by_window": np.bool_(self.by_window)}
        if self.n_covariates:
            out.update({f"{prefix}_{key}": getattr(self, key) for key in _COVARIATE_ARRAYS})
            out[f"{prefix}_taper"] = np.asarray(self.taper, dtype=float)
        return out

    @classmethod
    def from_arrays(cls, npz, prefix: str) -> GaussianModel:
        a = _finite_arrays(npz, prefix, ("mean", "scale", "precision", "shrinkage", "dof"))
        files = getattr(npz, "files", npz)
        n = a["mean"].size
        d = a["precision"].shape[0] if a["precision"].ndim == 2 else -1
        # (a model without covariates, and files written before they existed, have no covariate arrays)
        extra = _finite_arrays(npz, prefix, _COVARIATE_ARRAYS) if f"{prefix}_coef" in files else {}
        # (files written before the taper was a parameter have none: they used LEGACY_COVARIATE_TAPER)
        taper = LEGACY_COVARIATE_TAPER
        if f"{prefix}_taper" in files:
            saved = _finite_arrays(npz, prefix, ("taper",))["taper"]
            if not (saved.shape == (2,) and 0.0 <= saved[0] < saved[1]):
                raise DataError(f"{prefix}_taper must be two radii 0 <= start < end, got {saved!r}")
            taper = (float(saved[0]), float(saved[1]))
        k = n - d
        shapes = {"coef": (k, d), "tested_correlation": (d, d), "explained": (d, d), "covariate_precision": (k, k)}
        if (a["mean"].ndim != 1 or d <= 0 or a["scale"].shape != (n,) or a["precision"].shape != (d, d)
                or (k != 0 and not extra) or any(v.shape != shapes[key] for key, v in extra.items())):
            raise DataError(f"{prefix}: inconsistent shapes mean {a['mean'].shape}, scale {a['scale'].shape}, "
                            f"precision {a['precision'].shape}"
                            + "".join(f", {key} {v.shape}" for key, v in extra.items()))
        if not (np.all(a["scale"] > 0) and float(a["dof"].ravel()[0]) > 0):
            raise DataError(f"{prefix}: scale and dof must be > 0")
        # (files written before the window scale existed have no flag: the training scale)
        key = f"{prefix}_by_window"
        by_window = bool(np.asarray(npz[key]).ravel()[0]) if key in files else False
        return cls(a["mean"], a["scale"], a["precision"], float(a["shrinkage"].ravel()[0]), float(a["dof"].ravel()[0]),
                   by_window, taper=taper, **extra)


_COVARIATE_ARRAYS = ("coef", "tested_correlation", "explained", "covariate_precision")


def _correlation(cov: np.ndarray) -> np.ndarray:
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sd[~(sd > 0)] = 1.0
    return cov / np.outer(sd, sd)


def _shrunk_precision(R: np.ndarray, shrinkage: float) -> tuple:
    """``(S^-1, dof)`` of a correlation matrix ``R`` shrunk toward the identity (:class:`GaussianModel`)."""
    d = R.shape[0]
    S = (1.0 - shrinkage) * R + shrinkage * np.eye(d)
    lam, V = np.linalg.eigh(S)
    lam = np.maximum(lam, shrinkage * 1e-3)
    # With the precision shrunk, T2 is a weighted sum of chi2(1) terms, weights r / ((1 - s) r + s) for the
    # eigenvalues r of R; its tail is that of chi2 with Satterthwaite's degrees of freedom, not with d.
    r = np.maximum(np.linalg.eigvalsh(R), 0.0)
    w = r / ((1.0 - shrinkage) * r + shrinkage)
    dof = float(np.sum(w) ** 2 / np.sum(w**2)) if np.sum(w**2) > 0 else float(d)
    return (V / lam) @ V.T, dof


#: Where the covariates' weight falls from 1 to 0 by default: their Mahalanobis radius in training spreads
#: (:func:`covariate_taper`, ``PartDetector(covariate_taper=)``; docs/monitoring.md, "0.7").
COVARIATE_TAPER = (2.0, 3.0)
#: The taper of models saved before it was a parameter (saved formats up to 6).
LEGACY_COVARIATE_TAPER = (2.5, 3.5)


def covariate_taper(radius: np.ndarray, taper=COVARIATE_TAPER) -> np.ndarray:
    """The weight of the covariates in the conditional statistic, by their Mahalanobis radius from the training
    windows: 1 within ``taper[0]``, 0 beyond ``taper[1]``, a cosine step between.

    Within the spread of normal windows the covariates' deviation is estimation error, which the tested features
    share and the conditioning removes; far beyond it the covariates have really moved (their own part has
    changed), and conditioning on them would carry that change into the tested part, so the statistic falls back
    to the marginal one.
    """
    lo, hi = taper
    r = np.asarray(radius, dtype=float)
    a = np.clip((r - lo) / (hi - lo), 0.0, 1.0)
    return np.where(np.isfinite(r), 0.5 * (1.0 + np.cos(np.pi * a)), np.nan)


def _features_and_errors(X: np.ndarray) -> tuple:
    """``(x, se)`` of rows ``[x, se]`` (``GaussianModel`` with ``by_window``); a standard error that is not
    positive makes the row NaN (it cannot be scaled)."""
    d = X.shape[1] // 2
    x, se = X[:, :d], X[:, d:]
    return x, np.where(se > 0, se, np.nan)


def _finite_arrays(npz, prefix: str, names) -> dict:
    a = {k: np.asarray(npz[f"{prefix}_{k}"]) for k in names}
    for k, v in a.items():
        if not (np.issubdtype(v.dtype, np.number) and not np.iscomplexobj(v)) or not np.all(np.isfinite(v)):
            raise DataError(f"{prefix}_{k} must hold finite real numbers")
    return a


class OneClassModel:
    """A fitted one-class SVM of one model part, evaluated in NumPy (so it saves and reloads exactly).

    ``decision(X) = sum_i dual_coef_i exp(-gamma |z - sv_i|^2) + intercept`` with ``z = (X - mean) / scale``;
    identical to ``sklearn.svm.OneClassSVM.decision_function`` of the model it was taken from.

    Attributes
    ----------
    mean, scale : ndarray of shape (n_features,)
        Standardisation from the training windows.
    support_vectors : ndarray of shape (n_sv, n_features)
        In standardised coordinates.
    dual_coef : ndarray of shape (n_sv,)
    intercept : float
        ``-rho``.
    gamma : float
    """

    #: The resampled set the SVM was fitted on (set by :meth:`fit`; not saved).
    resampled_: np.ndarray

    def __init__(self, mean, scale, support_vectors, dual_coef, intercept, gamma):
        self.mean = np.asarray(mean, dtype=float)
        self.scale = np.asarray(scale, dtype=float)
        self.support_vectors = np.asarray(support_vectors, dtype=float)
        self.dual_coef = np.asarray(dual_coef, dtype=float).ravel()
        self.intercept = float(intercept)
        self.gamma = float(gamma)

    @classmethod
    def fit(cls, X, alpha, *, n_resample, nu, gamma, rng, resampling="covariance", variance_kept=0.95,
            variance_floor=0.1) -> OneClassModel:
        """Standardise by the windows ``X``, resample, fit an RBF ``OneClassSVM`` (the paper's Sec. 4.2).

        The resampling is the paper's rule applied in decorrelated coordinates by default: the windows' features
        are strongly correlated (the knots move together with the gain), so independent per-coefficient draws make
        an isotropic cloud while real windows vary along a few directions (docs/monitoring.md).

        ``resampling="per_coefficient"``: ``N(0, alpha)`` per standardised coefficient (SPEC's literal rule);
        ``"covariance"``: ``N(0, alpha * (V_k diag(max(lam_k, floor)) V_k^T + floor (I - V_k V_k^T)))``, the
        leading ``k`` principal components of the standardised windows (those that hold ``variance_kept`` of
        their variance) at their own variance and every other direction at ``variance_floor``. The resampled set
        is kept as ``resampled_`` (not saved).
        """
        from sklearn.svm import OneClassSVM

        X = np.asarray(X, dtype=float)
        mean = X.mean(axis=0)
        scale = X.std(axis=0, ddof=1)
        scale[~(scale > 0)] = 1.0
        Z = _resample((X - mean) / scale, alpha, int(n_resample), rng, resampling, variance_kept, variance_floor)
        # Kernel length scale^2 = the mean squared norm of the resampled cloud, d * Var(Z): the kernel width follows
        # the spread of the cloud and its dimension (scikit-learn's "scale" rule).
        g = 1.0 / (2.0 * Z.shape[1] * Z.var()) if gamma == "scale" else float(gamma)
        svm = OneClassSVM(kernel="rbf", nu=nu, gamma=g).fit(Z)
        model = cls(mean, scale, svm.support_vectors_, svm.dual_coef_, svm.intercept_[0], g)
        model.resampled_ = Z
        return model

    kind = "svm"
    transform = staticmethod(lambda s: s)

    def statistic(self, X) -> np.ndarray:
        """Outlyingness ``-decision(X)``: larger is further out."""
        return -self.decision(X)

    def bound(self, held: np.ndarray, rate: float, n_eff: float) -> float:
        """Threshold of ``statistic`` from held-out values: the Student prediction bound (module docstring)."""
        m, s = float(np.mean(held)), float(np.std(held, ddof=1))
        return m + float(stats.t.ppf(1.0 - rate, df=n_eff - 1.0)) * s * np.sqrt(1.0 + 1.0 / n_eff)

    def standardise(self, X) -> np.ndarray:
        return (np.atleast_2d(np.asarray(X, dtype=float)) - self.mean) / self.scale

    def decision(self, X) -> np.ndarray:
        """Decision values of the rows of ``X`` (raw features), shape (n,); NaN rows give NaN."""
        Z = self.standardise(X)
        d2 = np.sum((Z[:, None, :] - self.support_vectors[None, :, :]) ** 2, axis=2)
        # A row-wise sum, not a matrix product: BLAS blocking would make a row's value depend on how many rows are
        # evaluated together, and streaming (one window) must equal batch scoring bit for bit.
        return np.sum(np.exp(-self.gamma * d2) * self.dual_coef, axis=1) + self.intercept

    def arrays(self, prefix: str) -> dict:
        return {f"{prefix}_mean": self.mean, f"{prefix}_scale": self.scale,
                f"{prefix}_support_vectors": self.support_vectors, f"{prefix}_dual_coef": self.dual_coef,
                f"{prefix}_intercept": np.float64(self.intercept), f"{prefix}_gamma": np.float64(self.gamma)}

    @classmethod
    def from_arrays(cls, npz, prefix: str) -> OneClassModel:
        """The model saved under ``prefix``; shapes and values are checked (a saved file is outside data)."""
        a = _finite_arrays(npz, prefix, ("mean", "scale", "support_vectors", "dual_coef", "intercept", "gamma"))
        d = a["mean"].size
        sv = a["support_vectors"]
        if (a["mean"].ndim != 1 or d == 0 or a["scale"].shape != (d,) or sv.ndim != 2 or sv.shape[1] != d
                or a["dual_coef"].size != sv.shape[0] or a["intercept"].size != 1 or a["gamma"].size != 1):
            raise DataError(f"{prefix}: inconsistent shapes mean {a['mean'].shape}, scale {a['scale'].shape}, "
                            f"support_vectors {sv.shape}, dual_coef {a['dual_coef'].shape}")
        if not (np.all(a["scale"] > 0) and float(a["gamma"].ravel()[0]) > 0):
            raise DataError(f"{prefix}: scale and gamma must be > 0")
        return cls(a["mean"], a["scale"], sv, a["dual_coef"], float(a["intercept"].ravel()[0]),
                   float(a["gamma"].ravel()[0]))


RESAMPLING_KINDS = ("covariance", "per_coefficient")


def _resample(Zt, alpha, n, rng, kind, kept, floor) -> np.ndarray:
    """``n`` synthetic vectors around the standardised training windows ``Zt`` (``OneClassModel.fit``)."""
    d = Zt.shape[1]
    if kind == "per_coefficient":
        return rng.standard_normal((n, d)) * np.sqrt(alpha)
    if kind != "covariance":
        raise ValueError(f"unknown resampling {kind!r}; use one of {RESAMPLING_KINDS}")
    _, sv, vt = np.linalg.svd(Zt - Zt.mean(axis=0), full_matrices=False)
    lam = sv ** 2 / max(Zt.shape[0] - 1, 1)
    total = lam.sum()
    k = int(np.searchsorted(np.cumsum(lam) / total, kept) + 1) if total > 0 else 0
    k = min(k, lam.size)
    lead = np.maximum(lam[:k], floor)
    E = rng.standard_normal((n, d)) * np.sqrt(floor)
    E += (rng.standard_normal((n, k)) * np.sqrt(lead - floor)) @ vt[:k]
    return E * np.sqrt(alpha)




@dataclass(frozen=True)
class Calibration:
    """The alarm threshold of one part and how it was set (:func:`calibrate`).

    Attributes
    ----------
    threshold : float
        On the detector's normalising scale; ``p = threshold - g(statistic)``.
    alarm_rate : float
        The expected rate of alarms on normal windows (the monitor's ``false_alarm_rate``).
    target_rate : float
        The rate per window of ``p < 0`` on normal windows that gives ``alarm_rate`` after the vote.
    held_out_mean, held_out_sd : float
        Mean and standard deviation of the held-out statistics on that scale.
    n_effective : float
        Independent windows the held-out statistics stand for.
    held_out_rate : float
        Fraction of the held-out training windows beyond the threshold (an empirical check of ``target_rate``).
    in_sample_mean : float
        Mean of the in-sample statistics of the final detector (the gap to ``held_out_mean`` is what fitting
        on the same windows hides).
    error_ratio : float
        ``scale="pooled"``: the held-out scale the windows' own standard errors give, as a fraction of the one the
        training windows give (:meth:`GaussianModel.bound`); NaN for the other scales (and files saved before it).
    marginal_threshold : float
        A pooled part with covariates (the spatial part): the threshold of the training scale alone, for a window
        whose covariates have moved out of their normal range. Its standard errors are those given the
        covariates, so they say nothing of the marginal statistic the taper falls back to there; the threshold a
        window gets moves from ``threshold`` to this one with the covariates' share ``2 w - w^2`` of the taper
        (:meth:`threshold_at`). NaN otherwise (``threshold`` for every window; files saved before it).
    """

    threshold: float
    alarm_rate: float
    target_rate: float
    held_out_mean: float
    held_out_sd: float
    n_effective: float
    held_out_rate: float
    in_sample_mean: float
    error_ratio: float = float("nan")
    marginal_threshold: float = float("nan")

    #: Fields that files saved before them lack (NaN when loaded).
    _LATER = ("error_ratio", "marginal_threshold")

    def to_dict(self) -> dict:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        return cls(**{k: float(d[k]) if k in d or k not in cls._LATER else float("nan")
                      for k in cls.__dataclass_fields__})

    def threshold_at(self, share) -> np.ndarray:
        """The threshold of windows whose covariates have the share ``share = 2 w - w^2`` (1 within their normal
        range, 0 beyond the taper): ``threshold`` where ``marginal_threshold`` is NaN."""
        share = np.asarray(share, dtype=float)
        if not np.isfinite(self.marginal_threshold):
            return np.full(share.shape, self.threshold)
        return share * self.threshold + (1.0 - share) * self.marginal_threshold


def window_correlation(lag, window_fraction: float, n_average: int = 1) -> np.ndarray:
    """Correlation of a window statistic ``lag`` windows apart: windows correlate as the scans they share,
    ``max(0, 1 - lag * window_fraction)``, and a mean over ``n_average`` consecutive windows as the mean of those."""
    lag = np.abs(np.asarray(lag, dtype=float))
    i = np.arange(n_average)
    d = i[:, None] - i[None, :]
    base = lambda k: np.maximum(0.0, 1.0 - np.abs(k) * window_fraction)  # noqa: E731
    num = np.array([base(x + d).sum() for x in lag.ravel()]).reshape(lag.shape)
    return num / base(d).sum()


@functools.lru_cache(maxsize=64)  # a fixed 200,000-draw sample per call: the same arguments, the same rate
def window_rate(alarm_rate: float, *, n_recent: int, votes: int, window_fraction: float,
                n_average: int = 1) -> float:
    """The per-window exceedance probability that makes ``votes`` of ``n_recent`` windows exceed with probability
    ``alarm_rate``, for a stationary Gaussian statistic correlated as :func:`window_correlation`.

    From a fixed Monte-Carlo sample (deterministic); never below ``alarm_rate`` itself.
    """
    k = np.arange(n_recent)
    corr = window_correlation(k[:, None] - k[None, :], window_fraction, n_average)
    L = np.linalg.cholesky(corr + 1e-12 * np.eye(n_recent))
    draws = np.sort(np.random.default_rng(20261215).standard_normal((200_000, n_recent)) @ L.T, axis=1)
    # The vote fires when the votes-th largest of the n_recent draws is beyond the threshold.
    kth = draws[:, n_recent - votes]
    z = float(np.quantile(kth, 1.0 - alarm_rate))
    return float(max(stats.norm.sf(z), alarm_rate))


def calibrate(X, fit, *, rate: float, guard: int, n_folds: int | None, window_fraction: float, alarm_rate=None,
              errors=None):
    """Fit a detector on all rows of ``X`` and set its threshold from blocked cross-validation.

    Parameters
    ----------
    X : ndarray of shape (n_windows, n_features)
        Features of the training windows, in time order.
    fit : callable
        ``fit(X_subset) -> detector`` (a :class:`GaussianModel` or :class:`OneClassModel`).
    rate : float
        Target false-alarm rate per window, in (0, 0.5).
    alarm_rate : float, optional
        The alarm rate ``rate`` stands for (recorded in the calibration; default ``rate``).
    guard : int
        Windows on each side of a held-out block left out of its fold's fit (those that share scans with it).
    n_folds : int or None
        Contiguous blocks in time; None: one block per window (leave one window out, with its guard).
    window_fraction : float
        ``step / window``: independent windows per window.
    errors : ndarray of shape (n_windows, n_tested), optional
        The training windows' own standard errors of the tested features (``scale="pooled"``; Gaussian model
        only). Their median per feature says how far the windows would spread if those errors were the whole
        story; the held-out scale is then the mean of that and the training windows' own
        (:meth:`GaussianModel.bound`), which halves the weight of a training period that happened to spread
        more, or less, than its windows' errors.

    Returns
    -------
    (detector, Calibration)
    """
    X = np.asarray(X, dtype=float)
    n = X.shape[0]
    model = fit(X)
    g_in = model.transform(model.statistic(X))
    # The folds' fits have fewer windows than the final one, so their held-out statistics overstate its
    # out-of-sample spread, the more so the larger the block (n_folds=None: one window per block overstates least).
    folds = np.array_split(np.arange(n), n if n_folds is None else min(n_folds, n))
    held = np.full(n, np.nan)
    for block in folds:
        keep = np.ones(n, bool)
        keep[max(block[0] - guard, 0):block[-1] + guard + 1] = False
        if keep.sum() < 3:
            continue
        held[block] = model.transform(fit(X[keep]).statistic(X[block]))
    held = held[np.isfinite(held)]
    if held.size < 3:
        raise DataError(f"{n} training windows are too few to calibrate the alarm threshold by cross-validation "
                        f"(each fold must keep 3 windows that share no scan with it): train on more data")
    n_eff = max(held.size * window_fraction, 2.0)  # window_fraction: independent windows per window
    m, s = float(held.mean()), float(held.std(ddof=1))
    if errors is not None and not isinstance(model, GaussianModel):
        raise ParameterError(f"errors= (the pooled scale) needs the Gaussian model, got {type(model).__name__}")
    ratio = None if errors is None else _errors_scale(model, X, errors, n_eff) / float(np.mean(model.inverse(held)))
    thr = model.bound(held, rate, n_eff) if ratio is None else model.bound(held, rate, n_eff, error_ratio=ratio)
    # Errors given the covariates speak for the conditional statistic only: where the taper falls back to the
    # marginal one (a covariate that really moved), the training scale's threshold holds.
    marginal = model.bound(held, rate, n_eff) if ratio is not None and model.n_covariates else float("nan")
    cal = Calibration(threshold=thr, alarm_rate=rate if alarm_rate is None else float(alarm_rate), target_rate=rate,
                      held_out_mean=m, held_out_sd=s, n_effective=n_eff, held_out_rate=float(np.mean(held > thr)),
                      in_sample_mean=float(np.mean(g_in)), error_ratio=float("nan") if ratio is None else ratio,
                      marginal_threshold=marginal)
    return model, cal


def _errors_scale(model: GaussianModel, X: np.ndarray, errors, n_eff: float) -> float:
    """The mean statistic of a new window if each tested feature spread as the median of the training windows' own
    standard errors: the in-sample mean of the training deviations rescaled feature by feature to that spread,
    times ``1 + 1 / n_eff`` for the error of the training mean (what a new window adds to the in-sample spread).

    With ``k`` covariates the standard errors are those given the covariates (the spread that conditioning
    leaves, as :func:`cdmpm.features.spatial_summary_se`), so what is rescaled is each tested feature's residual
    from its regression on them, to that spread from the residuals' own; the part the covariates explain is kept.
    A new window's residual then also carries the error of the regression's coefficients: the factor is
    ``1 + (1 + k) / n_eff``, the mean leverage of a new point in a regression with an intercept and ``k``
    covariates on ``n_eff`` independent windows.
    """
    E = np.asarray(errors, dtype=float)
    E = np.where(np.isfinite(E) & (E > 0), E, np.nan)
    d = E.shape[1] if E.ndim == 2 else -1
    if E.ndim != 2 or E.shape[0] != X.shape[0] or not 0 < d <= X.shape[1] or np.isnan(E).all(axis=0).any():
        raise DataError(f"errors must hold a positive standard error of every tested feature in some of the "
                        f"{X.shape[0]} training windows (shape ({X.shape[0]}, n_tested)), got shape {E.shape}")
    se = np.nanmedian(E, axis=0)
    Xr = X.copy()
    k = model.n_covariates
    if k == 0:
        Xr[:, :d] = model.mean[:d] + (X[:, :d] - model.mean[:d]) * (se / model.scale[:d])
    else:
        if d != X.shape[1] - k:
            raise DataError(f"errors must hold the standard errors of the {X.shape[1] - k} tested features (the "
                            f"covariates have none), got {d}")
        Z = (X - model.mean) / model.scale
        explained = Z[:, d:] @ model.coef
        residual_sd = np.sqrt(np.maximum(np.diag(model.tested_correlation - model.explained), 1e-12))
        Zs = explained + (Z[:, :d] - explained) * (se / (model.scale[:d] * residual_sd))
        Xr[:, :d] = model.mean[:d] + Zs * model.scale[:d]
    return float(np.mean(model.statistic(Xr))) * (1.0 + (1.0 + k) / n_eff)


#: The paper's variance inflation of the SVM's resampling per part (SPEC section 4: alpha_T, alpha_S, alpha_N).
SVM_INFLATION = {"temporal": 3.0, "spatial": 1.5, "noise": 3.0}


def _fraction(x, name: str, lo: float, hi: float, *, closed_hi: bool = True) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.floating)):
        raise ParameterError(f"{name} must be a number in ({lo}, {hi}{']' if closed_hi else ')'}, got {x!r}")
    if not (lo < x < hi or (closed_hi and x == hi)):
        raise ParameterError(f"{name} must be in ({lo}, {hi}{']' if closed_hi else ')'}, got {x!r}")
    return float(x)


class PartDetector(ParamsMixin):
    """The detector of one model part and its calibration: configuration, and after :meth:`fit` the fitted model.

    Parameters
    ----------
    kind : {"gaussian", "svm"}
        :class:`GaussianModel` (default) or the paper's resampled one-class SVM (:class:`OneClassModel`).
    scale : {"auto", "training", "window", "pooled"}
        Gaussian: what standardises the features and sets the threshold's scale. ``"training"``: the training
        windows' spread. ``"window"``: each window's own standard errors (``GaussianModel(by_window=True)``; the
        part's feature map must give them, :meth:`cdmpm.FeatureMap.standard_errors`). ``"pooled"``: the training
        spread, with the threshold's scale the mean of the training windows' and the one their own standard errors
        give, each with the weight of the training windows (:func:`calibrate`); new windows are scored as with
        ``"training"``, so a window's own errors never enter its score. ``"auto"`` (default): ``"pooled"`` for a
        Gaussian detector of a part whose feature map gives standard errors (the temporal, spatial and alignment
        parts; the spatial part's since 0.10), ``"training"`` otherwise; :attr:`Calibration.error_ratio` is finite
        where it pooled. docs/monitoring.md compares them ("0.9", "0.10").
    false_alarm_rate : float or None
        Target rate of alarms on normal windows (default 0.01); None (SVM only) keeps the SVM's own decision
        uncalibrated, as in the paper.
    shrinkage : float
        Gaussian: weight of the identity in the correlation matrix, in (0, 1] (default 0.3).
    n_folds : int or None
        Contiguous blocks of the cross-validation that calibrates the threshold (default 5); None: one per training
        window, with the windows that share scans with it left out of its fit (leave one window out: tighter
        thresholds, measured and not the default in docs/monitoring.md).
    inflation : float, optional
        SVM: variance inflation of the resampling (default the paper's 3 temporal, 1.5 spatial, 3 noise).
    n_resample : int
        SVM: synthetic vectors (default 500).
    nu : float
        SVM: ``OneClassSVM`` nu, in (0, 1] (default 0.02).
    rbf_gamma : "scale" or float
        SVM: RBF kernel coefficient on the standardised features (default ``"scale"``: ``1 / (2 d Var(Z))`` of
        the resampled set ``Z``).
    resampling : {"covariance", "per_coefficient"}
        SVM: synthetic vectors from the leading principal components plus a floor (default) or per coefficient as
        in SPEC section 4 (:meth:`OneClassModel.fit`).
    variance_kept, variance_floor : float
        SVM: share of the training variance in the leading components (default 0.95) and the variance of every
        other direction in units of a coefficient's training variance (default 0.1).
    seed : int
        SVM: seed of the resampling (each part draws from its own stream).
    covariate_taper : (float, float)
        Gaussian with covariates: the Mahalanobis radii of the covariates (in training spreads) where their weight
        in the statistic starts to fall from 1 and reaches 0 (default ``(2.0, 3.0)``; ``(2.5, 3.5)`` up to saved
        format 6; :func:`covariate_taper`). A narrower taper conditions less on a covariate that has partly moved
        (a temporal change the temporal part does not yet see), a wider one conditions more on a covariate that
        strays (docs/monitoring.md, "0.7").

    Attributes
    ----------
    model_ : GaussianModel or OneClassModel
    calibration_ : Calibration or None
        None for the SVM's own decision (``false_alarm_rate=None``).
    n_covariates_ : int
        Trailing covariates of the part's feature rows (:meth:`cdmpm.FeatureMap.n_covariates`): the Gaussian
        model conditions on them, the SVM leaves them out (:attr:`conditions`).
    """

    _PARAMS = ("kind", "false_alarm_rate", "shrinkage", "n_folds", "inflation", "n_resample", "nu", "rbf_gamma",
               "resampling", "variance_kept", "variance_floor", "seed", "scale", "covariate_taper")

    def __init__(self, kind="gaussian", false_alarm_rate=0.01, shrinkage=0.3, n_folds=5, inflation=None,
                 n_resample=500, nu=0.02, rbf_gamma="scale", resampling="covariance", variance_kept=0.95,
                 variance_floor=0.1, seed=0, scale="auto", covariate_taper=COVARIATE_TAPER):
        self.kind = kind
        self.covariate_taper = covariate_taper
        self.scale = scale
        self.false_alarm_rate = false_alarm_rate
        self.shrinkage = shrinkage
        self.n_folds = n_folds
        self.inflation = inflation
        self.n_resample = n_resample
        self.nu = nu
        self.rbf_gamma = rbf_gamma
        self.resampling = resampling
        self.variance_kept = variance_kept
        self.variance_floor = variance_floor
        self.seed = seed

    def check(self) -> None:
        """Raise :class:`~cdmpm.errors.ParameterError` naming the first bad parameter."""
        if self.kind not in DETECTORS:
            raise ParameterError(f"detector kind must be one of {DETECTORS}, got {self.kind!r}")
        if self.scale not in SCALES:
            raise ParameterError(f"detector scale must be one of {SCALES}, got {self.scale!r}")
        if self.scale in ("window", "pooled") and self.kind != "gaussian":
            raise ParameterError(f"detector scale={self.scale!r} (the windows' standard errors) needs "
                                 f"kind='gaussian'")
        if self.false_alarm_rate is None:
            if self.kind != "svm":
                raise ParameterError("false_alarm_rate=None (the paper's uncalibrated decision) needs kind='svm'")
        else:
            _fraction(self.false_alarm_rate, "false_alarm_rate", 0.0, 0.5, closed_hi=False)
        _fraction(self.shrinkage, "shrinkage", 0.0, 1.0)
        if self.n_folds is not None:
            check_int(self.n_folds, "n_folds", minimum=2)
        if self.inflation is not None:
            check_positive(self.inflation, "inflation")
        check_int(self.n_resample, "n_resample", minimum=10)
        _fraction(self.nu, "nu", 0.0, 1.0)
        g = self.rbf_gamma
        if not (g == "scale" or (isinstance(g, (int, float, np.floating)) and not isinstance(g, bool)
                                 and np.isfinite(g) and g > 0)):
            raise ParameterError(f"rbf_gamma must be 'scale' or a number > 0, got {g!r}")
        if self.resampling not in RESAMPLING_KINDS:
            raise ParameterError(f"resampling must be one of {RESAMPLING_KINDS}, got {self.resampling!r}")
        _fraction(self.variance_kept, "variance_kept", 0.0, 1.0)
        check_positive(self.variance_floor, "variance_floor")
        check_int(self.seed, "seed", minimum=0)
        t = self.covariate_taper
        ok = (isinstance(t, (tuple, list)) and len(t) == 2
              and all(isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) for v in t)
              and np.isfinite(t).all() and 0.0 <= t[0] < t[1])
        if not ok:
            raise ParameterError(f"covariate_taper must be two radii (start, end) with 0 <= start < end, got {t!r}")

    @property
    def by_window(self) -> bool:
        """Whether the rows this detector reads are ``[features, standard errors]`` (``scale="window"``)."""
        return self.scale == "window"

    @property
    def pools_errors(self) -> bool:
        """Whether :meth:`fit` uses the training windows' standard errors where it is given them (``scale="pooled"``,
        and ``"auto"`` for the Gaussian model)."""
        return self.scale == "pooled" or (self.scale == "auto" and self.kind == "gaussian")

    @property
    def model_class(self) -> type:
        return GaussianModel if self.kind == "gaussian" else OneClassModel

    @property
    def conditions(self) -> bool:
        """Whether this detector conditions on a part's covariates (:meth:`cdmpm.FeatureMap.n_covariates`): the
        Gaussian model does; the SVM tests the part's own features only, without them."""
        return self.kind == "gaussian"

    def _fit_function(self, part: str, index: int, n_covariates: int = 0):
        """``fit(X) -> model`` (the same for the final fit and every cross-validation fold)."""
        if self.kind == "gaussian":
            taper = (float(self.covariate_taper[0]), float(self.covariate_taper[1]))
            return lambda X: GaussianModel.fit(X, shrinkage=float(self.shrinkage), by_window=self.by_window,
                                               n_covariates=n_covariates, taper=taper)
        inflation = SVM_INFLATION.get(part, 3.0) if self.inflation is None else float(self.inflation)
        # One random stream per part, so that one part's feature length does not change another's draws.
        return lambda X: OneClassModel.fit(
            X, inflation, n_resample=int(self.n_resample), nu=float(self.nu), gamma=self.rbf_gamma,
            rng=np.random.default_rng([int(self.seed), index]), resampling=self.resampling,
            variance_kept=float(self.variance_kept), variance_floor=float(self.variance_floor))

    def fit(self, X, *, part: str, index: int, window_rate: float, guard: int,
            window_fraction: float, n_covariates: int = 0, errors=None) -> PartDetector:
        """Fit the model on the training windows' features ``X`` (time order) and calibrate its threshold.

        ``window_rate`` is the per-window rate the vote turns into ``false_alarm_rate`` (:func:`window_rate`);
        ``guard`` and ``window_fraction`` as in :func:`calibrate`; ``part`` and ``index`` select the SVM's
        inflation and random stream; ``n_covariates``: trailing columns of ``X`` the statistic conditions on
        (:meth:`cdmpm.FeatureMap.n_covariates`); ``errors``: with ``scale="pooled"``, the training windows' standard
        errors of the tested features, one row per row of ``X`` (:func:`calibrate`).
        """
        if self.scale == "pooled" and errors is None:
            raise ParameterError(f"detector[{part!r}] has scale='pooled', which needs the training windows' "
                                 f"standard errors (errors=)")
        self.n_covariates_ = int(n_covariates)
        X = self._tested_input(X)
        fit = self._fit_function(part, index, self.n_covariates_ if self.conditions else 0)
        if self.false_alarm_rate is None:
            self.model_, self.calibration_ = fit(X), None
        else:
            n_folds = None if self.n_folds is None else int(self.n_folds)
            self.model_, self.calibration_ = calibrate(
                X, fit, rate=window_rate, guard=guard, n_folds=n_folds, window_fraction=window_fraction,
                alarm_rate=float(self.false_alarm_rate), errors=errors if self.pools_errors else None)
        return self

    def decision(self, X, *, variance_factor: float = 1.0) -> np.ndarray:
        """Decision values ``p`` (> 0 inside) of feature rows ``X``.

        ``variance_factor``: the rows are means of windows whose covariance is this times a window's (the Gaussian
        statistic is divided by it, so the calibration holds).
        """
        X = self._tested_input(X)
        if self.calibration_ is None:
            return self.model_.decision(X)
        stat = self.model_.statistic(X)
        if variance_factor != 1.0:
            stat = stat / variance_factor
        cal = self.calibration_
        if np.isfinite(cal.marginal_threshold):
            w = self.model_.covariate_weight(X)
            return cal.threshold_at(2.0 * w - w * w) - self.model_.transform(stat)
        return cal.threshold - self.model_.transform(stat)

    def _tested_input(self, X) -> np.ndarray:
        """The columns of feature rows ``X`` that the model reads: all, or without the covariates for a detector
        that does not condition on them."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        k = getattr(self, "n_covariates_", 0)
        return X[:, :-k] if k and not self.conditions else X

    def clone(self) -> PartDetector:
        """An unfitted copy with the same parameters."""
        return type(self)(**self.get_params())

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.get_params().items() if v != type(self)().get_params()[k]}
        return f"PartDetector({', '.join(f'{k}={v!r}' for k, v in changed.items())})"
