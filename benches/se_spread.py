"""Do the windows' own standard errors match the spread of the estimates over training windows? (issue 8)

    python benches/se_spread.py [--cache .cache/grid_v03] [--n-seeds 20]

For the no-change runs of the condition grid's cache (identified by ``cdmpm study --grid``), per condition: the
standard deviation of ``f`` over a run's identifiable training windows against their median ``f_se``, and the
coefficient of variation of the fitted spatial gain against its median relative standard error; medians over
seeds. A ratio near 1 means a statistic scaled by each window's own standard error would be calibrated without
estimating a spread from the few independent training windows.
"""

from __future__ import annotations

import argparse

import numpy as np
from cdmpm import grid, scenarios


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=".cache/grid_v03")
    ap.add_argument("--n-seeds", type=int, default=20)
    args = ap.parse_args()
    print("| condition | sd of f / median f_se | cv of the spatial gain | median relative SE of the gain | ratio |")
    print("| --- | --- | --- | --- | --- |")
    for cond in scenarios.condition_grid():
        f_ratio, g_cv, g_se = [], [], []
        for seed in range(args.n_seeds):
            path = grid.cache_path(args.cache, cond, "no_change", seed)
            if not path.exists():
                continue
            est = [r["estimate"] for r in grid.load_record(path)["train_rows"] if r["estimate"].identifiable]
            f = np.array([e.f for e in est])
            g = np.array([e.spatial[0] for e in est])
            f_ratio.append(np.std(f, ddof=1) / np.median([e.f_se for e in est]))
            g_cv.append(np.std(g, ddof=1) / abs(np.mean(g)))
            g_se.append(np.median([e.spatial_se[0] / abs(e.spatial[0]) for e in est]))
        if f_ratio:
            print(f"| {cond} | {np.median(f_ratio):.2f} | {np.median(g_cv):.3f} | {np.median(g_se):.3f} | "
                  f"{np.median(g_cv) / np.median(g_se):.1f} |")


if __name__ == "__main__":
    main()
