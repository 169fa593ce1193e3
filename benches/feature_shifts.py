"""How far each temporal feature moves under each change of the condition grid, in training standard deviations.

    python benches/feature_shifts.py [--cache .cache/grid] [--n-seeds 20] [--identify-option recentre=False]

For every condition, case and seed of the cached grid (``cdmpm study --grid``): the mean of the feature over the
windows that start after the change has settled, minus its mean over the training windows, divided by its
standard deviation over the training windows. Prints the median over seeds, the median over conditions per process
change, and for the noise-only change the condition where the feature moves most (docs/monitoring.md). Then the
first-lag share's own spread against its standard error in the training windows, per condition.
"""

from __future__ import annotations

import numpy as np
from cdmpm import grid, scenarios
from cdmpm.features import temporal_lag_ratio, temporal_summary
from grid_tables import cache_arguments  # benches/, the script's own folder

CASES = ("gain_x1.5", "width_x1.5", "delay_plus_1", "time_constant_x2", "noise_change")
FEATURES = {
    "logit f": lambda e: temporal_summary(e)[0],
    "first-lag share": lambda e: temporal_summary(e)[1],
    "lag ratio ir_d / ir_(d+1)": lambda e: temporal_lag_ratio(e)[1],
}


def _settled_and_training(rec, settle: int, window: int) -> tuple:
    train = [r["estimate"] for r in rec["train_rows"] if r["estimate"].identifiable]
    post = [r["estimate"] for r, end in zip(rec["score_rows"], rec["score_end"])
            if r["estimate"].identifiable and end - window >= settle]
    return train, post


def main(argv=None) -> int:
    args, ident = cache_arguments(__doc__.splitlines()[0], argv)
    conditions = list(scenarios.condition_grid())
    window = 400
    settle = scenarios.MATRIX_CHANGE + 300
    shifts: dict = {}
    spread: dict = {}
    for cond in conditions:
        for case in CASES:
            z: dict = {k: [] for k in FEATURES}
            for seed in range(args.n_seeds):
                path = grid.cache_path(args.cache, cond, case, seed)
                if not path.exists():
                    continue
                train, post = _settled_and_training(grid.load_record(path, identify_options=ident or None),
                                                    settle, window)
                for name, fn in FEATURES.items():
                    a, b = np.array([fn(e) for e in train]), np.array([fn(e) for e in post])
                    z[name].append((np.nanmean(b) - np.nanmean(a)) / np.nanstd(a, ddof=1))
                if case == "noise_change":  # training windows are those of every case: count them once
                    share = np.array([e.first_lag_share for e in train])
                    se = np.array([e.first_lag_share_se for e in train])
                    spread.setdefault(cond, []).append((np.nanmean(share), np.nanstd(share, ddof=1),
                                                        np.nanmedian(se)))
            shifts[cond, case] = {k: float(np.median(v)) if v else float("nan") for k, v in z.items()}
    print("| feature | " + " | ".join(CASES[:-1]) + " | noise change (worst condition) |")
    print("| --- |" + " --- |" * len(CASES))
    for name in FEATURES:
        cells = [f"{np.nanmedian([shifts[c, case][name] for c in conditions]):.1f}" for case in CASES[:-1]]
        noise = {c: shifts[c, "noise_change"][name] for c in conditions}
        worst = max(noise, key=lambda c: abs(noise[c]) if np.isfinite(noise[c]) else -1.0)
        print(f"| {name} | " + " | ".join(cells) + f" | {noise[worst]:.1f} ({worst}) |")
    print()
    print("| condition | first-lag share, training mean (range over seeds) | sd over windows | median SE |")
    print("| --- | --- | --- | --- |")
    for cond, rows in spread.items():
        m, sd, se = (np.array(x) for x in zip(*rows))
        print(f"| {cond} | {np.median(m):.3f} ({m.min():.2f}-{m.max():.2f}) | {np.median(sd):.3f} | "
              f"{np.median(se):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
