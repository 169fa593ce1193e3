"""The monitor's identifier: moving windows of closed-loop data -> per-window estimates.

:class:`WindowIdentifier` holds the identification settings of a monitor (those of :func:`cdmpm.identify` that do
not describe the process) and what it learns from the training period: the operating point that every window has
removed and, with ``priors="training"``, the kernel priors held fixed. :meth:`WindowIdentifier.estimate` identifies
one window and keeps a :class:`cdmpm.features.WindowEstimate` (a window that cannot be identified gives a
``missing`` estimate; it is never scored as a mismatch).
"""

from __future__ import annotations

import numpy as np

from ._params import ParamsMixin
from ._validate import as_bool_mask, as_float_vector, check_int, check_real
from .errors import DataError, DimensionError, NotIdentifiableError, ParameterError
from .features import Nominal, WindowEstimate
from .identify import SHARE_PREFILTERS, Regularization, identify
from .model import SpatialParams

__all__ = ["WindowIdentifier", "moved_offsets", "recentring", "window_ends"]

PRIORS = ("window", "training", "none")
OPERATING_POINTS = ("training", "window", "none")
SHAPE_PRIORS = ("training", "none")
#: Windows per span of the training period whose knots give ``shape_prior="training"``'s shape.
SHAPE_SPAN = 5


def window_ends(n_scans: int, window: int, step: int) -> np.ndarray:
    """Ends (exclusive) of the complete windows of ``n_scans`` scans: ``window, window + step, ...``."""
    return np.arange(window, n_scans + 1, step, dtype=np.int64)


def column_means(x: np.ndarray) -> np.ndarray:
    """Per-column mean over the finite entries (0 for a column without any), without NaN warnings
    (:func:`cdmpm._core.column_stats`, which sums the rows in turn as NumPy's ``sum(axis=0)`` does)."""
    from . import _core

    return np.asarray(_core.column_stats(np.ascontiguousarray(x, dtype=float))[0])


#: A window's offsets from the operating point count as evidence that it is off when their energy is at least
#: this multiple of what the window's noise model explains (normal closed-loop windows: 0.6-1.0).
RECENTRE_RATIO = 2.0


def recentring(yw, y_offset, res) -> float:
    """How far to move the operating point toward a window's means: 0, or the empirical-Bayes share
    ``1 - pred / obs`` when ``obs >= RECENTRE_RATIO * pred``.

    ``obs`` is the mean over the fit's bins of ``(mean_t y_i - y_offset_i)^2``; ``pred = s2 / (A(1)^2 n)``, the
    variance of the mean of ``n`` scans of the window's own noise model ``e / A(q)`` (``s2`` its innovation
    variance). An operating point that is right leaves offsets of about ``pred``; an error ``delta`` in it adds
    ``delta^2`` to every bin. Modelling that error as a per-bin intercept with variance ``tau^2 = obs - pred``,
    its posterior mean is the share ``tau^2 / obs`` of the window's offsets.
    """
    from . import _core

    bins = np.ascontiguousarray(res.diagnostics.valid_bins, dtype=bool)
    means, _, _, n = _core.column_stats(np.ascontiguousarray(yw, dtype=float), bins)  # (the fit's bins)
    off = np.asarray(y_offset, dtype=float)[bins]
    d = means - off
    d = d[np.isfinite(d)]
    a1 = 1.0 + float(np.sum(res.a))
    if n == 0 or d.size == 0 or not a1 != 0.0:
        return 0.0
    pred = float(res.diagnostics.noise_variance) / (a1 * a1 * n)
    obs = float(np.mean(d * d))
    if not (pred > 0 and np.isfinite(obs)) or obs < RECENTRE_RATIO * pred:
        return 0.0
    return 1.0 - pred / obs


def moved_offsets(yw, uw, offsets, share: float) -> tuple:
    """The operating point moved the ``share`` of the way to the window's means (``y`` and ``u`` alike: the
    intercept of the window's equation holds both)."""
    y0, u0 = (np.asarray(o, dtype=float) for o in offsets)
    return (y0 + share * (column_means(np.asarray(yw, float)) - y0),
            u0 + share * (column_means(np.asarray(uw, float)) - u0))


