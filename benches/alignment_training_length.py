"""The alignment part trained on 8000 scans: the monitor's 400-scan windows against an 800-scan mapping span.

    python benches/alignment_training_length.py --n-seeds 20 --jobs 2

The grid's reference condition (Example 2's plant, rho = 0.3, Table 2 MPC) run for 12,000 scans, the monitor
trained on the first 8000, a 1-bin shift from 9000 ramped over 300 scans (and a run without it, the same seeds).
Each run is scored twice, with ``WindowIdentifier(alignment_window=None)`` and ``=800``. Prints the alignment
part's alarm rates before the change and once it has settled (mean over seeds, lowest and highest seed), the
spatial part's after it, and the alignment calibration's ``n_effective`` (docs/alignment.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp

import numpy as np
from cdmpm import MismatchMonitor, PlantChange, WindowIdentifier, scenarios
from cdmpm.alignment import AlignmentFeatures

TRAIN, START, RAMP, N_SCANS = 8000, 9000, 300, 12000
SPANS = (None, 800)
CASES = ("no_change", "shift_1")


def one(job: tuple) -> dict:
    case, seed = job
    base = scenarios.condition_grid()["reference"]["no_change"]
    changes = () if case == "no_change" else (PlantChange("delta0", START, value=1.0, ramp=RAMP),)
    scen = dataclasses.replace(base, n_samples=N_SCANS, changes=changes, training=(0, TRAIN))
    sim = scen.run(seed)
    proc = scen.process
    out: dict = {"case": case}
    for span in SPANS:
        mon = MismatchMonitor(centres=proc.centres, bin_width=proc.bin_width, delay=proc.delay, n_jobs=1,
                              identifier=WindowIdentifier(alignment_window=span),
                              features={"alignment": AlignmentFeatures()})
        mon.fit(sim.y[:TRAIN], sim.u[:TRAIN])
        rep = mon.score(sim.y[TRAIN:], sim.u[TRAIN:], t0=TRAIN)
        pre, post = rep.end <= START, rep.end - mon.window >= START + RAMP
        out[span] = (float(rep.alarm["alignment"][pre].mean()), float(rep.alarm["alignment"][post].mean()),
                     float(rep.alarm["spatial"][post].mean()), mon.calibration_["alignment"].n_effective)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-seeds", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    with mp.get_context("forkserver").Pool(args.jobs) as pool:
        res = pool.map(one, [(c, s) for c in CASES for s in range(args.n_seeds)], chunksize=1)
    for case in CASES:
        rs = [r for r in res if r["case"] == case]
        for span in SPANS:
            pre, post, spatial, n_eff = (np.array([r[span][k] for r in rs]) for k in range(4))
            print(f"{case:10s} span={span}: alignment before {pre.mean():.3f} (highest {pre.max():.2f}), settled "
                  f"{post.mean():.3f} (lowest {post.min():.2f}, highest {post.max():.2f}), spatial settled "
                  f"{spatial.mean():.3f}, n_effective {np.median(n_eff):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
