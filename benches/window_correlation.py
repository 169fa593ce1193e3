"""How the monitor's windows correlate: each part's features over the no-change runs of a grid cache, by lag.

The calibration and the vote take windows to correlate only through the scans they share, ``1 - lag * step /
window`` (``cdmpm.detectors.window_correlation``: 0.75, 0.50, 0.25 and then 0 at the defaults). This prints the
measured lag correlation of the features (standardised per run over all its windows, training and scored, the
covariates left out; mean over a part's features and the seeds), so a slow component the model leaves out
(the closed loop's estimates wandering) would show as correlation beyond lag 3.

    python benches/window_correlation.py --conditions reference training=2000 --n-seeds 20 --cache .cache/grid_v05
"""

from __future__ import annotations

import argparse

import numpy as np
from cdmpm import grid
from cdmpm.detectors import window_correlation

PARTS = ("temporal", "spatial", "noise")


def part_features(cond: str, seed: int, cache: str) -> dict:
    """Each part's tested features over all windows of a cached no-change run, in time order."""
    mon, rep = grid.replay(cond, "no_change", grid.load_record(grid.cache_path(cache, cond, "no_change", seed)))
    setup = mon._setup()
    out = {}
    for part in PARTS:
        X = np.vstack([mon.training_report_.features[part], rep.features[part]])
        k = setup.features[part].n_covariates(setup.nominal)
        X = X[:, :-k] if k else X
        out[part] = X[np.all(np.isfinite(X), axis=1)]
    return out


def lag_correlation(X: np.ndarray, max_lag: int) -> np.ndarray:
    """Mean over columns of the lag-``l`` correlation, ``l = 1 .. max_lag``."""
    Z = (X - X.mean(axis=0)) / X.std(axis=0)
    n = Z.shape[0]
    return np.array([np.mean(np.sum(Z[lag:] * Z[:n - lag], axis=0) / n) for lag in range(1, max_lag + 1)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", nargs="+", default=["reference"])
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--cache", default=".cache/grid_v05")
    ap.add_argument("--max-lag", type=int, default=8)
    args = ap.parse_args()
    model = window_correlation(np.arange(1, args.max_lag + 1), 0.25)
    print(f"{'condition':16s} {'part':9s} lags 1..{args.max_lag}")
    print(f"{'overlap model':26s}", " ".join(f"{v:+.2f}" for v in model))
    for cond in args.conditions:
        acc: dict = {part: [] for part in PARTS}
        for seed in range(args.n_seeds):
            for part, X in part_features(cond, seed, args.cache).items():
                acc[part].append(lag_correlation(X, args.max_lag))
        for part, r in acc.items():
            print(f"{cond:16s} {part:9s}", " ".join(f"{v:+.2f}" for v in np.mean(r, axis=0)))


if __name__ == "__main__":
    main()
