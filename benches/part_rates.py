"""How often a part's normal windows exceed its threshold and alarm, against the targets (issue 8)

    python benches/part_rates.py [--cache .cache/grid_v10] [--part spatial] [--n-seeds 20] [--training-scale]

Replays the no-change runs of the condition grid's cache (``cdmpm study --grid``) with the monitor's defaults, or
with the part at the training scale (``--training-scale``: 0.9's spatial part), and prints per condition the mean
over seeds of the share of windows after training with ``p < 0`` (the per-window target is 2.6 % for alarms at
1 %), the highest seed's, the share of windows with an alarm, and the median and range of the part's
``Calibration.error_ratio`` (NaN where it does not pool).
"""

from __future__ import annotations

import argparse

import numpy as np
from cdmpm import PartDetector, grid, scenarios


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=".cache/grid_v10")
    ap.add_argument("--part", default="spatial")
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--training-scale", action="store_true")
    args = ap.parse_args()
    options = {"detector": {args.part: PartDetector(scale="training")}} if args.training_scale else None
    print("| condition | beyond the threshold, mean (highest seed) | alarms, mean (highest seed) "
          "| error_ratio, median (range) |")
    print("| --- | --- | --- | --- |")
    for cond in scenarios.condition_grid():
        beyond, alarms, ratios = [], [], []
        for seed in range(args.n_seeds):
            path = grid.cache_path(args.cache, cond, "no_change", seed)
            if not path.exists():
                continue
            mon, rep = grid.replay(cond, "no_change", grid.load_record(path), options=options)
            p = getattr(rep, f"p_{args.part}")
            beyond.append(float(np.mean(p[np.isfinite(p)] < 0)))
            alarms.append(float(np.mean(getattr(rep, f"alarm_{args.part}"))))
            ratios.append(mon.calibration_[args.part].error_ratio)
        if beyond:
            r = np.array(ratios)
            ratio = (f"{np.median(r):.2f} ({np.min(r):.2f}-{np.max(r):.2f})" if np.isfinite(r).all() else "NaN")
            print(f"| {cond} | {100 * np.mean(beyond):.1f} % ({100 * np.max(beyond):.0f} %) | "
                  f"{100 * np.mean(alarms):.2f} % ({100 * np.max(alarms):.0f} %) | {ratio} |")


if __name__ == "__main__":
    main()