class WindowIdentifier(ParamsMixin):
    """Identify the monitor's windows (:func:`cdmpm.identify` with fixed settings).

    Parameters
    ----------
    na, nb, p, n_iter, tol, init_spatial, backend
        As in :func:`cdmpm.identify` (defaults 20, 50, 30, 5, 1e-6, None, ``"rust"``).
    priors : {"window", "training", "none"} or Regularization
        Kernel priors tuned by marginal likelihood in every window (default); tuned once on the first
        identifiable training window and then held (about 30 % faster, but not invariant to a change of the
        noise model: docs/monitoring.md); no regularisation; or these priors, fixed.
    noise_prior : bool
        Whether tuned priors include the noise model ``A``'s (:func:`cdmpm.identify`'s ``noise_prior``). False
        (default) leaves ``A`` unpenalised in every window (with ``priors="training"`` the held priors then have
        none either): the TC prior's shrinkage of ``A`` depends on the noise spectrum, so that a noise change
        alone moved the gains the spatial part reads (docs/monitoring.md, "0.7"). True is the paper's
        identification, and how monitors saved up to format 6 identified. It applies to tuned priors only: a
        given Regularization (and the priors ``priors="training"`` holds) decides by its own ``a``.
    shape_prior : {"training", "none"} or array_like of shape (p,)
        The knots' prior is flat along a reference shape (:func:`cdmpm.identify`'s ``prior_shape``), so it shrinks
        a window's knots toward a multiple of that shape instead of toward zero: ``"training"`` (default) the
        training period's (its knots identified with zero-mean priors in spans of ``SHAPE_SPAN`` windows, the
        element-wise median of the spans' unit-norm knots; fitted as ``shape_prior_``), ``"none"`` the paper's
        zero-mean priors (how monitors saved up to format 7 identified), or these knots. A zero-mean prior
        shrinks the far knots more the noisier the window, so a noise change alone moved the response's gain and
        width the spatial part reads (docs/monitoring.md, "0.8"). ``fit`` identifies the spans once more.
    operating_point : {"training", "window", "none"} or (y_offset, u_offset)
        What every window has removed before it is identified: the per-bin and per-actuator means of the whole
        training period (default), each window's own means (SPEC's convention: use it when the operating point
        drifts between training and scoring, at a cost in detection), nothing (deviation variables), or these
        offsets. In closed loop a window's means correlate with the noise through the feedback and take the
        low-frequency content that carries the steady-state gain: measured on the grid, gain x1.5 is found in
        0.62 of the settled windows with window means against 0.81 with the training means
        (docs/monitoring.md).
    recentre : bool
        With a fixed operating point (training or given): when a window's means sit further from it than the
        window's own noise model explains, move the operating point toward them and identify the window again
        (:func:`recentring`; default True). The training means of slow (low-pass) noise carry a sampling error
        that becomes a constant offset once the noise changes; the ARX fit then biases ``A`` and the pole
        (docs/monitoring.md). Windows whose offsets the noise explains are identified once, as without it.
    valid_bins : array_like of bool, shape (n_bins,), optional
        Bins to use (default every bin that is not all NaN in a window).
    alignment : bool or None
        Estimate every window's mapping error (``identify(..., alignment=True)``, :mod:`cdmpm.alignment`): None
        (default) when a part of the monitor needs it (:class:`cdmpm.AlignmentFeatures`), True always, False
        never (a part that needs it is then refused).
    shape_at_mapping : bool
        When the mapping is estimated, the knots the other parts read are those fitted with the estimated mapping
        (:meth:`cdmpm.features.WindowEstimate.shape_at_mapping`; default True), so that a shifted mapping is not
        read as a changed shape; False keeps the knots of the nominal mapping (docs/alignment.md). With a longer
        ``alignment_window`` the knots at the mapping are fitted on that span, not the window: the other parts
        then read the nominal knots.
    alignment_window : int, optional
        Scans the mapping estimate reads, ending with the window's last (at least the monitor's ``window``; default
        None: the window itself). The other estimates stay those of the window; the mapping is estimated with the
        window's ``(a, b)`` and priors held (``identify(alignment_history=)``). A window with fewer scans before it
        gets no mapping estimate (its alignment part does not vote), and the stream keeps ``alignment_window - 1``
        scans. The mapping's standard error falls as ``1 / sqrt(scans)`` (docs/alignment.md).
    share_prefilter : {"refit", "arx"}
        The noise filter the temporal part's first-lag share is fitted through (:func:`cdmpm.identify`'s
        ``share_prefilter``): an AR model refitted to the output less the first-order response (default since
        0.11), through which a noise change alone does not move the share, or the ARX fit's ``A`` (0.10's
        identification, and how monitors saved up to format 9 identified and still do when loaded). Measured on
        the condition grid and two unseen machines (docs/monitoring.md, "The first-lag share through a refitted
        filter").

    Attributes
    ----------
    offsets_ : (ndarray, ndarray) or None
        The ``(y_offset, u_offset)`` removed from every window (None: each window's own means, or nothing).
    regularization_ : Regularization or None
        The fixed priors (``priors="training"`` or a Regularization given), else None.
    shape_prior_ : ndarray of shape (p,) or None
        The reference shape every window's knots' prior is flat along (unit norm when learnt from the training
        period; None: zero-mean priors, or no training span was identifiable).
    """

    _PARAMS = ("na", "nb", "p", "n_iter", "tol", "init_spatial", "priors", "noise_prior", "shape_prior",
               "operating_point", "recentre", "valid_bins", "backend", "alignment", "shape_at_mapping",
               "alignment_window", "share_prefilter")

    def __init__(self, na=20, nb=50, p=30, n_iter=5, tol=1e-6, init_spatial=None, priors="window",
                 noise_prior=False, shape_prior="training", operating_point="training", recentre=True,
                 valid_bins=None, backend="rust", alignment=None, shape_at_mapping=True, alignment_window=None,
                 share_prefilter="refit"):
        self.na = na
        self.nb = nb
        self.p = p
        self.n_iter = n_iter
        self.tol = tol
        self.init_spatial = init_spatial
        self.priors = priors
        self.noise_prior = noise_prior
        self.shape_prior = shape_prior
        self.operating_point = operating_point
        self.recentre = recentre
        self.valid_bins = valid_bins
        self.backend = backend
        self.alignment = alignment
        self.shape_at_mapping = shape_at_mapping
        self.alignment_window = alignment_window
        self.share_prefilter = share_prefilter

    # -- checks ---------------------------------------------------------------------------------------------------

    def check(self) -> None:
        """Raise :class:`~cdmpm.errors.ParameterError` (or DimensionError) naming the first bad parameter."""
        check_int(self.na, "na", minimum=0)
        check_int(self.nb, "nb", minimum=0)
        check_int(self.p, "p", minimum=2)
        check_int(self.n_iter, "n_iter", minimum=1)
        if check_real(self.tol, "tol") < 0:
            raise ParameterError(f"tol must be >= 0, got {self.tol!r}")
        if self.init_spatial is not None and not isinstance(self.init_spatial, SpatialParams):
            raise ParameterError(f"init_spatial must be a SpatialParams or None, got {self.init_spatial!r}")
        if not (isinstance(self.priors, Regularization) or self.priors in PRIORS):
            raise ParameterError(f"priors must be one of {PRIORS} or a Regularization, got {self.priors!r}")
        if self.noise_prior not in (True, False):
            raise ParameterError(f"noise_prior must be True or False, got {self.noise_prior!r}")
        if self._given_shape():
            shape = as_float_vector(self.shape_prior, "shape_prior")
            if shape.size != int(self.p):
                raise DimensionError(f"shape_prior must hold the p = {self.p} knots, got shape {shape.shape}")
            if not np.any(shape != 0):
                raise ParameterError("shape_prior must not be all zero")
        elif not (isinstance(self.shape_prior, str) and self.shape_prior in SHAPE_PRIORS):
            raise ParameterError(f"shape_prior must be one of {SHAPE_PRIORS} or an array of the p knots, got "
                                 f"{self.shape_prior!r}")
        if not (self._given_offsets() or self.operating_point in OPERATING_POINTS):
            raise ParameterError(f"operating_point must be one of {OPERATING_POINTS} or a pair (y_offset, "
                                 f"u_offset), got {self.operating_point!r}")
        if self.recentre not in (True, False):
            raise ParameterError(f"recentre must be True or False, got {self.recentre!r}")
        if not (isinstance(self.share_prefilter, str) and self.share_prefilter in SHARE_PREFILTERS):
            raise ParameterError(f"share_prefilter must be one of {SHARE_PREFILTERS}, got {self.share_prefilter!r}")
        if self.valid_bins is not None:
            vb = self.valid_bins if isinstance(self.valid_bins, (str, bytes)) else np.asarray(self.valid_bins)
            if isinstance(vb, np.ndarray) and vb.ndim != 1:
                raise DimensionError(f"valid_bins must be one-dimensional (n_bins,), got shape {vb.shape}")
            as_bool_mask(vb, "valid_bins", getattr(vb, "size", 0))
        if self.backend not in ("rust", "numpy"):
            raise ParameterError(f"backend must be 'rust' or 'numpy', got {self.backend!r}")
        if self.alignment not in (None, True, False):
            raise ParameterError(f"alignment must be None, True or False, got {self.alignment!r}")
        if self.shape_at_mapping not in (True, False):
            raise ParameterError(f"shape_at_mapping must be True or False, got {self.shape_at_mapping!r}")
        if self.alignment_window is not None:
            check_int(self.alignment_window, "alignment_window", minimum=2)

    def estimates_alignment(self, needs=()) -> bool:
        """Whether windows get a mapping estimate, for parts that need ``needs``."""
        if self.alignment is False and "alignment" in needs:
            raise ParameterError("a part of the monitor needs the mapping estimate (alignment), but the identifier "
                                 "has alignment=False")
        return bool(self.alignment) or (self.alignment is None and "alignment" in needs)

    def span(self, window: int, needs=()) -> int:
        """Scans an estimate reads, ending with the window's last: ``window``, or ``alignment_window`` when the
        mapping is estimated (for parts that need ``needs``)."""
        if self.alignment_window is not None and self.estimates_alignment(needs):
            return max(int(window), int(self.alignment_window))
        return int(window)

    def _given_offsets(self) -> bool:
        return isinstance(self.operating_point, (tuple, list))

    def _given_shape(self) -> bool:
        return not isinstance(self.shape_prior, str)

    def valid_mask(self):
        return None if self.valid_bins is None else as_bool_mask(np.asarray(self.valid_bins), "valid_bins",
                                                                 np.asarray(self.valid_bins).size)

    # -- fit ------------------------------------------------------------------------------------------------------

    def fit(self, y, u, nominal: Nominal, *, window: int, step: int) -> WindowIdentifier:
        """Learn the training period's operating point, (``priors="training"``) its priors and
        (``shape_prior="training"``) its response's shape.

        ``y``, ``u``: the checked training arrays (scans in rows).
        """
        self.offsets_ = None
        self.shape_prior_ = None  # (a refit's training windows are identified without the last fit's shape)
        if self._given_offsets():
            if len(self.operating_point) != 2:
                raise ParameterError("operating_point must be a pair (y_offset, u_offset)")
            self.offsets_ = (as_float_vector(self.operating_point[0], "operating_point[0] (y_offset)",
                                             allow_nan=True),
                             as_float_vector(self.operating_point[1], "operating_point[1] (u_offset)"))
        elif self.operating_point == "training":
            self.offsets_ = (column_means(y), column_means(u))
        self.regularization_ = self.priors if isinstance(self.priors, Regularization) else None
        if self.priors == "training":
            for end in window_ends(y.shape[0], window, step):
                res = self._identify(y[end - window:end], u[end - window:end], nominal, "kernel")
                if res is not None:
                    self.regularization_ = res.regularization
                    break
        if self._given_shape():
            self.shape_prior_ = as_float_vector(self.shape_prior, "shape_prior").copy()
        elif self.shape_prior == "training" and self.priors != "none":  # (without priors there is no penalty)
            self.shape_prior_ = self._training_shape(y, u, nominal, window)
        return self

    def _training_shape(self, y, u, nominal: Nominal, window: int):
        """The element-wise median of the unit-norm knots (sign: a positive sum) of the training period identified
        in non-overlapping spans of ``SHAPE_SPAN`` windows (at least two spans, each at least a window long; one
        span of the whole period when it is shorter than two windows), with zero-mean priors. None when no span is
        identifiable.

        Long spans, because the zero-mean prior's shrinkage and the knots' noise both fall with the span's length:
        measured on the two unseen machines (seeds 0-2), the shape's cosine with the true knots is 0.986-0.998 from
        two spans of 2000 scans against 0.967-0.992 from the median of ten 400-scan windows, at the same cost."""
        n = int(y.shape[0])
        span = n if n < 2 * window else max(window, min(SHAPE_SPAN * window, n // 2))
        shapes = []
        for end in window_ends(n, span, span):
            res = self._identify(y[end - span:end], u[end - span:end], nominal, self._regularization(), shape=None)
            if res is None:
                continue
            c = np.asarray(res.c_als, dtype=float)
            norm = float(np.linalg.norm(c))
            if np.isfinite(norm) and norm > 0:
                shapes.append(c * (np.sign(np.sum(c)) or 1.0) / norm)
        if not shapes:
            return None
        shape = np.median(np.array(shapes), axis=0)
        norm = float(np.linalg.norm(shape))
        return shape / norm if norm > 0 else None

    def _regularization(self):
        if self.regularization_ is not None:
            return self.regularization_
        return "none" if self.priors == "none" else "kernel"

    def _detrend(self):
        if self.offsets_ is not None:
            return self.offsets_
        return self.operating_point != "none"

    # -- one window -----------------------------------------------------------------------------------------------

    def _identify(self, yw, uw, nominal: Nominal, regularization, alignment: bool = False, history=None,
                  shape="fitted"):
        before = None
        if alignment and self.alignment_window is not None:
            k = int(self.alignment_window) - np.asarray(yw).shape[0]
            if k > 0:
                if history is None or np.asarray(history[0]).shape[0] < k:
                    alignment = False  # the longer span is not there yet: no mapping estimate for this window
                else:
                    before = (np.asarray(history[0])[-k:], np.asarray(history[1])[-k:])

        if isinstance(shape, str):  # "fitted": the shape this identifier learnt (None before fit)
            shape = getattr(self, "shape_prior_", None)

        def run(detrend):
            return identify(yw, uw, centres=nominal.centres, bin_width=nominal.bin_width, delay=nominal.delay,
                            na=self.na, nb=self.nb, p=self.p, n_iter=self.n_iter, tol=self.tol,
                            init_spatial=self.init_spatial, regularization=regularization,
                            # (fixed priors carry their own a: None is the unpenalised noise model)
                            noise_prior=bool(self.noise_prior) or isinstance(regularization, Regularization),
                            prior_shape=shape,
                            valid_bins=self.valid_mask(), detrend=detrend, backend=self.backend,
                            # The monitor compares windows with windows identified alike, so a bias common to
                            # all cancels; the jackknife would only add variance and time.
                            pole_jackknife=False, alignment=alignment, alignment_history=before,
                            share_prefilter=self.share_prefilter)

        detrend = self._detrend()
        try:
            res = run(detrend)
            if self.recentre and self.offsets_ is not None:
                share = recentring(yw, self.offsets_[0], res)
                if share > 0.0:
                    res = run(moved_offsets(yw, uw, self.offsets_, share))
        except NotIdentifiableError:
            return None
        return res if res.diagnostics.identifiable else None

    def identify(self, yw, uw, nominal: Nominal, needs=(), history=None):
        """The full :class:`cdmpm.IdentificationResult` of one window, or None if it is not identifiable
        (``needs``: what the monitor's parts need, see :attr:`cdmpm.FeatureMap.needs`; ``history``: the scans
        ``(y, u)`` before the window, of which the mapping estimate reads the last ``alignment_window - len(yw)``).
        """
        return self._identify(yw, uw, nominal, self._regularization(), self.estimates_alignment(needs), history)

    def estimate(self, yw, uw, nominal: Nominal, needs=(), history=None) -> WindowEstimate:
        """What the monitor keeps of one window (``WindowEstimate.missing`` if it is not identifiable); ``needs``
        and ``history`` as in :meth:`identify`."""
        res = self.identify(yw, uw, nominal, needs, history)
        if res is None:
            return WindowEstimate.missing(int(self.na), int(self.nb), int(self.p), nominal.delay)
        est = WindowEstimate.from_result(res)
        # The knots at the estimated mapping are the window's own only when the mapping was estimated on it.
        own_span = self.alignment_window is None or int(self.alignment_window) <= np.asarray(yw).shape[0]
        return est.shape_at_mapping() if self.shape_at_mapping and own_span else est

    # -- persistence ----------------------------------------------------------------------------------------------

    def to_dict(self) -> tuple:
        """``(settings, arrays)``: JSON-ready settings and the arrays (offsets, valid bins) for an NPZ file."""
        params = self.get_params()
        arrays = {}
        params["tol"] = float(params["tol"])
        if isinstance(self.init_spatial, SpatialParams):
            s = self.init_spatial
            params["init_spatial"] = {"gain": s.gain, "width": s.width, "divergence": s.divergence,
                                      "attenuation": s.attenuation}
        if isinstance(self.priors, Regularization):
            params["priors"] = {"regularization": self.priors.to_dict()}
        if self._given_shape():
            arrays["shape_prior_given"] = as_float_vector(self.shape_prior, "shape_prior")
            params["shape_prior"] = "given"
        if self._given_offsets():
            arrays["operating_point_given_y"] = np.asarray(self.operating_point[0], float)
            arrays["operating_point_given_u"] = np.asarray(self.operating_point[1], float)
            params["operating_point"] = "given"
        if self.valid_bins is not None:
            arrays["valid_bins"] = np.asarray(self.valid_mask())
            params["valid_bins"] = "array"
        reg = getattr(self, "regularization_", None)
        fitted = {"regularization": None if reg is None else reg.to_dict()}
        offsets = getattr(self, "offsets_", None)
        if offsets is not None:
            arrays["operating_point_y"], arrays["operating_point_u"] = offsets
        shape = getattr(self, "shape_prior_", None)
        if shape is not None:
            arrays["shape_prior"] = np.asarray(shape, float)
        return {"params": params, "fitted": fitted}, arrays

    @classmethod
    def from_dict(cls, d: dict, arrays) -> WindowIdentifier:
        """The inverse of :meth:`to_dict` (``arrays`` a mapping such as an open NPZ file)."""
        try:
            params = dict(d["params"])
            if isinstance(params.get("init_spatial"), dict):
                params["init_spatial"] = SpatialParams(**params["init_spatial"])
            if isinstance(params.get("priors"), dict):
                params["priors"] = Regularization.from_dict(params["priors"]["regularization"])
            if params.get("operating_point") == "given":
                params["operating_point"] = (np.asarray(arrays["operating_point_given_y"]),
                                             np.asarray(arrays["operating_point_given_u"]))
            if params.get("valid_bins") == "array":
                params["valid_bins"] = np.asarray(arrays["valid_bins"])
            if params.get("shape_prior") == "given":
                params["shape_prior"] = np.asarray(arrays["shape_prior_given"])
            ident = cls(**params)
            reg = d["fitted"]["regularization"]
            ident.regularization_ = None if reg is None else Regularization.from_dict(reg)
            ident.offsets_ = None
            files = getattr(arrays, "files", arrays)
            ident.shape_prior_ = None
            if "shape_prior" in files:
                ident.shape_prior_ = as_float_vector(arrays["shape_prior"], "shape_prior")
            if "operating_point_y" in files:
                ident.offsets_ = (as_float_vector(arrays["operating_point_y"], "operating_point_y", allow_nan=True),
                                  as_float_vector(arrays["operating_point_u"], "operating_point_u"))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(f"not a saved WindowIdentifier: {type(exc).__name__}: {exc}") from None
        return ident
