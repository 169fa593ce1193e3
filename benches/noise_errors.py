"""The noise part's threshold scale pooled with its windows' own standard errors, against the default.

The windows keep the delta-method standard errors of the noise features (``WindowEstimate.noise_se``), but
``NoiseFeatures`` does not give them to its detector: pooled into the threshold's scale, as the temporal part's
are (``PartDetector(scale="auto")``), they raised the noise part's false alarms (docs/monitoring.md, "0.9"). This
replays cached grid runs both ways and prints the grid summary and, per condition, the no-change runs' false noise
alarms with the worst seeds. It only scores what the cache holds (identify it with ``cdmpm study --grid``, the
records of estimate format 3 or later):

    python benches/noise_errors.py --cache .cache/grid_v9 --n-seeds 20
"""

from __future__ import annotations

import argparse

import numpy as np
from cdmpm import grid
from cdmpm.features import NoiseFeatures

CONDITIONS = ("reference", "rho=0", "rho=0.6", "noise=example_1", "noise=lowpass", "mpc=detuned", "training=2000")
CASES = ("no_change", "noise_change", "noise_and_width")


class NoiseFeaturesWithErrors(NoiseFeatures):
    """``NoiseFeatures`` that gives each window's standard errors of its coefficients, so the default
    detector pools them."""

    def standard_errors(self, est, nominal) -> np.ndarray:
        n = int(self.n_lags)
        se = np.asarray(est.noise_se, dtype=float)[:n]
        return np.concatenate([se, np.full(n - se.size, np.nan)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=".cache/grid_v9")
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS))
    args = ap.parse_args()
    pooled = {"features": {"noise": NoiseFeaturesWithErrors()}}  # the other parts keep their default maps
    for name, options in (("default (the noise part's training scale)", None),
                          ("the noise part's scale pooled with its standard errors", pooled)):
        res = grid.run_grid(args.conditions, CASES, range(args.n_seeds), cache_dir=args.cache, identify=False,
                            options=options)
        print(f"== {name}: {len(res)} runs")
        print(grid.format_summary(grid.summarise(res)))
        print("false noise alarms of the no-change runs, mean (worst seeds: rate, seed):")
        for cond in args.conditions:
            rates = sorted(((r["parts"]["noise"]["alarm_pre"], r["seed"]) for r in res
                            if r["condition"] == cond and r["scenario"] == "no_change"), reverse=True)
            if rates:
                worst = ", ".join(f"{a:.3f} ({s})" for a, s in rates[:3])
                print(f"  {cond:16s} {np.mean([a for a, _ in rates]):.4f}   {worst}")
        print()


if __name__ == "__main__":
    main()
