"""Figures like the paper's (Figs. 3-5), drawn with matplotlib's Agg backend into PNG files.

- :func:`plot_identification`: impulse responses of the true and estimated noise, temporal and spatial models.
- :func:`plot_colormaps`: colormaps of ``y`` and ``u`` over time with the scheduled events marked.
- :func:`plot_detection`: parameter estimates per window against the truth, and the three decision values and
  scores next to the variance-based baseline index.
- :func:`plot_resid`, :func:`plot_compare`: residual correlations with their bands, and the fit per bin.
"""

from __future__ import annotations

import pathlib

import numpy as np
from scipy import signal

from ._validate import refuse_overwrite

__all__ = ["plot_compare", "plot_identification", "plot_colormaps", "plot_detection", "plot_resid"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, overwrite: bool) -> pathlib.Path:
    path = pathlib.Path(path)
    refuse_overwrite(path, overwrite)
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def plot_identification(res, process, path, *, n_noise: int = 30, n_temporal: int = 50, level: float = 0.95,
                        overwrite: bool = False) -> pathlib.Path:
    """Fig. 3: estimated noise IR (``1/A``), temporal IR and spatial knots, the last two with their ``level``
    bands (:func:`cdmpm.uncertainty.temporal_band`, :func:`~cdmpm.uncertainty.knot_band`), against the truth
    when ``process`` (a :class:`cdmpm.CDProcess`) is given."""
    from .uncertainty import knot_band, temporal_band

    plt = _pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    k = np.arange(1, n_noise + 1)
    if process is not None:
        imp = np.zeros(n_noise + 1)
        imp[0] = 1.0
        ax[0].plot(k, signal.lfilter(process.noise.num, process.noise.den, imp)[1:], "r-.", label="true H")
    ax[0].plot(k, res.noise_impulse_response(n_noise), "b-", label="estimated 1/A")
    ax[0].set(title="noise model", xlabel="lag [samples]")
    lags = np.arange(n_temporal)
    if process is not None:
        g_true = np.zeros(n_temporal)
        d = process.delay
        g_true[d:] = (1 - process.pole) * process.pole ** np.arange(n_temporal - d)
        ax[1].plot(lags, g_true, "r-.", label="true")
    lo, hi = temporal_band(res, n_temporal, level)
    ax[1].fill_between(lags, lo, hi, color="b", alpha=0.2, lw=0, label=f"{level:.0%} band")
    ax[1].plot(lags, res.temporal_impulse_response(n_temporal, parametric=True), "b-", label="estimated h/(1-fq^-1)")
    ax[1].plot(lags, res.temporal_impulse_response(n_temporal, parametric=False), "g:", label="estimated B/A")
    ax[1].set(title="temporal model (unit gain)", xlabel="lag [samples]")
    p = res.c.size
    if process is not None:
        ax[2].plot(np.arange(p), process.knots[:p], "r-.", label="true")
    lo, hi = knot_band(res, level)
    ax[2].fill_between(np.arange(p), lo, hi, color="b", alpha=0.2, lw=0, label=f"{level:.0%} band")
    ax[2].plot(np.arange(p), res.c, "b-", label="estimated c")
    ax[2].set(title="spatial model", xlabel="distance from centre [bins]")
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, overwrite)


def plot_colormaps(y, u, path, *, events=(), overwrite: bool = False) -> pathlib.Path:
    """Fig. 4: colormaps of ``y`` (n_scans, n_bins) and ``u`` (n_scans, n_actuators); ``events`` is a sequence of
    ``(sample, label)`` marked with vertical lines."""
    plt = _pyplot()
    fig, ax = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
    for a, data, name, unit in ((ax[0], y, "output y", "bin"), (ax[1], u, "input u", "actuator")):
        lim = float(np.nanpercentile(np.abs(data), 99.5)) or 1.0
        im = a.imshow(np.asarray(data).T, aspect="auto", origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim,
                      interpolation="nearest", extent=(0, data.shape[0], 0, data.shape[1]))
        fig.colorbar(im, ax=a, pad=0.01)
        a.set_title(name, loc="left")  # left, so the event labels above the plot stay readable
        a.set_ylabel(unit)
        for t, label in events:
            a.axvline(t, color="k", lw=1.2, ls="--")
            a.text(t, data.shape[1] * 1.01, label, fontsize=8, ha="left", va="bottom")
    ax[1].set_xlabel("sample")
    fig.tight_layout()
    return _save(fig, path, overwrite)


def _half_span(truth) -> float:
    return float(truth.get("half_span", 1.0)) if truth is not None else 1.0


