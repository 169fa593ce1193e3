"""The default monitor trained on 8000 scans instead of the grid's 4000: gain x1.5 and no change.

    python benches/training_length.py --n-seeds 20 --jobs 2

The grid's reference condition (Example 2's plant, rho = 0.3, Table 2 MPC) run for 12,000 scans, the monitor's
defaults trained on the first 8000, a gain x1.5 from 9000 ramped over 300 scans (and the same seeds without it).
Prints, over the windows that start after the change has settled, the spatial part's alarm rate, the process
alarms (spatial or temporal) and the noise alarms: mean over seeds, lowest and highest seed (docs/monitoring.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp

import numpy as np
from cdmpm import MismatchMonitor, PlantChange, scenarios

TRAIN, START, RAMP, N_SCANS = 8000, 9000, 300, 12000
CASES = {"no_change": (), "gain_x1.5": (PlantChange("gain", START, factor=1.5, ramp=RAMP),)}


def one(job: tuple) -> tuple:
    case, seed = job
    base = scenarios.condition_grid()["reference"]["no_change"]
    scen = dataclasses.replace(base, n_samples=N_SCANS, changes=CASES[case], training=(0, TRAIN))
    sim = scen.run(seed)
    proc = scen.process
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, n_jobs=1)
    mon.fit(sim.y[:TRAIN], sim.u[:TRAIN])
    rep = mon.score(sim.y[TRAIN:], sim.u[TRAIN:], t0=TRAIN)
    post = rep.end - mon.window >= START + RAMP
    process = rep.alarm["spatial"] | rep.alarm["temporal"]
    return case, (float(rep.alarm["spatial"][post].mean()), float(process[post].mean()),
                  float(rep.alarm["noise"][post].mean()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    with mp.get_context("forkserver").Pool(args.jobs) as pool:
        res = pool.map(one, [(c, s) for c in CASES for s in range(args.n_seeds)], chunksize=1)
    for case in CASES:
        rates = np.array([r for c, r in res if c == case])
        cells = [f"{name} {rates[:, k].mean():.3f} ({rates[:, k].min():.2f}, {rates[:, k].max():.2f})"
                 for k, name in enumerate(("spatial", "process", "noise"))]
        print(f"{case:10s} settled windows: " + "; ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
