"""Do the windows' own standard errors match the spread of the estimates over normal windows? (issue 8)

    python benches/se_spread.py [--cache .cache/grid_v10] [--n-seeds 20]

For the no-change runs of the condition grid's cache (identified by ``cdmpm study --grid``), per condition, medians
over seeds:

- the standard deviation of ``f`` over a run's identifiable training windows against their median ``f_se``;
- the coefficient of variation of the fitted spatial gain (step 7) against its median relative standard error;
- the spatial summary the monitor tests, ``[log g_near, log g_far]`` at the monitor's radius: its spread over all
  the run's windows once the temporal summary ``[logit f, first-lag share]`` is regressed out (what the spatial
  part's conditioning leaves), against the windows' median ``spatial_summary_se`` (records of estimate format 4
  or later; NaN before).

A ratio near 1 means the standard errors are the spread; the pooled scale (``PartDetector(scale="auto")``) rests
on that.
"""

from __future__ import annotations

import argparse

import numpy as np
from cdmpm import grid, scenarios
from cdmpm.features import spatial_summary, spatial_summary_se, temporal_summary


def summary_ratio(record: dict, radius: float) -> np.ndarray:
    """Spread of the spatial summary given the temporal one over a run's windows, over the median standard error."""
    est = [r["estimate"] for r in record["train_rows"] + record["score_rows"] if r["estimate"].identifiable]
    X = np.array([spatial_summary(e, radius) for e in est])
    T = np.array([temporal_summary(e) for e in est])
    SE = np.array([spatial_summary_se(e, radius) for e in est])
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(T), axis=1)
    X, T, SE = X[ok], T[ok], SE[ok]
    D = np.column_stack([np.ones(len(T)), T])
    resid = X - D @ np.linalg.lstsq(D, X, rcond=None)[0]
    return resid.std(axis=0, ddof=D.shape[1]) / np.nanmedian(SE, axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=".cache/grid_v10")
    ap.add_argument("--n-seeds", type=int, default=20)
    args = ap.parse_args()
    print("| condition | sd of f / median f_se | cv of the spatial gain | median relative SE of the gain | ratio "
          "| spatial summary given the temporal / median SE (near, far) | lowest, highest seed |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for cond in scenarios.condition_grid():
        f_ratio, g_cv, g_se, s_ratio = [], [], [], []
        for seed in range(args.n_seeds):
            path = grid.cache_path(args.cache, cond, "no_change", seed)
            if not path.exists():
                continue
            record = grid.load_record(path)
            est = [r["estimate"] for r in record["train_rows"] if r["estimate"].identifiable]
            f = np.array([e.f for e in est])
            g = np.array([e.spatial[0] for e in est])
            f_ratio.append(np.std(f, ddof=1) / np.median([e.f_se for e in est]))
            g_cv.append(np.std(g, ddof=1) / abs(np.mean(g)))
            g_se.append(np.median([e.spatial_se[0] / abs(e.spatial[0]) for e in est]))
            mon, _ = grid.replay(cond, "no_change", record)  # the monitor's radius, from its training windows
            s_ratio.append(summary_ratio(record, mon.local_radius_))
        if f_ratio:
            s = np.array(s_ratio)
            med = np.median(s, axis=0)
            print(f"| {cond} | {np.median(f_ratio):.2f} | {np.median(g_cv):.3f} | {np.median(g_se):.3f} | "
                  f"{np.median(g_cv) / np.median(g_se):.1f} | {med[0]:.2f}, {med[1]:.2f} | "
                  f"{np.min(s[:, 0]):.2f}-{np.max(s[:, 0]):.2f}, {np.min(s[:, 1]):.2f}-{np.max(s[:, 1]):.2f} |")


if __name__ == "__main__":
    main()