def plot_detection(report, path, *, truth=None, training=None, events=(), overwrite: bool = False) -> pathlib.Path:
    """Fig. 5: per-window estimates (left; ``truth`` maps a name to an array over samples) and the scores
    ``p``, ``s`` of each part next to the baseline index (right). A fourth part (the alignment part) adds a row:
    the mapping estimates (left; ``truth["delta0"]``, and ``truth["half_span"]`` to draw ``delta1`` as the shift
    at the edges) and that part's ``p`` and ``s`` (right); its verdicts join the verdict row."""
    plt = _pyplot()
    shown = ("noise", "temporal", "spatial")
    extra = [q for q in report.parts if q not in shown]
    rows = 5 + len(extra)
    fig, ax = plt.subplots(rows, 2, figsize=(13, 11 + 2.2 * len(extra)), sharex=True)
    reports = [r for r in (training, report) if r is not None]
    end = np.concatenate([r.end for r in reports])
    params = (("gain", "gain"), ("width", "width [mm]"), ("divergence", "divergence"),
              ("attenuation", "attenuation"), ("f", "pole f"))
    for i, (name, label) in enumerate(params):
        a = ax[i, 0]
        a.plot(end, np.concatenate([getattr(r, name) for r in reports]), "b-", lw=1, label="estimate per window")
        if truth is not None and name in truth:
            t = np.asarray(truth[name])
            a.plot(np.arange(t.size), t, "r-.", label="true")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[0, 0].legend(fontsize=8)

    def scores(a, part: str, legend: bool) -> None:
        a.plot(end, np.concatenate([r.p[part] for r in reports]), "b.-", lw=0.8, label="p (decision, > 0 normal)")
        a.axhline(0, color="k", lw=0.6)
        a2 = a.twinx()
        a2.step(end, np.concatenate([r.s[part] for r in reports]), "m-", where="post", lw=1,
                label="s (fraction outside)")
        a2.set_ylim(-0.05, 1.05)
        a.set_ylabel(f"{part}")
        a.grid(alpha=0.3)
        if legend:
            a.legend(loc="upper left", fontsize=8)
            a2.legend(loc="lower left", fontsize=8)

    for i, part in enumerate(shown):
        scores(ax[i, 1], part, i == 0)
    a = ax[3, 1]
    a.plot(end, np.concatenate([r.baseline_index for r in reports]), "k.-", lw=0.8)
    a.set(ylabel="baseline index", ylim=(0, 1.05))
    a.grid(alpha=0.3)
    a = ax[4, 1]
    verdicts = np.concatenate([r.verdict for r in reports])
    codes: tuple[str, ...] = ("normal", "noise", "spatial", "temporal", "spatial+temporal", "not identifiable")
    codes += tuple(sorted(set(verdicts.tolist()) - set(codes)))  # a registered part's verdicts
    a.plot(end, [codes.index(v) for v in verdicts], "k.", ms=4)
    a.set_yticks(range(len(codes)), codes, fontsize=7)
    for k, part in enumerate(extra, start=5):
        scores(ax[k, 1], part, False)
        a = ax[k, 0]
        if part == "alignment":
            half_span = float(truth.get("half_span", 1.0)) if truth is not None else 1.0
            a.plot(end, np.concatenate([r.delta0 for r in reports]), "b-", lw=1, label="delta0 [bins]")
            a.plot(end, np.concatenate([r.delta1 for r in reports]) * half_span, "c-", lw=1,
                   label="delta1 x half span [bins]" if truth is not None and "half_span" in truth else "delta1")
            for name, style in (("delta0", "r-."), ("edge_shift", "m:")):
                if truth is not None and name in truth:
                    t = np.asarray(truth[name])
                    a.plot(np.arange(t.size), t, style, label=f"true {name}")
            a.legend(fontsize=7)
            a.set_ylabel("mapping error")
        a.grid(alpha=0.3)
    ax[-1, 0].set_xlabel("window end [sample]")
    ax[-1, 1].set_xlabel("window end [sample]")
    for a in ax.ravel():
        if training is not None and len(training):
            a.axvspan(0, training.end[-1], color="g", alpha=0.06)
        for t, _ in events:
            a.axvline(t, color="r", lw=0.8, ls="--")
    fig.tight_layout()
    return _save(fig, path, overwrite)


def plot_resid(r, path, *, overwrite: bool = False) -> pathlib.Path:
    """The residual analysis of :func:`cdmpm.resid`: autocorrelation, correlation across bins and the
    cross-correlation with the mapped input, with their bands."""
    plt = _pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].bar(r.lags, r.autocorrelation, color="b", width=0.6)
    ax[0].set(title=f"residual autocorrelation ({'white' if r.white else 'not white'})", xlabel="lag [scans]")
    ax[1].bar(r.lags, r.spatial_autocorrelation, color="g", width=0.6)
    ax[1].set(title="residual correlation across bins", xlabel="distance [bins]")
    ax[2].bar(r.cross_lags, r.cross_correlation, color="b", width=0.6)
    ax[2].axvspan(r.cross_lags[0] - 0.5, -0.5, color="orange", alpha=0.12, label="negative lags: feedback")
    ax[2].set(title=f"residuals x input ({'independent' if r.independent else 'not independent'})",
              xlabel="lag k of G u(t - k) [scans]")
    for a, b in ((ax[0], r.bound), (ax[2], r.cross_bound)):
        a.axhline(b, color="r", ls="--", lw=0.8, label=f"{r.level:.0%} band")
        a.axhline(-b, color="r", ls="--", lw=0.8)
        a.legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, overwrite)


def plot_compare(results, path, *, overwrite: bool = False) -> pathlib.Path:
    """Fit percent per bin of :func:`cdmpm.compare` results (one line per horizon)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for cmp in results:
        name = "simulation" if cmp.horizon is None else f"{cmp.horizon}-step prediction"
        ax.plot(np.arange(cmp.fit.size), cmp.fit, lw=1, label=f"{name}: {cmp.fit_pooled:.1f} % pooled")
    ax.set(title="fit (NRMSE) per bin", xlabel="bin", ylabel="fit [%]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, overwrite)
