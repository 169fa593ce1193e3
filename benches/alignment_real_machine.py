"""The alignment part in closed loop on a real machine's non-integer mapping (docs/alignment.md).

    python benches/alignment_real_machine.py --n-seeds 10 --cases no_change shift_1 width_x1.5 --jobs 2

466 bins of 15 mm, 91 zones of 78 mm, the sheet 1.5 % narrower at the scanner (every centre between bins), the
Example 1 plant's gain, divergence, attenuation and pole with a 180 mm width, the reference condition's noise,
the Table 2 MPC. A 1-bin shift or a width x1.5 from scan 5000, ramped over 300 scans; training on 0-4000; the
monitor's defaults plus the alignment part. Prints per case the mean over seeds of each part's alarm rate before
the change and once it has settled (the lowest and highest seed), and the median shift estimate and standard
error of the settled windows.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp

import cdmpm
import numpy as np
from cdmpm import MismatchMonitor, PlantChange, scenarios
from cdmpm.alignment import AlignmentFeatures

START, RAMP, N_SCANS, TRAIN = 5000, 300, 8000, 4000
PARTS = ("alignment", "spatial", "temporal", "noise")


def process() -> cdmpm.CDProcess:
    base = cdmpm.CDProcess.paper_example()
    s = base.spatial
    return cdmpm.CDProcess(n_bins=466, centres=cdmpm.zone_centres(91, 78.0, 15.0, shrinkage=0.015), bin_width=15.0,
                           spatial=cdmpm.SpatialParams(s.gain, 180.0, s.divergence, s.attenuation), pole=base.pole,
                           delay=2, p=30, noise=scenarios.scenario_matrix()["no_change"].noise)


CHANGES = {"no_change": [], "shift_1": [PlantChange("delta0", START, value=1.0, ramp=RAMP)],
           "width_x1.5": [PlantChange("width", START, factor=1.5, ramp=RAMP)]}


def one(job: tuple) -> dict:
    case, seed = job
    proc = process()
    sim = cdmpm.simulate(proc, N_SCANS, warmup=200, seed=seed, changes=CHANGES[case])
    mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=2, n_jobs=1,
                          features={"alignment": AlignmentFeatures()})
    mon.fit(sim.y[:TRAIN], sim.u[:TRAIN])
    rep = mon.score(sim.y[TRAIN:], sim.u[TRAIN:], t0=TRAIN)
    pre, post = rep.end <= START, rep.end - mon.window >= START + RAMP
    out = {"case": case, "delta0": float(np.nanmedian(rep.delta0[post])),
           "delta0_se": float(np.nanmedian(rep.delta0_se[post]))}
    for part in PARTS:
        out[part] = (float(rep.alarm[part][pre].mean()), float(rep.alarm[part][post].mean()))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-seeds", type=int, default=10)
    ap.add_argument("--cases", nargs="+", default=list(CHANGES), choices=list(CHANGES))
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    jobs = [(c, s) for c in args.cases for s in range(args.n_seeds)]
    with mp.get_context("forkserver").Pool(args.jobs) as pool:
        res = pool.map(one, jobs, chunksize=1)
    for case in args.cases:
        rs = [r for r in res if r["case"] == case]
        print(f"{case}: {len(rs)} seeds, alarm rate before / settled (lowest, highest seed)")
        for part in PARTS:
            pre, post = np.array([r[part][0] for r in rs]), np.array([r[part][1] for r in rs])
            print(f"  {part:10s} {pre.mean():.3f} / {post.mean():.3f}  ({post.min():.2f}, {post.max():.2f})")
        print(f"  delta0 {np.median([r['delta0'] for r in rs]):.3f} bin, standard error "
              f"{np.median([r['delta0_se'] for r in rs]):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
