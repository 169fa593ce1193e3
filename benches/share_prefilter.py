"""The first-lag share through the ARX fit's noise filter against the refitted one, on the grid's closed loop.

    python benches/share_prefilter.py [--conditions reference rho=0.6] [--n-seeds 4] [--first-seed 0]
    python benches/share_prefilter.py --open-loop [--n-seeds 40]

For each condition and seed of :func:`cdmpm.scenarios.condition_grid`, the runs ``noise_change`` and
``delay_plus_1`` are simulated once, the monitor's identifier is fitted on the training period, and the share is
read in 8 non-overlapping windows of the training period (ending at 800, 1200, ..., 4000) and in the 6 that start
after the change has settled (ending at 5800, ..., 8000), once per ``share_prefilter``. Prints per condition the
median over seeds of the share's spread over the 8 normal windows and of their standard error, and of each
change's shift (the mean after less the mean before, in that spread), with the mean share after a delay + 1.
With ``--open-loop``: Example 1 in open loop, one 400-scan window per seed, the share's median, spread, median
standard error and the coverage of its 95 % interval at the truth (1), and its range over 10 seeds of a process
whose delay is one scan longer. (docs/monitoring.md, "The first-lag share through a refitted filter".)
"""

from __future__ import annotations

import argparse
import copy
import dataclasses

import cdmpm
import numpy as np
from cdmpm import grid, scenarios

PREFILTERS = ("arx", "refit")
BEFORE, AFTER = range(800, 4001, 400), range(5800, 8001, 400)


def shares(scen, seed: int) -> dict:
    """``{prefilter: (shares before, standard errors before, shares after)}`` of one run."""
    sim = scen.run(seed)
    mon = grid._monitor(scen)
    setup = mon._setup()
    a, b = scen.training
    out = {}
    for name in PREFILTERS:
        ident = copy.deepcopy(setup.identifier).set_params(share_prefilter=name)
        ident.fit(sim.y[a:b], sim.u[a:b], setup.nominal, window=setup.window, step=setup.step)
        rows = {}
        for tag, ends in (("before", BEFORE), ("after", AFTER)):
            res = [ident.identify(sim.y[e - setup.window:e], sim.u[e - setup.window:e], setup.nominal) for e in ends]
            rows[tag] = [(r.first_lag_share, r.first_lag_share_se) for r in res if r is not None]
        before, after = np.array(rows["before"]), np.array(rows["after"])
        out[name] = (before[:, 0], before[:, 1], after[:, 0])
    return out


def open_loop(n_seeds: int) -> None:
    """The share of each filter in open loop: Example 1, 400 scans, no controller."""
    proc = cdmpm.CDProcess.paper_example()
    late = dataclasses.replace(proc, delay=proc.delay + 1)
    kw = dict(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay)
    right: dict = {name: [] for name in PREFILTERS}
    later: dict = {name: [] for name in PREFILTERS}
    for plant, seeds, out in ((proc, range(n_seeds), right), (late, range(10), later)):
        for seed in seeds:
            data = cdmpm.simulate(plant, 400, controller=None, warmup=200, seed=seed)
            for name in PREFILTERS:
                res = cdmpm.identify(data.y, data.u, share_prefilter=name, **kw)
                out[name].append((res.first_lag_share, res.first_lag_share_se))
    print("| prefilter | share, median | spread / median SE | 95 % interval covers 1 | delay + 1: share range |")
    print("| --- | --- | --- | --- | --- |")
    for name in PREFILTERS:
        v, late_share = np.array(right[name]), np.array(later[name])[:, 0]
        cover = np.mean(np.abs(v[:, 0] - 1.0) < 1.96 * v[:, 1])
        print(f"| {name} | {np.median(v[:, 0]):.3f} | {np.std(v[:, 0], ddof=1):.4f} / {np.median(v[:, 1]):.4f} | "
              f"{cover:.3f} ({len(v)} seeds) | {late_share.min():.2f} - {late_share.max():.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", nargs="+", default=["reference", "rho=0.6"])
    ap.add_argument("--n-seeds", type=int, default=4)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--open-loop", action="store_true", help="Example 1 in open loop instead of the grid")
    args = ap.parse_args(argv)
    if args.open_loop:
        open_loop(args.n_seeds)
        return 0
    seeds = range(args.first_seed, args.first_seed + args.n_seeds)
    print("| condition | prefilter | spread / median SE, normal windows | noise change (spreads) | delay + 1 "
          "(spreads; share after) |")
    print("| --- | --- | --- | --- | --- |")
    for cond in args.conditions:
        cases = scenarios.condition_grid()[cond]
        runs = {case: [shares(cases[case], s) for s in seeds] for case in ("noise_change", "delay_plus_1")}
        for name in PREFILTERS:
            cells = []
            for case in ("noise_change", "delay_plus_1"):
                sd = np.array([np.std(r[name][0], ddof=1) for r in runs[case]])
                se = np.array([np.median(r[name][1]) for r in runs[case]])
                shift = np.array([(np.mean(r[name][2]) - np.mean(r[name][0])) for r in runs[case]]) / sd
                after = np.median([np.mean(r[name][2]) for r in runs[case]])
                cells.append((np.median(sd), np.median(se), np.median(shift), after))
            (sd, se, noise, _), (_, _, delay, after) = cells
            print(f"| {cond} | {name} | {sd:.3f} / {se:.3f} | {noise:+.2f} | {delay:+.1f} ({after:.2f}) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
