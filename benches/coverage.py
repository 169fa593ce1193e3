"""Coverage of the identification's 95 % intervals over seeds (the acceptance of the uncertainty issue).

    python benches/coverage.py [--seeds 40] [--start 0] [--level 0.95] [--rho 0.3] [--only open]

Example 1 in open loop (white inputs of std 0.3, 400 scans) and in closed loop under the Table 2 MPC (600
samples, the last 400 identified), with the defaults and with ``pole_jackknife`` forced: for each seed, whether
the interval of ``f``, of each of the first 10 knots and of the spatial gain and width covers the truth, and the
median errors. Prints one table per setting.
"""

from __future__ import annotations

import argparse

import cdmpm
import numpy as np
from cdmpm import CDProcess, identify


def study(closed: bool, seeds, level: float, rho: float = 0.0, **options) -> dict:
    base = CDProcess.paper_example()
    proc = CDProcess(base.n_bins, base.centres, base.bin_width, base.spatial, base.pole, delay=base.delay,
                     ts=base.ts, p=base.p, noise=base.noise.replace(rho=rho))
    z_rows = {"f": [], "gain": [], "width": [], **{f"c{k}": [] for k in range(10)}}
    errs = {"knots": [], "f": [], "gain": [], "width": []}
    for seed in seeds:
        if closed:
            sim = cdmpm.simulate(proc, 400, warmup=200, seed=seed)
        else:
            sim = cdmpm.simulate(proc, 400, controller=None, input_std=0.3, seed=seed)
        res = identify(sim.y, sim.u, centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, **options)
        lo, hi = res.f_ci(level)
        z_rows["f"].append(lo <= proc.pole <= hi)
        slo, shi = res.spatial_ci(level)
        z_rows["gain"].append(slo.gain <= proc.spatial.gain <= shi.gain)
        z_rows["width"].append(slo.width <= proc.spatial.width <= shi.width)
        from scipy import stats

        z = stats.norm.ppf(0.5 + level / 2)
        for k in range(10):
            z_rows[f"c{k}"].append(abs(res.c[k] - proc.knots[k]) <= z * res.c_se[k])
        errs["knots"].append(np.linalg.norm(res.c - proc.knots) / np.linalg.norm(proc.knots))
        errs["f"].append(abs(res.f - proc.pole))
        errs["gain"].append(abs(res.spatial.gain / proc.spatial.gain - 1))
        errs["width"].append(abs(res.spatial.width / proc.spatial.width - 1))
    return {"coverage": {k: float(np.mean(v)) for k, v in z_rows.items()},
            "median_error": {k: float(np.median(v)) for k, v in errs.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40, help="number of seeds")
    ap.add_argument("--start", type=int, default=0, help="first seed (40: seeds no choice was made on)")
    ap.add_argument("--level", type=float, default=0.95)
    ap.add_argument("--rho", type=float, default=0.0, help="spatial correlation of the noise (Example 1: 0)")
    ap.add_argument("--only", choices=("open", "closed", "defaults", "all"), default="all",
                    help="settings: open or closed loop with the defaults, both, or also the forced jackknife ones")
    args = ap.parse_args(argv)
    settings = [(False, {}), (True, {}), (False, {"pole_jackknife": True}), (True, {"pole_jackknife": False})]
    settings = {"open": settings[:1], "closed": settings[1:2], "defaults": settings[:2], "all": settings}[args.only]
    for closed, options in settings:
        out = study(closed, range(args.start, args.start + args.seeds), args.level, rho=args.rho, **options)
        print(f"{'closed loop (Table 2 MPC)' if closed else 'open loop (input std 0.3)'}, seeds {args.start}-"
              f"{args.start + args.seeds - 1}, "
              f"{args.level:.0%} intervals, rho {args.rho}" + "".join(f", {k}={v}" for k, v in options.items()))
        print("  coverage: " + ", ".join(f"{k} {v:.2f}" for k, v in out["coverage"].items()))
        print("  median error: " + ", ".join(f"{k} {v:.4f}" for k, v in out["median_error"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
